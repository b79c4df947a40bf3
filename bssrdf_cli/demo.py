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
    # the images in a row, the corner plot below at full width (readable labels and ticks)
    corner = plt.imread(corner_png)
    corner_height = 13.5 * corner.shape[0] / corner.shape[1]
    fig = plt.figure(figsize=(13.5, 4.6 + corner_height))
    grid = fig.add_gridspec(2, 3, height_ratios=[4.6, corner_height], wspace=0.08, hspace=0.06)
    for k, (image, title) in enumerate(((target.image, "target"), (fitted, "least-squares fit"))):
        ax = fig.add_subplot(grid[0, k])
        ax.imshow(io.srgb_encode(image * 2.0**exposure), interpolation="nearest")
        ax.set_title(title, fontsize=14)
        ax.set_axis_off()
    ax = fig.add_subplot(grid[0, 2])
    shown = ax.imshow(z, cmap="RdBu_r", vmin=-limit, vmax=limit, interpolation="nearest")
    ax.set_title("(fit - target) / noise std", fontsize=14)
    ax.set_axis_off()
    fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02, label="z-score")
    ax = fig.add_subplot(grid[1, :])
    ax.imshow(corner, interpolation="lanczos")
    ax.set_title("posterior (MCMC, mm^-1): 16/50/84% dashed, truth in blue", fontsize=14)
    ax.set_axis_off()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight", format="png")
    plt.close(fig)
    return Path(path)


def run_demo(
    out: Path,
    size: int = 64,
    steps: int = 500,
    walkers: int = 16,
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
    for answer in fitting.answers(result, chain):
        key, c = answer.name[:-3], "RGB".index(answer.name[-2])
        true = float(np.asarray(getattr(truth, key))[c])
        rows.append(
            {
                **answer.to_dict(),
                "true": true,
                "stderr": float(result.stderr[key][c]),
                "relative_error": answer.estimate / true - 1.0,
                "in_95": answer.contains(true),
                "in_chain_95": answer.chain_contains(true),
            }
        )
    checks = {
        "the model explains the image (goodness of fit)": result.adequacy.verdict == "consistent",
        "the chain is long enough (>= 50 autocorrelation times)": not chain.warnings,
        "the chain and the profile intervals agree on every coefficient": all(r["agree"] for r in rows),
        "the fit converged": bool(result.converged),
    }
    report = {
        "truth": TRUTH,
        "size": size,
        "fit": result.summary(),
        "fit_seconds_incl_prepare_and_compile": fit_seconds,
        "mcmc": {
            "walkers": walkers,
            "steps": steps,
            "steps_run": int(chain.chain.shape[0]),
            "seconds": chain.seconds,
            "acceptance_fraction": chain.acceptance_fraction,
            "autocorr_time": chain.autocorr_time.tolist(),
            "burn_in": chain.burn_in,
            "thin": chain.thin,
            "warnings": chain.warnings,
        },
        "table": rows,
        "checks": checks,
        "stages_seconds": {**stages, "report": time.perf_counter() - t0},
        "total_seconds": time.perf_counter() - t_start,
    }
    io.write_json(out / "report.json", report)
    failed = [name for name, ok in checks.items() if not ok]
    lines = [
        f"# bssrdf demo: {TRUTH} cube, {size}x{size}",
        "",
        "All checks passed." if not failed else f"{len(failed)} check(s) failed: " + "; ".join(failed) + ".",
        "",
        "| coefficient (mm^-1) | true | estimate | 95% interval | truth inside | MCMC median [95%] | agree |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low = "-inf" if r["low95"] is None else f"{r['low95']:.4g}"
        high = "inf" if r["high95"] is None else f"{r['high95']:.4g}"
        kind = "" if r["kind"] == "interval" else f" ({r['kind']})"
        lines.append(
            f"| {r['name']} | {r['true']:.4g} | {r['estimate']:.4g} | [{low}, {high}]{kind} | "
            f"{'yes' if r['in_95'] else 'no'} | {r['chain_median']:.4g} [{r['chain_low95']:.4g}, {r['chain_high95']:.4g}] | "
            f"{'yes' if r['agree'] else 'no: ' + r['why']} |"
        )
    inside = sum(r["in_95"] for r in rows)
    lines += [
        "",
        f"{inside} of {len(rows)} 95% intervals hold the truth (calibrated intervals miss about one in twenty).",
        "",
        "Checks:",
        *[f"- [{'x' if ok else ' '}] {name}" for name, ok in checks.items()],
        "",
        f"Goodness of fit ({result.model.name}): {result.adequacy.message}.",
        f"Target: this renderer with independent surface samples ({target_samples}) and shot noise (2e4 photons "
        f"per unit radiance); fit: {fit_samples} samples"
        + (
            ", its own sampling error in the likelihood (from re-preparations)."
            if result.renderer_error is not None
            else " (its own sampling error too small to matter here)."
        ),
        f"MCMC: {walkers} walkers x {chain.chain.shape[0]} steps, acceptance {chain.acceptance_fraction:.2f}, "
        f"autocorrelation time {np.max(chain.autocorr_time):.0f} steps, burn-in {chain.burn_in}, thin {chain.thin}.",
        f"Total {report['total_seconds']:.0f} s (fit {fit_seconds:.0f} s incl. preparation and compile, MCMC "
        f"{stages['mcmc_incl_compile']:.0f} s).",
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
