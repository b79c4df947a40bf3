"""Which pixels the path-table screen drops on the two-layer sphere, and what leaving them out does.

    python -m benchmarks.layered_screen [--targets 4] [--size 32] [--spp 256]

The targets are benchmarks/layered.py's calibration targets: the index-matched two-layer sphere
(skin1 over skin2) under a directional light, Mitsuba at seeds 2000 + k (64 passes of 32 spp),
shot noise 1e5.  The core is fitted with the outer layer known, from 1.3 x the truth's sigma_a and
sigma_s / 1.3, on the table of seed 1 + k (layered.py's), without the tables' error
(``table_error=0``: what is compared is the pixel set, on one table).  Three fits per target:

- ``screened``: ``max_table_relative_std=0.1`` (:data:`fitting.TABLE_RELATIVE_STD`, ``fit``'s
  default): pixels whose table estimate's relative std exceeds 0.1 are left out;
- ``all``: ``None`` (``fit_layers``' default): every pixel of the target's mask;
- ``all_without_dropped``: ``None``, with the pixels that ``screened`` left out taken out of the
  target's mask.  Where it equals ``screened``, the shift between the two is the pixel set alone,
  not the screen's re-choice of pixels at each reweighting.

Per fit: pixels fitted, fitted / truth per coefficient, Laplace z.  Per target, the dropped pixels:
their count, their target radiance (median per channel) against the kept pixels', their distance
to the silhouette (in pixels, to the nearest pixel off the object) against the kept pixels', their
rows and columns, their table relative std, and their residual z at the ``all`` fit (target less
table, over the target's and the table's std combined).
Writes benchmarks/results/layered_screen.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings

import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json

FITS = ("screened", "all", "all_without_dropped")


def _silhouette_distance(inside: np.ndarray) -> np.ndarray:
    """(H, W) distance of each pixel to the nearest pixel outside ``inside`` (pixels)."""
    ys, xs = np.nonzero(~inside)
    grid_y, grid_x = np.indices(inside.shape)
    d2 = (grid_y[..., None] - ys) ** 2 + (grid_x[..., None] - xs) ** 2
    return np.sqrt(d2.min(axis=-1))


def _fit(target, scene, init, spp, seed, screen, truth_log):
    import fitting

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fitting.fit_layers(
            target,
            scene,
            ("core",),
            init=init,
            spp=spp,
            seed=seed,
            progress=False,
            max_table_relative_std=screen,
        )
    seconds = time.perf_counter() - t0
    core = out.materials["core"]
    theta = np.log(np.concatenate([np.asarray(core.sigma_a), np.asarray(core.sigma_s)]).astype(np.float64))
    stderr = np.sqrt(np.diag(np.asarray(out.covariance, np.float64)))
    table = out.problem.prepared[0]
    rows = np.asarray(table.pixel_index)[: table.n_pixels]
    fitted_rows = rows[np.asarray(out.problem.select[0])]
    entry = {
        "max_table_relative_std": screen,
        "pixels": int(fitted_rows.size),
        "ratio": np.exp(theta - truth_log).tolist(),
        "z": ((theta - truth_log) / stderr).tolist(),
        "rounds": out.rounds,
        "seconds": seconds,
    }
    return entry, out, set(fitted_rows.tolist())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--targets", type=int, default=4)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=256, help="table paths per pixel and node")
    parser.add_argument("--mitsuba-spp", type=int, default=32)
    parser.add_argument("--passes", type=int, default=64)
    args = parser.parse_args(argv)
    import bssrdf_jax as bj
    import data_synth
    import fitting
    from benchmarks.layered import _start

    skin1, skin2 = bj.materials.get("Skin1"), bj.materials.get("Skin2")
    scene = data_synth.scenes.two_layer_sphere(
        size=args.size,
        outer=bj.Material(skin1.sigma_a, skin1.sigma_s, 0.0, 1.0),
        core=bj.Material(skin2.sigma_a, skin2.sigma_s, 0.0, 1.0),
    )
    truth = scene.region("core").medium
    truth_log = np.log(
        np.concatenate([np.asarray(truth.sigma_a), np.asarray(truth.sigma_s)]).astype(np.float64)
    )
    init = {"core": _start(truth)}
    report = {"machine": machine(), "settings": dict(vars(args)), "targets": [], "complete": False}
    for k in range(args.targets):
        target = data_synth.make_target(
            scene,
            None,
            backend="mitsuba",
            noise="shot:1e5",
            spp=args.mitsuba_spp,
            passes=args.passes,
            seed=2000 + k,
            progress=False,
        )
        height, width = target.image.shape[:2]
        fits = {}
        fits["screened"], _, kept = _fit(
            target, scene, init, args.spp, 1 + k, fitting.TABLE_RELATIVE_STD, truth_log
        )
        fits["all"], whole, every = _fit(target, scene, init, args.spp, 1 + k, None, truth_log)
        dropped = np.array(sorted(every - kept), int)
        mask = target.mask.copy().reshape(-1)
        mask[dropped] = False
        fits["all_without_dropped"], *_ = _fit(
            dataclasses.replace(target, mask=mask.reshape(height, width)),
            scene,
            init,
            args.spp,
            1 + k,
            None,
            truth_log,
        )
        # the dropped pixels, seen from the whole-object fit's table at its optimum
        table = whole.problem.prepared[0]
        rows = np.asarray(table.pixel_index)[: table.n_pixels]
        where = {int(r): i for i, r in enumerate(rows)}
        value = np.asarray(table.render_pixels(whole.materials["core"], check=False), np.float64)
        variance = np.asarray(table.pixel_variance(whole.materials["core"]), np.float64)
        object_mask = np.zeros(height * width, bool)
        object_mask[rows] = True
        distance = _silhouette_distance(object_mask.reshape(height, width)).reshape(-1)
        image = target.image.reshape(-1, 3).astype(np.float64)
        noise = target.noise_std.reshape(-1, 3).astype(np.float64)
        kept_rows = np.array(sorted(kept), int)
        at = np.array([where[int(r)] for r in dropped], int)
        with np.errstate(divide="ignore", invalid="ignore"):
            relative_std = np.sqrt(variance[at]) / np.abs(value[at])
            z = (image[dropped] - value[at]) / np.sqrt(noise[dropped] ** 2 + variance[at])
        entry = {
            "seed": 2000 + k,
            "table_seed": 1 + k,
            "fits": fits,
            "dropped": {
                "count": int(dropped.size),
                "rows": (dropped // width).tolist(),
                "columns": (dropped % width).tolist(),
                "median_radiance": np.median(image[dropped], axis=0).tolist() if dropped.size else None,
                "max_radiance": image[dropped].max(axis=0).tolist() if dropped.size else None,
                "kept_median_radiance": np.median(image[kept_rows], axis=0).tolist(),
                "mean_silhouette_distance": float(distance[dropped].mean()) if dropped.size else None,
                "kept_mean_silhouette_distance": float(distance[kept_rows].mean()),
                "table_relative_std_median": np.nanmedian(relative_std, axis=0).tolist()
                if dropped.size
                else None,
                "residual_z_mean": float(np.mean(z[np.isfinite(z)])) if dropped.size else None,
                "residual_z_std": float(np.std(z[np.isfinite(z)])) if dropped.size else None,
            },
        }
        report["targets"].append(entry)
        print(
            f"target {2000 + k}: dropped {dropped.size};",
            "; ".join(
                f"{name} {f['pixels']} px blue sigma_a/sigma_s x{f['ratio'][2]:.3f}/x{f['ratio'][5]:.3f} "
                f"z {f['z'][2]:+.2f}/{f['z'][5]:+.2f}"
                for name, f in fits.items()
            ),
            flush=True,
        )
        write_json("layered_screen.json", report)
    ratios = {name: np.array([t["fits"][name]["ratio"] for t in report["targets"]]) for name in FITS}
    zs = {name: np.array([t["fits"][name]["z"] for t in report["targets"]]) for name in FITS}
    report["summary"] = {
        name: {
            "ratio_mean": ratios[name].mean(axis=0).tolist(),
            "z_mean": zs[name].mean(axis=0).tolist(),
            "abs_log_error_max": float(np.abs(np.log(ratios[name])).max()),
        }
        for name in FITS
    }
    report["summary"]["pixel_set_alone"] = bool(
        np.allclose(ratios["screened"], ratios["all_without_dropped"], rtol=1e-3)
    )
    report["peak_rss_mb"] = peak_rss_mb()
    report["complete"] = True
    path = write_json("layered_screen.json", report)
    print("wrote", path)


if __name__ == "__main__":
    main()
