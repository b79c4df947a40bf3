"""Run every benchmark and regenerate docs/benchmarks.md.

    python -m benchmarks --quick     # a few minutes: smaller images, fewer samples, short budgets
    python -m benchmarks             # the full figures (about an hour on 2 cores)
    python -m benchmarks --report    # only regenerate docs/benchmarks.md from results/*.json

Each script also runs on its own (python -m benchmarks.<name> --help).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (module, arguments in quick mode, arguments in full mode)
SCRIPTS = [
    ("benchmarks.profiles", ["--quick"], []),
    ("benchmarks.exit_basis", [], []),
    ("benchmarks.render", ["--quick"], []),
    ("benchmarks.prepare", ["--quick"], []),
    ("benchmarks.tradeoff", ["--quick"], []),
    ("benchmarks.versus_mitsuba", ["--quick"], []),
    ("benchmarks.model_vs_mitsuba", ["--size", "32", "--spp", "64"], ["--spp", "1024"]),
    ("benchmarks.single_table", ["--quick"], []),
    ("benchmarks.fit", ["--quick"], []),
    ("benchmarks.samplers", ["--quick"], []),
    ("benchmarks.recover_mitsuba", ["--size", "32", "--steps", "1000"], []),
    ("benchmarks.own_shape", ["--size", "32", "--passes", "8"], []),
    ("benchmarks.z_scores", ["--size", "32"], []),
    (
        "benchmarks.layered",
        ["--size", "24", "--spp", "256", "--fit-spp", "256", "--joint-spp", "0", "--calibration", "2"],
        [],
    ),
    ("benchmarks.layered_seeds", ["--size", "24", "--spp", "256", "--seeds", "10,30"], []),
    (
        "benchmarks.layered_tables",
        [
            "--size",
            "24",
            "--passes",
            "8",
            "--targets",
            "1",
            "--arms",
            "independent:3,own:3",
            "--mcmc-steps",
            "200",
        ],
        [],
    ),
    ("benchmarks.layered_interpolation", ["--size", "16", "--seeds", "2,3", "--configs", "1.25:smooth"], []),
    ("benchmarks.layered_screen", ["--size", "24", "--targets", "1", "--passes", "8"], []),
    ("benchmarks.layered_fast", ["--size", "16", "--spp", "128"], []),
    ("benchmarks.calibration", ["--quick"], []),
    ("benchmarks.demo", [], []),
]
# Not run here (slow, and they write package data): python -m benchmarks.halfspace_tables, which walks
# the shipped tables, and its --cache mode, which times on-demand tables.


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--report", action="store_true", help="only regenerate docs/benchmarks.md")
    parser.add_argument("--only", help="comma-separated script names to run (e.g. tradeoff,versus_mitsuba)")
    args = parser.parse_args(argv)
    if not args.report:
        for module, quick, full in SCRIPTS:
            if args.only and module.split(".")[1] not in args.only.split(","):
                continue
            command = [sys.executable, "-m", module, *(quick if args.quick else full)]
            print(f"$ {' '.join(command[1:])}", flush=True)
            t0 = time.perf_counter()
            subprocess.run(command, cwd=ROOT, check=True)
            print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    from benchmarks.report import write_report

    path = write_report(quick=args.quick)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
