"""How much of a test file's cold run is JAX tracing and compiling (docs/validation.md, "The
default tier, cold"): a pytest plugin summing jax.monitoring's compile durations per test.

Run from the repository root, the persistent cache off:
BSSRDF_JAX_COMPILATION_CACHE=off python -m pytest tests/test_fitting.py -n 0 -p no:cacheprovider \
    -p experiments.test_tier.compile_share
It writes compile_report.txt here (totals per event, then backend compile seconds per test).
(At e8bb5bd's parent, f42ec73 + edits: test_fitting.py 212 s, of which backend compile 138 s,
tracing 43 s, lowering 15 s.)"""
import collections
import pathlib

import jax
import pytest
_acc = collections.defaultdict(float)
_cur = [None]
def _listener(event, duration, **kw):
    if "compile" in event and _cur[0]:
        _acc[(_cur[0], event)] += duration
jax.monitoring.register_event_duration_secs_listener(_listener)
@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    _cur[0] = item.nodeid
    yield
    _cur[0] = None
def pytest_sessionfinish(session):
    tot = collections.defaultdict(float)
    for (n, e), d in _acc.items():
        tot[e] += d
    with open(pathlib.Path(__file__).with_name("compile_report.txt"), "w") as f:
        for e, d in sorted(tot.items(), key=lambda x: -x[1]): f.write(f"TOTAL {d:8.1f} {e}\n")
        per = collections.defaultdict(float)
        for (n, e), d in _acc.items():
            if e.endswith("backend_compile_duration"): per[n] += d
        for n, d in sorted(per.items(), key=lambda x: -x[1]): f.write(f"{d:8.1f} {n}\n")
