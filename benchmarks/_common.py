"""Shared helpers of the benchmark scripts: machine description, timing, peak memory."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"


def machine() -> dict:
    import jax
    import numpy as np

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        **provenance(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "numpy": np.__version__,
        "devices": [str(d) for d in jax.devices()],
        "command": " ".join([Path(sys.executable).name] + sys.argv),
    }


ROOT = Path(__file__).resolve().parent.parent
# what a benchmark's figures depend on, besides its own script
SOURCES = ("bssrdf_jax", "fitting", "data_synth", "benchmarks/_common.py", "pyproject.toml")
EXTRA_SOURCES = {"demo": ("bssrdf_cli",)}  # scripts that time the command line


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def provenance() -> dict:
    """The commit that produced a result and whether its sources had uncommitted changes."""
    try:
        commit = _git("rev-parse", "HEAD")
        # results and generated docs are outputs, not sources
        dirty = bool(
            _git("status", "--porcelain", "--", *SOURCES, "bssrdf_cli", "benchmarks", ":!benchmarks/results")
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, None
    return {"commit": commit, "dirty": dirty}


def staleness(result: dict, script: str) -> str | None:
    """Why a result no longer describes the code (None when it does): its sources (the package,
    ``benchmarks/<script>.py``) changed since its commit, or it was made from uncommitted code."""
    info = result.get("machine", {})
    commit = info.get("commit")
    if commit is None:
        return "no commit recorded"
    paths = [*SOURCES, *EXTRA_SOURCES.get(script, ()), f"benchmarks/{script}.py"]
    try:
        changed = _git("diff", "--name-only", commit, "HEAD", "--", *paths)
    except subprocess.CalledProcessError:
        return f"its commit {commit[:8]} is not in this history"
    if changed:
        files = changed.splitlines()
        return f"sources changed since {commit[:8]} ({len(files)} files, e.g. {files[0]})"
    if info.get("dirty"):
        return f"made from uncommitted changes on top of {commit[:8]}"
    return None


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn, repeat: int = 3):
    """(first call seconds incl. compile, best steady-state seconds, result)."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def run_child(module: str, args: list[str]) -> dict:
    """Run ``python -m module args`` in a fresh process (clean peak-RSS) and parse its JSON line."""
    proc = subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        cwd=Path(__file__).parent.parent,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{module} {args} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def write_json(name: str, payload: dict) -> Path:
    """Write ``results/name`` atomically."""
    from bssrdf_jax.io import write_json as write

    return write(RESULTS / name, payload)
