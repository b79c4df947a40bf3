"""``bssrdf demo``: synthesise a noisy marble cube, fit it, sample the posterior, write a report."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

TRUTH = "marble"


def report_figure(path, target, fitted, exposure, corner_png):
    """One readable figure: target | fit | signed z-score of the residual (colour bar) | corner plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bssrdf_jax import io

    mask = target.mask
    variance = np.sum(target.noise_std.astype(np.float64) ** 2, axis=-1)
    z = np.sum(fitted - target.image, axis=-1) / np.sqrt(np.where(variance > 0, variance, np.nan))
    z = np.where(mask, z, np.nan)
    limit = max(3.0, float(np.nanpercentile(np.abs(z), 99))) if np.any(mask) else 3.0
    fig = plt.figure(figsize=(19, 5.6))
    grid = fig.add_gridspec(1, 4, width_ratios=[1, 1, 1.2, 1.45], wspace=0.08)
    for k, (image, title) in enumerate(((target.image, "target"), (fitted, "least-squares fit"))):
        ax = fig.add_subplot(grid[k])
        ax.imshow(io.srgb_encode(image * 2.0**exposure), interpolation="nearest")
        ax.set_title(title, fontsize=13)
        ax.set_axis_off()
    ax = fig.add_subplot(grid[2])
    shown = ax.imshow(z, cmap="RdBu_r", vmin=-limit, vmax=limit, interpolation="nearest")
    ax.set_title("(fit - target) / noise std", fontsize=13)
    ax.set_axis_off()
    fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02, label="z-score")
    ax = fig.add_subplot(grid[3])
    ax.imshow(plt.imread(corner_png))
    ax.set_title("posterior (MCMC), truth marked", fontsize=13)
    ax.set_axis_off()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)


def run_demo(
    out: Path,
    size: int = 64,
    steps: int = 2000,
    walkers: int = 32,
    fit_samples: int = 65536,
    target_samples: int = 262144,
    model=None,
) -> dict:
    import bssrdf_jax as bj
    import data_synth
    import fitting
    from bssrdf_jax import io

    model = bj.models.resolve_model(bj.models.DEFAULT_MODEL if model is None else model)

    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    truth = bj.materials.get(TRUTH)
    scene = data_synth.scenes.cube(size=size)
    print(
        f"[1/3] synthesising the target: {TRUTH} cube, {size}x{size}, shot noise, independent samples",
        flush=True,
    )
    target = data_synth.make_target(
        scene,
        truth,
        backend="bssrdf",
        noise="shot:2e4",
        seed=7,
        n_samples=target_samples,
        scene_spec={"name": "cube", "kwargs": {"size": size}},
        model=model,
    )
    data_synth.save_target(target, out / "target")
    stages = {"synthesise_target": time.perf_counter() - t_start}
    print(
        f"[2/3] fit ({model.name}, {fit_samples} surface samples, the renderer's own error from re-preparations)",
        flush=True,
    )
    t0 = time.perf_counter()
    result = fitting.fit(target, scene, model=model, render=fitting.Render(n_samples=fit_samples))
    fit_seconds = stages["fit_incl_prepare_and_compile"] = time.perf_counter() - t0
    prepared = result.renderables[0].prepared
    print(
        f"      {result.iterations} iterations, {fit_seconds:.1f} s (incl. preparation and compile)",
        flush=True,
    )
    print(f"[3/3] MCMC: {walkers} walkers x {steps} steps", flush=True)
    t0 = time.perf_counter()
    chain = fitting.mcmc(result, n_walkers=walkers, n_steps=steps, seed=1)
    stages["mcmc_incl_compile"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    chain.save(out / "chain.npz")
    chain.corner_plot(out / "corner.png", truth=truth)

    fitted = np.asarray(bj.render(prepared, result.material, model=model))
    exposure = io.auto_exposure(target.image, target.mask)
    io.write_image(out / "target.png", target.image, exposure=exposure)
    io.write_image(out / "fitted.png", fitted, exposure=exposure)
    figure = report_figure(out / "report.png", target, fitted, exposure, out / "corner.png")

    rows = []
    for key in ("sigma_a", "sigma_s"):
        for c, channel in enumerate("RGB"):
            true = float(np.asarray(getattr(truth, key))[c])
            ls = float(np.asarray(getattr(result.material, key))[c])
            se = float(result.stderr[key][c])
            q16, q50, q84 = (chain.summary[key][q][c] for q in ("q16", "q50", "q84"))
            rows.append(
                {
                    "coefficient": f"{key}[{channel}]",
                    "true": true,
                    "least_squares": ls,
                    "stderr": se,
                    "mcmc_median": q50,
                    "mcmc_q16": q16,
                    "mcmc_q84": q84,
                    "mcmc_std": chain.summary[key]["std"][c],
                    "relative_error": ls / true - 1.0,
                    "covered_68": bool(q16 <= true <= q84),
                }
            )
    report = {
        "truth": TRUTH,
        "size": size,
        "fit": result.summary(),
        "fit_seconds_incl_prepare_and_compile": fit_seconds,
        "mcmc": {
            "walkers": walkers,
            "steps": steps,
            "seconds": chain.seconds,
            "acceptance_fraction": chain.acceptance_fraction,
            "autocorr_time": chain.autocorr_time.tolist(),
            "burn_in": chain.burn_in,
            "thin": chain.thin,
            "warnings": chain.warnings,
        },
        "table": rows,
        "stages_seconds": {**stages, "report": time.perf_counter() - t0},
        "total_seconds": time.perf_counter() - t_start,
    }
    io.write_json(out / "report.json", report)
    lines = [
        f"# bssrdf demo: {TRUTH} cube, {size}x{size}",
        "",
        f"Target: this renderer with independent surface samples ({target_samples}) and shot noise (2e4 photons",
        f"per unit radiance); fit: {fit_samples} samples. Units mm^-1. Total {report['total_seconds']:.0f} s.",
        "",
        "| coefficient | true | least squares ± stderr | MCMC median [16%, 84%] | rel. error | in 68% |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['coefficient']} | {r['true']:.4g} | {r['least_squares']:.4g} ± {r['stderr']:.2g} | "
            f"{r['mcmc_median']:.4g} [{r['mcmc_q16']:.4g}, {r['mcmc_q84']:.4g}] | {100 * r['relative_error']:+.2f}% | "
            f"{'yes' if r['covered_68'] else 'no'} |"
        )
    lines += [
        "",
        f"MCMC acceptance {chain.acceptance_fraction:.2f}, autocorrelation time "
        f"{np.max(chain.autocorr_time):.0f} steps, burn-in {chain.burn_in}, thin {chain.thin}.",
        f"{sum(r['covered_68'] for r in rows)} of {len(rows)} 68% intervals contain the truth (about 4 of 6 is "
        "what calibrated intervals give; 2 to 6 are all common). The intervals carry the target's shot noise "
        + (
            "and the fit renderer's own error from its finite surface samples (estimated from re-preparations)."
            if result.renderer_error is not None
            else "(the fit renderer's own error from its finite surface samples was too small to matter here)."
        ),
        "",
        f"Goodness of fit ({result.model.name}): {result.adequacy.message}.",
        *[f"- warning: {w}" for w in result.warnings + chain.warnings],
        "",
        f"![target, fit, residual z-score and posterior]({figure.name})",
        "",
        "report.png: the target, the least-squares fit and their difference as a signed z-score (channels summed, "
        "over the summed noise std), with the posterior's corner plot; also target.png, fitted.png, corner.png.",
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return report
