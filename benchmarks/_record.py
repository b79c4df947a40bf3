"""Result files: what ran, where, at which commit (shared by the benchmark scripts)."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
TIERS = ("smoke", "quick", "full")


def commit() -> str:
    """HEAD's hash, with ``+dirty`` when product code differs from it."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "bssrdf_jax", "fitting", "data_synth", "bssrdf_cli"],
            cwd=ROOT, capture_output=True, text=True,
        )  # fmt: skip
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


def parse(description: str, argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    tier = parser.add_mutually_exclusive_group()
    for name in TIERS:
        tier.add_argument(f"--{name}", dest="tier", action="store_const", const=name)
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of the result files")
    parser.set_defaults(tier="quick")
    return parser.parse_args(argv)


def write(name: str, tier: str, settings: dict, results, out: Path, started: float) -> Path:
    """Write ``out/<name>_<tier>.json`` atomically (no half-written file)."""
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": name,
        "tier": tier,
        "commit": commit(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "wall_seconds": round(time.perf_counter() - started, 1),
        "machine": machine(),
        "settings": settings,
        "results": results,
    }
    path = out / f"{name}_{tier}.json"
    partial = path.with_suffix(".json.partial")
    partial.write_text(json.dumps(record, indent=1, default=float) + "\n")
    partial.replace(path)
    print(f"wrote {path} ({record['wall_seconds']} s)")
    return path


def load(name: str, tier: str, folder: Path = RESULTS) -> dict | None:
    path = folder / f"{name}_{tier}.json"
    return json.loads(path.read_text()) if path.exists() else None


def stamp(record: dict) -> str:
    """The line under each section: where its figures come from."""
    m = record["machine"]
    return (
        f"*`python -m benchmarks.{record['benchmark']} --{record['tier']}` at commit {record['commit']}, "
        f"{record['date']}, {m['cores']} cores ({m['cpu']}), {record['wall_seconds']} s wall.*"
    )


def coefficient_rows(result, truth) -> dict:
    """Per coefficient of a fit of known ``truth``: relative errors, interval kinds and whether
    each 95% interval (or bound) holds the truth (R, G, B)."""
    row = {}
    for key in ("sigma_a", "sigma_s"):
        fitted = np.asarray(getattr(result.material, key), np.float64)
        true = np.asarray(getattr(truth, key), np.float64)
        row[f"{key}_error"] = (fitted / true - 1).tolist()
        intervals = [result.intervals[f"{key}[{c}]"] for c in "RGB"]
        row[f"{key}_kinds"] = [iv.kind for iv in intervals]
        row[f"{key}_in_95"] = [bool(iv.contains(float(t))) for iv, t in zip(intervals, true, strict=True)]
    return row
