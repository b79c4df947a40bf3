"""Does the layered core's path table carry a bias that its tables' error cannot see?

    python -m benchmarks.layered_interpolation [--seeds 2,3,4,5] [--configs 1.25:smooth,1.25:raw,1.1:smooth]

``fit_layers(..., table_error=N)`` estimates the tables' error from the spread of fits over N
tables of other seeds: a bias common to every table (the sigma_t ladder's interpolation, its
cubic-spline smoothing, the albedo nodes) is not in it.  Here, for benchmarks.layered's core
(the index-matched two-layer sphere, the outer layer known; its calibration misses lie low), at
each seed: the core's table (``trace_paths(..., region="core")``, 256 spp, the ladder the fit
traces around the truth: its sigma_t / 2 .. x 2) at the truth against the walk at the truth's
exact coefficients with the same random numbers (``walk_direct(..., alpha0=table.alpha0)``, an
unbiased estimate), per ``<sigma_t_ratio>:<smooth|raw>`` (``smooth_sigma_t``).  Reported: the
mean radiance error, and the shift it gives a fit, linearised at the truth, (J^T W J)^-1 J^T W
(walk - table) with W the inverse variance of a calibration target (Mitsuba, seed 2001, shot
noise 1e5), in that target's noise standard errors.  Over seeds the mean is the tables' common
bias (the walk is unbiased); the spread is their noise, which table_error does carry.
Writes benchmarks/results/layered_interpolation.json.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", default="2,3,4,5")
    parser.add_argument(
        "--configs", default="1.25:smooth,1.25:raw,1.1:smooth", help="<sigma_t_ratio>:<smooth|raw>, ..."
    )
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=256)
    args = parser.parse_args(argv)
    configs = []
    for c in args.configs.split(","):
        ratio, mode = c.split(":")
        if mode not in ("smooth", "raw") or not float(ratio) > 1:
            raise SystemExit(f"--configs: each is <ratio > 1>:<smooth|raw>, got {c!r}")
        configs.append((float(ratio), mode))
    import bssrdf_jax as bj
    import data_synth

    skin1, skin2 = bj.materials.get("Skin1"), bj.materials.get("Skin2")
    scene = data_synth.scenes.two_layer_sphere(
        size=args.size,
        outer=bj.Material(skin1.sigma_a, skin1.sigma_s, 0.0, 1.0),
        core=bj.Material(skin2.sigma_a, skin2.sigma_s, 0.0, 1.0),
    )
    truth = scene.region("core").medium
    sigma_t = np.asarray(truth.sigma_t, np.float64)
    target = data_synth.make_target(
        scene, None, backend="mitsuba", noise="shot:1e5", spp=32, passes=64, seed=2001, progress=False
    )
    theta = jnp.log(jnp.concatenate([jnp.asarray(truth.sigma_a), jnp.asarray(truth.sigma_s)]))
    report = {"machine": machine(), "settings": vars(args), "truth_sigma_t": sigma_t.tolist(), "configs": {}}
    for ratio, mode in configs:
        runs = []
        for seed in [int(s) for s in args.seeds.split(",")]:
            t0 = time.perf_counter()
            table = bj.trace_paths(
                scene,
                truth,
                sigma_t_range=(sigma_t.min() / 2, sigma_t.max() * 2),
                sigma_t_ratio=ratio,
                spp=args.spp,
                seed=seed,
                progress=False,
                region="core",
                smooth_sigma_t=mode == "smooth",
            )
            direct, _ = bj.transport.walk_direct(
                scene, truth, spp=args.spp, seed=seed, alpha0=table.alpha0, region="core"
            )

            def render(t, table=table):
                material = bj.Material(jnp.exp(t[:3]), jnp.exp(t[3:]), truth.g, truth.eta)
                return table.render_pixels(material, check=False)

            image = np.asarray(render(theta), np.float64)
            rows = np.asarray(table.pixel_index)
            weight = target.mask.reshape(-1)[rows][:, None] / target.noise_std.reshape(-1, 3)[rows]
            jac = np.asarray(jax.jacfwd(render)(theta), np.float64) * weight[..., None]
            jac = jac.reshape(-1, 6)
            covariance = np.linalg.inv(jac.T @ jac)
            shift = covariance @ jac.T @ ((direct - image) * weight).reshape(-1)
            runs.append(
                {
                    "seed": seed,
                    "mean_relative_error": (image.sum(0) / direct.sum(0) - 1).tolist(),
                    "shift_log": shift.tolist(),
                    "shift_in_noise_stderr": (shift / np.sqrt(np.diag(covariance))).tolist(),
                    "noise_stderr_log": np.sqrt(np.diag(covariance)).tolist(),
                    "sigma_t_nodes": len(table.log_sigma_t),
                    "seconds": time.perf_counter() - t0,
                }
            )
            print(
                ratio,
                mode,
                seed,
                "shift / noise stderr",
                np.round(runs[-1]["shift_in_noise_stderr"], 2),
                flush=True,
            )
        shifts = np.array([r["shift_in_noise_stderr"] for r in runs])
        errors = np.array([r["mean_relative_error"] for r in runs])
        report["configs"][f"{ratio}:{mode}"] = {
            "runs": runs,
            "shift_mean": shifts.mean(0).tolist(),
            "shift_mean_stderr": (shifts.std(0, ddof=1) / np.sqrt(len(runs))).tolist(),
            "shift_std": shifts.std(0, ddof=1).tolist(),
            "mean_relative_error_mean": errors.mean(0).tolist(),
            "mean_relative_error_stderr": (errors.std(0, ddof=1) / np.sqrt(len(runs))).tolist(),
        }
        print(
            ratio,
            mode,
            {k: np.round(v, 3) for k, v in report["configs"][f"{ratio}:{mode}"].items() if k != "runs"},
        )
        report["peak_rss_mb"] = peak_rss_mb()
        print(f"wrote {write_json('layered_interpolation.json', report)}", flush=True)


if __name__ == "__main__":
    main()
