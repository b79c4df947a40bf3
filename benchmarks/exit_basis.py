"""The tabulated model's exit shape in a reduced basis: how many basis vectors each tolerance keeps.

    python -m benchmarks.exit_basis [--tolerances 0.001,0.002,0.005]

For every shipped normal-incidence table (``bssrdf_jax/data/halfspace``), the exit shapes of its 48
albedo nodes at the 9 exit cosines (``exit_shape_nodes``) are kept in the fewest right singular
vectors that reproduce each node's shape within a tolerance (``exit_shape_basis``; the model's
``exit_tolerance``, default ``EXIT_TOLERANCE``).  The shape multiplies the diffusion term's
radiance, so the error left is the radiance error the truncation adds.  The linear form (MCMC)
has R blocks of histogram columns instead of 9, and its likelihood's cost grows with the square
of the column count.  Nothing here is timed (the demo's time with the default tolerance is
benchmarks.demo's).  Writes benchmarks/results/exit_basis.json.
"""

from __future__ import annotations

import argparse
import sys

from benchmarks._common import machine, write_json
from bssrdf_jax.models import EXIT_NODES
from bssrdf_jax.models import _tabulated as tab

# the shipped normal-incidence tables' media
MEDIA = [(0.0, eta) for eta in tab.SHIPPED_ETAS] + [(g, eta) for g in (0.5, 0.9) for eta in (1.0, 1.3, 1.5)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tolerances", default="0.001,0.002,0.005")
    args = parser.parse_args(argv)
    tolerances = [float(t) for t in args.tolerances.split(",")]
    rows = []
    for g, eta in MEDIA:
        table = tab.half_space_table(g, eta, tab.TableSettings(), progress=False)
        shapes = tab.exit_shape_nodes(table, eta)
        row = {"g": g, "eta": eta, "nodes": int(shapes.shape[1]), "by_tolerance": []}
        for tolerance in tolerances:
            basis, _, error = tab.exit_shape_basis(shapes, tolerance)
            row["by_tolerance"].append({"tolerance": tolerance, "rank": int(basis.shape[0]), "error": error})
        rows.append(row)
        print(
            g,
            eta,
            [(r["tolerance"], r["rank"], round(r["error"], 5)) for r in row["by_tolerance"]],
            flush=True,
        )
    report = {
        "machine": machine(),
        "settings": {
            "tolerances": tolerances,
            "default_tolerance": tab.EXIT_TOLERANCE,
            "exit_nodes": len(EXIT_NODES),
        },
        "tables": rows,
    }
    print(f"wrote {write_json('exit_basis.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
