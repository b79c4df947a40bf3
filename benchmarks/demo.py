"""``bssrdf demo`` end to end, cold (an empty compilation cache) and warm (the same cache again),
each in a fresh process, as a new user runs it; the warm run's report figure is kept
(``results/demo_report_<tier>.png``, the README's picture)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ._record import parse, write

SETTINGS = {
    "smoke": {"args": ["--size", "16", "--steps", "20"]},
    "quick": {"args": []},
    "full": {"args": []},
}


def run(tier: str, out_folder: Path | None = None) -> dict:
    args = SETTINGS[tier]["args"]
    out = {}
    with tempfile.TemporaryDirectory() as folder:
        env = {**os.environ, "BSSRDF_JAX_COMPILATION_CACHE": str(Path(folder) / "cache")}
        for name in ("cold", "warm"):
            t0 = time.perf_counter()
            command = [sys.executable, "-m", "bssrdf_cli", "demo", "--out", str(Path(folder) / name), *args]
            done = subprocess.run(command, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"bssrdf demo failed: {done.stderr[-2000:]}")
            out[f"{name}_seconds"] = time.perf_counter() - t0
            print(name, round(out[f"{name}_seconds"], 1), flush=True)
        report = json.loads((Path(folder) / "warm" / "report.json").read_text())
        out["checks"] = report["checks"]
        out["warnings"] = report["fit"].get("warnings", []) + report["mcmc"]["warnings"]
        out["report_total_seconds"] = report["total_seconds"]
        out["mcmc_steps"] = report["mcmc"]["steps_run"]
        out["truth_in_95"] = sum(bool(row["in_95"]) for row in report["table"])
        if out_folder is not None:  # the README's picture: the warm run's report figure
            out_folder.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(folder) / "warm" / "report.png", out_folder / f"demo_report_{tier}.png")
    return out


def section(record: dict) -> str:
    r = record["results"]
    args = " ".join(record["settings"]["args"]) or "(defaults: 64 px, MCMC 16 walkers from 500 steps)"
    failed = [name for name, ok in r["checks"].items() if not ok]
    checks = "every check passed" if not failed else "failed: " + "; ".join(failed)
    warned = (
        f"{len(r['warnings'])} warning(s): " + "; ".join(r["warnings"]) if r["warnings"] else "no warning"
    )
    return "\n".join(
        [
            "## `bssrdf demo` (`benchmarks.demo`)",
            "",
            f"`bssrdf demo {args}` in a fresh process: {r['cold_seconds']:.0f} s with an empty compilation "
            f"cache, {r['warm_seconds']:.0f} s run again (the persistent cache's compiled programs reused). "
            f"The warm run's report: {checks}, {warned}; the chain ran {r['mcmc_steps']} steps; "
            f"{r['truth_in_95']} of 6 95% intervals hold the truth.",
        ]
    )


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("demo", args.tier, SETTINGS[args.tier], run(args.tier, args.out), args.out, started)


if __name__ == "__main__":
    main()
