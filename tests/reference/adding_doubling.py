"""Exact 1-D transport reference: total reflectance of a semi-infinite medium (adding-doubling).

    pip install iadpython && python -m tests.reference.adding_doubling

writes tests/reference/adding_doubling.csv: for each (albedo, g, eta) the total reflectance of
a half-space under normally incident collimated light, per unit flux *entering* the medium
(iadpython's UR1 minus the specular reflection R0 of the surface, divided by 1 - R0), which is
what the radial profiles of bssrdf_jax.profiles integrate to.  iadpython (Prahl) solves the
radiative transfer equation by adding-doubling with Fresnel boundaries; it is only needed to
regenerate the table.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
TABLE = HERE / "adding_doubling.csv"

ALBEDOS = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999, 0.9999)
ETAS = (1.0, 1.3, 1.5)
GS = (0.0, 0.5, 0.7, 0.9)


def main() -> int:
    import iadpython

    def total(albedo, g, eta, quad_pts):
        sample = iadpython.Sample(a=albedo, b=float("inf"), g=g, n=eta, n_above=1.0, n_below=1.0)
        sample.quad_pts = quad_pts
        ur1 = float(sample.rt()[0])
        r0 = ((eta - 1.0) / (eta + 1.0)) ** 2
        return (ur1 - r0) / (1.0 - r0)

    rows = []
    for g in GS:
        for eta in ETAS:
            for albedo in ALBEDOS:
                # Index-matched, iadpython 0.5.3 breaks down numerically from 32 points up (at
                # albedo 0.999: 8, 16, 24 points give 0.91285 = Chandrasekhar's exact value, 32 gives
                # 0.91141, 48 gives -0.19), so 24 points there; with a Fresnel boundary it converges
                # monotonically up to 48.  The error estimate is the change from the previous rule.
                fine, coarse = (24, 16) if eta == 1.0 else (48, 32)
                value = total(albedo, g, eta, fine)
                rows.append((albedo, g, eta, value, abs(value - total(albedo, g, eta, coarse))))
    with open(TABLE, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["albedo", "g", "eta", "total_reflectance", "quadrature_error"])
        for albedo, g, eta, value, error in rows:
            writer.writerow([albedo, g, eta, f"{value:.6f}", f"{error:.1e}"])
    print(f"wrote {TABLE} ({len(rows)} rows, iadpython {iadpython.__version__})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
