"""Count the test suite's assertions per tier (default, slow), statically.

    python tests/count_assertions.py [TESTS_DIR]

An assertion is an ``assert`` statement, a call of a function whose name starts with
``assert`` (``np.testing.assert_allclose``, the tests' own ``assert_...`` helpers) or a
``pytest.raises`` / ``pytest.warns`` block, in a test function or a helper of its module; each
counts once per parametrized case of the tests that contain it.  A test is in the slow tier
when it (or its parameter, or its module) carries ``pytest.mark.slow``.  Static, so a loop's
assertion counts once: the measure is of the checks written, comparable before and after a change.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path


def _is_slow(node) -> bool:
    return any(
        (isinstance(n, ast.Attribute) and n.attr == "slow")
        for decorator in getattr(node, "decorator_list", [node])
        for n in ast.walk(decorator)
    )


def _assertions(node) -> int:
    count = 0
    for n in ast.walk(node):
        if isinstance(n, ast.Assert):
            count += 1
        elif isinstance(n, ast.Call):
            name = n.func.attr if isinstance(n.func, ast.Attribute) else getattr(n.func, "id", "")
            if name.startswith("assert") or name in ("raises", "warns"):
                count += 1
    return count


def _cases(function) -> tuple[int, int]:
    """(default cases, slow cases) of a test function from its parametrize decorators."""
    slow_function = any(
        isinstance(n, ast.Attribute) and n.attr == "slow" and not _inside_param(d, n)
        for d in function.decorator_list
        for n in ast.walk(d)
    )
    products = []
    for decorator in function.decorator_list:
        if isinstance(decorator, ast.Call) and getattr(decorator.func, "attr", "") == "parametrize":
            values = decorator.args[1] if len(decorator.args) > 1 else None
            products.append((_guess_length(values), _guess_slow(values)))
    total = fast = 1
    for n, s in products:
        total *= n
        fast *= n - s
    if slow_function:
        return 0, total
    return fast, total - fast


def _inside_param(decorator, node) -> bool:
    return any(
        isinstance(c, ast.Call) and getattr(c.func, "attr", "") == "param" and node in ast.walk(c)
        for c in ast.walk(decorator)
    )


_NAMES: dict = {}


def _guess_length(node) -> int:
    if isinstance(node, ast.List | ast.Tuple):
        return len(node.elts)
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.Attribute) and node.attr in _NAMES:
        return _NAMES[node.attr]
    if isinstance(node, ast.BinOp):
        return _guess_length(node.left) + _guess_length(node.right)
    if isinstance(node, ast.ListComp):
        return _guess_length(node.generators[0].iter)
    if isinstance(node, ast.Call) and getattr(node.func, "id", "") in ("sorted", "list"):
        return _guess_length(node.args[0])
    return 1


def _guess_slow(node) -> int:
    if isinstance(node, ast.BinOp):
        return _guess_slow(node.left) + _guess_slow(node.right)
    if isinstance(node, ast.ListComp):
        return _guess_length(node) if _is_slow(node.elt) else 0
    if isinstance(node, ast.List | ast.Tuple):
        return sum(_is_slow(v) for v in node.elts)
    return 0


# lengths of the module-level lists the tests parametrize over, where the AST cannot see them
_KNOWN = {"MODELS": 4, "ETA": 4, "TABLE1": 9, "MATERIALS": 2, "PROFILE_MATERIALS": 5, "SCALAR_FUNCTIONS": 10}


def count(folder: Path) -> dict:
    out = {"default": 0, "slow": 0}
    for path in sorted(folder.glob("test_*.py")):
        tree = ast.parse(path.read_text())
        _NAMES.clear()
        _NAMES.update(_KNOWN)
        for node in tree.body:
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.List | ast.Tuple | ast.Dict):
                for target in node.targets:
                    if isinstance(target, ast.Name):
                        _NAMES[target.id] = len(getattr(node.value, "elts", getattr(node.value, "keys", [])))
        module_slow = any(
            isinstance(n, ast.Assign)
            and any(getattr(t, "id", "") == "pytestmark" for t in n.targets)
            and _is_slow(n.value)
            for n in tree.body
        )
        helpers = {
            n.name: _assertions(n)
            for n in tree.body
            if isinstance(n, ast.FunctionDef) and not n.name.startswith("test_")
        }
        for node in tree.body:
            if not (isinstance(node, ast.FunctionDef) and node.name.startswith("test_")):
                continue
            own = _assertions(node)
            called = {getattr(c.func, "id", None) for c in ast.walk(node) if isinstance(c, ast.Call)}
            own += sum(helpers.get(name, 0) for name in called if name)
            default, slow = _cases(node)
            if module_slow:
                default, slow = 0, default + slow
            out["default"] += own * default
            out["slow"] += own * slow
    out["total"] = out["default"] + out["slow"]
    return out


if __name__ == "__main__":
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent
    print(count(folder))
