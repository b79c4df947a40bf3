"""Time the main job end to end: ``bssrdf demo`` as a user runs it (a fresh process, imports included).

    python -m benchmarks.demo [--model pbd]

Writes benchmarks/results/demo.json (demo_<model>.json with ``--model``, the same job with
another profile model, for the side-by-side cost): wall time, the demo's own stage times (synthesising the target,
preparing the fit's geometry, least squares and MCMC with their compiles, the report), the
recovered coefficients' errors, interval coverage and the goodness-of-fit verdict.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import machine, write_json


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default=None, help="another profile model than the demo's default")
    args = parser.parse_args(argv)
    out = Path(tempfile.mkdtemp(prefix="bssrdf-demo-"))
    command = ["demo", "--out", str(out)] + ([] if args.model is None else ["--model", args.model])
    try:
        t0 = time.perf_counter()
        bssrdf = Path(sys.executable).with_name("bssrdf")
        subprocess.run([str(bssrdf), *command], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        report = json.loads((out / "report.json").read_text())
    finally:
        shutil.rmtree(out, ignore_errors=True)
    result = {
        "machine": machine(),
        "wall_s": wall,
        "total_s": report["total_seconds"],
        "stages_s": report["stages_seconds"],
        "size": report["size"],
        "max_abs_relative_error": max(abs(r["relative_error"]) for r in report["table"]),
        "covered_68": sum(r["covered_68"] for r in report["table"]),
        "coefficients": len(report["table"]),
        "adequacy": report["fit"].get("adequacy"),
        "model": report["fit"].get("model"),
    }
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1))
    name = "demo.json" if args.model is None else f"demo_{args.model}.json"
    print(f"wrote {write_json(name, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
