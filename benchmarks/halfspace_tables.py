"""Walk the half-space tables the package ships (bssrdf_jax/data/halfspace) and time them.

    python -m benchmarks.halfspace_tables [--photons 10000000] [--g 0] [--etas 1,1.3,1.33,1.4,1.5]

Each table is :func:`bssrdf_jax.models.half_space_table` with the default settings but more
photons than an on-demand table (2,000,000); its walk time, photon count and file size go to
benchmarks/results/halfspace_tables.json.  ``--cache`` writes to the user cache instead (tables
for other g, e.g. the profile benchmark's g = 0.5 and 0.9).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from benchmarks._common import machine, write_json


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--photons", type=int, default=10_000_000, help="0: the on-demand default for each g")
    parser.add_argument("--g", default="0")
    parser.add_argument("--etas", default="1,1.3,1.33,1.4,1.5")
    parser.add_argument("--cache", action="store_true", help="write to the user cache, not the package")
    args = parser.parse_args(argv)

    from bssrdf_jax.models import _tabulated as tab

    rows = []
    for g in [float(x) for x in args.g.split(",")]:
        for eta in [float(x) for x in args.etas.split(",")]:
            settings = dataclasses.replace(tab.TableSettings(), n_photons=args.photons or None)
            t0 = time.perf_counter()
            tallies = tab.trace_half_space(
                g,
                eta,
                settings.photons(g),
                albedo_top=settings.albedo_top,
                seed=int(1000 * g + 100 * eta),
                radius_range=settings.radius_range,
                n_radius=settings.n_radius,
                max_order=settings.max_order,
                progress=True,
            )
            table = tab.build_table(tallies, settings)
            path = tab.table_path(g, eta, settings, shipped=not args.cache)
            tab.save_table(path, table)
            row = {
                "g": g,
                "eta": eta,
                "photons": settings.photons(g),
                "walk_s": tallies.seconds,
                "total_s": time.perf_counter() - t0,
                "file": str(path.name),
                "bytes": path.stat().st_size,
                "truncated_fraction": float(table["truncated_fraction"]),
            }
            rows.append(row)
            print(row, flush=True)
    name = "halfspace_tables_cache.json" if args.cache else "halfspace_tables.json"
    print(f"wrote {write_json(name, {'machine': machine(), 'settings': vars(args), 'tables': rows})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
