"""Walk the half-space tables the package ships (bssrdf_jax/data/halfspace) and time them.

    python -m benchmarks.halfspace_tables [--photons 10000000] [--g 0] [--etas 1,1.3,1.33,1.4,1.5]
        [--walks deep,ladder] [--incidence 1]

Each table is :func:`bssrdf_jax.models.half_space_table` with the default settings but more
photons than an on-demand table (2,000,000 x (1 - |g|)): the deep walk at the top albedo and the
ladder walks (``TableSettings.albedo_ladder``, their photon factors times ``--photons``).  Walk
time, photon count and file size go to benchmarks/results/halfspace_tables.json, merged by
(g, eta, rung): each row records the commit and command that made it.  ``--cache`` writes to the
user cache instead; ``--photons 0 --cache`` times the on-demand tables.  ``--incidence`` lists the
beam's outside cosines (1: normal incidence, the ``tabulated`` model's tables; the oblique ones are
``tabulated_incidence``'s other nodes, bssrdf_jax.models.INCIDENCE_NODES).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from benchmarks._common import RESULTS, machine, write_json


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--photons", type=int, default=10_000_000, help="0: the on-demand default for each g")
    parser.add_argument("--g", default="0")
    parser.add_argument("--etas", default="1,1.3,1.33,1.4,1.5")
    parser.add_argument(
        "--walks", default="deep,ladder", help="deep: the walk at the top albedo; ladder: the cheaper rungs"
    )
    parser.add_argument("--cache", action="store_true", help="write to the user cache, not the package")
    parser.add_argument("--incidence", default="1", help="comma-separated outside cosines of the beam")
    args = parser.parse_args(argv)

    from bssrdf_jax.models import _tabulated as tab

    here = machine()  # before walking: the tables this run writes are outputs, not source changes
    rows = []
    for g in [float(x) for x in args.g.split(",")]:
        for eta, mu in [
            (float(e), float(c)) for e in args.etas.split(",") for c in args.incidence.split(",")
        ]:
            settings = dataclasses.replace(
                tab.TableSettings(), n_photons=args.photons or None, incidence_cosine=mu
            )
            # normal incidence keeps the seeds its shipped tables were walked with
            base_seed = int(1000 * g + 100 * eta) + (0 if mu == 1.0 else 7_000_000 + int(round(1000 * mu)))
            walks = []
            if "deep" in args.walks.split(","):
                walks.append((None, settings.photons(g), base_seed))
            if "ladder" in args.walks.split(","):
                walks += [
                    (top, settings.ladder_photons(g, factor), 100_000 + 10 * base_seed + i)
                    for i, (top, factor) in enumerate(settings.albedo_ladder)
                ]
            for ladder_top, photons, seed in walks:
                t0 = time.perf_counter()
                table, path = tab.walk_table(
                    g, eta, settings, photons, ladder_top, seed, progress=True, shipped=not args.cache
                )
                row = {
                    "g": g,
                    "eta": eta,
                    "incidence_cosine": mu,
                    "ladder_top": ladder_top,
                    "photons": photons,
                    "walk_s": float(table["seconds"]),
                    "total_s": time.perf_counter() - t0,
                    "file": str(path.name),
                    "bytes": path.stat().st_size,
                    "truncated_fraction": float(table["truncated_fraction"]),
                }
                rows.append(row)
                print(row, flush=True)
    name = "halfspace_tables_cache.json" if args.cache else "halfspace_tables.json"
    for row in rows:
        row["commit"], row["dirty"], row["command"] = here["commit"], here["dirty"], here["command"]
    # the shipped set grows run by run: rows of other (g, eta) keep the run that made them
    path = RESULTS / name
    if path.exists():
        old = json.loads(path.read_text())
        made = {(r["g"], r["eta"], r["incidence_cosine"], r["ladder_top"]) for r in rows}
        for row in old.get("tables", []):
            row.setdefault("ladder_top", None)
            row.setdefault("incidence_cosine", 1.0)
            if (row["g"], row["eta"], row["incidence_cosine"], row["ladder_top"]) not in made:
                row.setdefault("commit", old["machine"].get("commit"))
                row.setdefault("dirty", old["machine"].get("dirty"))
                row.setdefault("command", old["machine"].get("command"))
                rows.append(row)
    rows.sort(key=lambda r: (r["g"], r["eta"], -r["incidence_cosine"], -(r["ladder_top"] or 1.0)))
    print(f"wrote {write_json(name, {'machine': here, 'settings': vars(args), 'tables': rows})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
