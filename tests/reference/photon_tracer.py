"""Monte Carlo reference: a vectorised photon tracer for the half-space pencil-beam problem.

Independent of bssrdf_jax (numpy only; its own Fresnel and HG sampling).  A semi-infinite medium
z > 0 with sigma_t = 1 (lengths in mean free paths), single-scattering albedo ``albedo``,
Henyey-Greenstein phase ``g`` and relative index ``eta`` (inside / outside).  Photons start just
inside at the origin moving along +z (normal incidence, per unit flux *entering* the medium);
at the boundary they are Fresnel-reflected (total internal reflection included) or leave, and
the radius where they leave is tallied by scattering order (1, and 2 or more).  Absorption is
analog (a photon survives each collision with probability ``albedo``), so every tally is an
unbiased count.

    python -m tests.reference.photon_tracer      # regenerates tests/reference/mc_profiles.npz

The exit profile per unit area is ``counts / (n_photons * annulus area)``; batches give the
Monte Carlo standard error.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TABLE = HERE / "mc_profiles.npz"

# radial bins, mean free paths (1/sigma_t)
EDGES = np.geomspace(0.01, 100.0, 81)


def fresnel(cos_i, eta):
    """Unpolarized Fresnel reflectance for a ray hitting an interface of relative index eta."""
    sin2_t = (1.0 - cos_i**2) / eta**2
    tir = sin2_t >= 1.0
    cos_t = np.sqrt(np.clip(1.0 - sin2_t, 0.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
        rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
        r = 0.5 * (rp**2 + rs**2)
    return np.where(tir, 1.0, np.nan_to_num(r, nan=1.0))


def sample_hg(w, g, rng):
    """New unit directions (n, 3) scattered from w (n, 3) with the HG phase of mean cosine g."""
    n = w.shape[0]
    xi = rng.random(n)
    if abs(g) < 1e-6:
        cos = 2.0 * xi - 1.0
    else:
        frac = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi)
        cos = np.clip((1.0 + g * g - frac * frac) / (2.0 * g), -1.0, 1.0)
    sin = np.sqrt(np.maximum(0.0, 1.0 - cos * cos))
    phi = 2.0 * np.pi * rng.random(n)
    # orthonormal frame around w (Duff et al. 2017)
    sign = np.where(w[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + w[:, 2])
    b = w[:, 0] * w[:, 1] * a
    t1 = np.stack([1.0 + sign * w[:, 0] ** 2 * a, sign * b, -sign * w[:, 0]], axis=1)
    t2 = np.stack([b, sign + w[:, 1] ** 2 * a, -w[:, 1]], axis=1)
    return (sin * np.cos(phi))[:, None] * t1 + (sin * np.sin(phi))[:, None] * t2 + cos[:, None] * w


def trace(albedo, g, eta, n_photons, rng, edges=EDGES, cos_incidence=1.0):
    """Counts of escaping photons per radial bin, orders (1, >=2): shape (2, len(edges) - 1).

    Also returns the total escaped fraction per order (2,), over all radii.  ``cos_incidence``:
    the outside cosine of the incident beam (the photons start along its refracted direction).
    """
    pos = np.zeros((n_photons, 3))
    sin_t = np.sqrt(1.0 - cos_incidence**2) / eta
    w = np.tile([sin_t, 0.0, np.sqrt(1.0 - sin_t**2)], (n_photons, 1))
    order = np.zeros(n_photons, np.int64)
    counts = np.zeros((2, len(edges) - 1))
    totals = np.zeros(2)
    while pos.shape[0]:
        s = -np.log1p(-rng.random(pos.shape[0]))
        z_new = pos[:, 2] + w[:, 2] * s
        out = z_new < 0.0
        bounced_mask = np.zeros(out.shape[0], bool)
        # photons reaching the boundary: Fresnel reflect (memoryless: restart the flight there)
        if np.any(out):
            t_b = -pos[out, 2] / w[out, 2]
            exit_xy = pos[out, :2] + t_b[:, None] * w[out, :2]
            reflect = rng.random(t_b.shape[0]) < fresnel(-w[out, 2], 1.0 / eta)
            leave = ~reflect
            r = np.hypot(exit_xy[leave, 0], exit_xy[leave, 1])
            o = order[out][leave]
            for k, sel in enumerate((o == 1, o >= 2)):
                counts[k] += np.histogram(r[sel], bins=edges)[0]
                totals[k] += np.count_nonzero(sel)
            idx = np.flatnonzero(out)
            bounced = idx[reflect]
            pos[bounced, :2] = exit_xy[reflect]
            pos[bounced, 2] = 0.0
            w[bounced, 2] = -w[bounced, 2]
            bounced_mask[bounced] = True
        inside = ~out
        pos[inside] += s[inside, None] * w[inside]
        # collision: analog absorption, else scatter
        survive = inside & (rng.random(pos.shape[0]) < albedo)
        w[survive] = sample_hg(w[survive], g, rng)
        order[survive] += 1
        keep = survive | bounced_mask
        pos, w, order = pos[keep], w[keep], order[keep]
    return counts, totals


CONFIGS = (
    [(albedo, 0.0, eta) for eta in (1.0, 1.3, 1.5) for albedo in (0.3, 0.5, 0.7, 0.9, 0.95, 0.99, 0.999)]
    + [(0.99, 0.7, 1.0), (0.9, 0.7, 1.3)]
    # appended (the earlier configs' random streams, and so their tallies, are unchanged)
    + [(albedo, g, eta) for g in (0.5, 0.9) for eta in (1.0, 1.3, 1.5) for albedo in (0.3, 0.9, 0.99, 0.999)]
)


def main(argv=None) -> int:
    n_photons = int(argv[0]) if argv else 1_000_000
    n_batches = 8
    rng = np.random.default_rng(20261212)
    profiles, errors, totals, total_errors = [], [], [], []
    area = np.pi * (EDGES[1:] ** 2 - EDGES[:-1] ** 2)
    for albedo, g, eta in CONFIGS:
        t0 = time.perf_counter()
        per_batch = []
        tot_batch = []
        for _ in range(n_batches):
            c, t = trace(albedo, g, eta, n_photons // n_batches, rng)
            per_batch.append(c / (n_photons // n_batches) / area)
            tot_batch.append(t / (n_photons // n_batches))
        per_batch, tot_batch = np.array(per_batch), np.array(tot_batch)
        profiles.append(per_batch.mean(0))
        errors.append(per_batch.std(0, ddof=1) / np.sqrt(n_batches))
        totals.append(tot_batch.mean(0))
        total_errors.append(tot_batch.std(0, ddof=1) / np.sqrt(n_batches))
        print(
            f"albedo={albedo} g={g} eta={eta}: R1={totals[-1][0]:.4f} R2+={totals[-1][1]:.4f} "
            f"({time.perf_counter() - t0:.1f} s)",
            flush=True,
        )
    np.savez_compressed(
        TABLE,
        configs=np.array(CONFIGS),
        edges=EDGES,
        profile=np.array(profiles),
        stderr=np.array(errors),
        total=np.array(totals),
        total_stderr=np.array(total_errors),
        n_photons=n_photons,
    )
    print(f"wrote {TABLE}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
