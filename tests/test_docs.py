"""docs/guide.md's Python blocks run, in order, in one namespace, as written."""

import re
from pathlib import Path

import numpy as np
import pytest

GUIDE = Path(__file__).resolve().parent.parent / "docs" / "guide.md"


@pytest.mark.slow
def test_guide_examples_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), flags=re.S)
    assert len(blocks) >= 6
    namespace = {}
    for k, code in enumerate(blocks):
        exec(compile(code, f"guide.md block {k}", "exec"), namespace)
    capsys.readouterr()
    # what the blocks made is what the guide says it is
    assert namespace["image"].shape == (16, 16, 3) and np.all(np.isfinite(np.asarray(namespace["exact"])))
    result = namespace["result"]
    assert result.rung == "tabulated" and len(result.intervals) == 6
    summary = namespace["chain"].summary
    assert set(summary) == {"sigma_a", "sigma_s"} and all(len(v["q50"]) == 3 for v in summary.values())
