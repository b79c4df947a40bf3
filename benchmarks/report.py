"""Generate docs/benchmarks.md and its plots from benchmarks/results/*.json (no hand-edited numbers).

python -m benchmarks --report
"""

from __future__ import annotations

import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DOCS = ROOT / "docs"


def _binomial_p(fraction, n, nominal):
    """The two-sided binomial p of covering ``fraction`` of ``n`` against the ``nominal`` level."""
    from scipy import stats

    return float(stats.binomtest(int(round(fraction * n)), n, nominal).pvalue)


def _coverage_count(fraction, n, nominal):
    """``k/n, p = ...``: the intervals covering the truth and their binomial p (:func:`_binomial_p`)."""
    return f"{int(round(fraction * n))}/{n}, p = {_binomial_p(fraction, n, nominal):.2g}"


def _column_means(rows):
    """Per-column means of a list of equal-length rows, as ``+a / +b / ...``."""
    return " / ".join(f"{sum(col) / len(col):+.2f}" for col in zip(*rows, strict=True))


def _load(*names):
    for name in names:
        path = RESULTS / name
        if path.exists():
            return json.loads(path.read_text()), name
    return None, None


def _demo_other_models(demo):
    """The same job with another profile model (``python -m benchmarks.demo --model NAME``:
    demo_NAME.json), beside the default's."""
    out = []
    for path in sorted(RESULTS.glob("demo_*.json")):
        other = json.loads(path.read_text())
        st, own = other["stages_s"], demo["stages_s"]
        out += [
            f"With `--model {other.get('model')}` ({_stamp(other, path.name)}): {other['wall_s']:.0f} s end to end "
            f"(least squares {st['least_squares_incl_compile']:.1f} s and MCMC {st['mcmc_incl_compile']:.1f} s, "
            f"against {own['least_squares_incl_compile']:.1f} s and {own['mcmc_incl_compile']:.1f} s with "
            f"`{demo.get('model')}`); worst coefficient {_pct(other['max_abs_relative_error'])} off.",
            "",
        ]
    return out


def _script(name):
    """The script that writes a results file (``fit_quick.json`` and ``fit.json``: ``fit``)."""
    script = name.replace(".json", "").replace("_quick", "").replace("_cache", "")
    return "demo" if script.startswith("demo_") else script  # demo_<model>.json: benchmarks.demo --model


def _machine_line(report, name):
    from benchmarks._common import staleness

    m = report["machine"]
    script = _script(name)
    stale = staleness(report, script)
    commit = (m.get("commit") or "unknown")[:8]
    line = (
        f"*{name}: commit {commit}; {m['cpu']}, {m['cores']} cores, Python {m['python']}, jax {m['jax']}, "
        f"numpy {m['numpy']}; command `{m['command']}`.*"
    )
    if stale:
        line += f"\n\n**Stale: {stale}. Rerun `python -m benchmarks.{script}`.**"
    return line


def _ms(x):
    return "-" if x is None else f"{1e3 * x:.1f}"


def _pct(x):
    return "-" if x is None else f"{100 * x:.2f}%"


def _spct(x):
    """A signed percentage (errors whose sign matters)."""
    return "-" if x is None else f"{100 * x:+.1f}%"


def _bias_and_cover(row):
    """Per coefficient of a recovery row: the signed biases (R / G / B) and the MCMC 68% coverage marks."""
    keys = ("sigma_a", "sigma_s")
    bias = {k: " / ".join(f"{100 * b:+.0f}%" for b in row[k]["relative_bias"]) for k in keys}
    cover = {k: "".join("✓" if c else "✗" for c in row[k]["mcmc_68_covers_truth"]) for k in keys}
    return bias, cover


def _plots(tradeoff):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    rows = tradeoff.get("forward", [])
    if rows:
        names = sorted({r["material"] for r in rows})
        fig, axes = plt.subplots(1, len(names), figsize=(6.5 * len(names), 5), squeeze=False)
        for ax, name in zip(axes[0], names, strict=True):
            sub = [r for r in rows if r["material"] == name]
            size = min(r["size"] for r in sub)
            for knob, marker in zip(
                ("n_samples", "n_bins", "n_single_nodes", "n_depth", "model", "dtype", "mode"),
                "os^vDPX",
                strict=True,
            ):
                pts = [r for r in sub if r["knob"] == knob and r["size"] == size]
                if not pts:
                    continue
                ax.loglog(
                    [r["forward_s"] for r in pts],
                    [r["error_vs_converged"]["mean_rel"] for r in pts],
                    marker=marker,
                    ls="-",
                    label=knob,
                )
                for r in pts:
                    ax.annotate(
                        str(r["value"]), (r["forward_s"], r["error_vs_converged"]["mean_rel"]), fontsize=6
                    )
            ax.set_xlabel("forward time (s, after compile)")
            ax.set_ylabel("mean relative error vs own converged render")
            ax.set_title(f"{name}, {size} px")
            ax.grid(True, which="both", alpha=0.2)
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(DOCS / "benchmarks_forward.png", dpi=110)
        out.append("benchmarks_forward.png")
    fits = tradeoff.get("fit", [])
    if fits:
        fig, ax = plt.subplots(figsize=(7, 5))
        for target, marker in zip(sorted({r["target"] for r in fits}), "os", strict=False):
            for model, color in zip(("jensen2001", "better_dipole", "pbd"), ("C3", "C0", "C2"), strict=True):
                pts = sorted(
                    [r for r in fits if r["target"] == target and r["model"] == model],
                    key=lambda r: r["n_samples"],
                )
                ax.loglog(
                    [r["fit_s"] for r in pts],
                    [r["max_rel_error"] for r in pts],
                    marker=marker,
                    color=color,
                    label=f"{model}, {target} target",
                )
        ax.set_xlabel("least-squares wall time (s, after compile)")
        ax.set_ylabel("max relative error of sigma_a, sigma_s")
        ax.grid(True, which="both", alpha=0.2)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(DOCS / "benchmarks_fit.png", dpi=110)
        out.append("benchmarks_fit.png")
    scaling = tradeoff.get("scaling", {}).get("rows", [])
    if scaling:
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        for mode, ls in (("binned", "-"), ("exact", "--")):
            for n in sorted({r["n_samples"] for r in scaling}):
                pts = sorted(
                    [r for r in scaling if r["mode"] == mode and r["n_samples"] == n],
                    key=lambda r: r["pixels"],
                )
                if len(pts) > 1:
                    axes[0].loglog(
                        [r["pixels"] for r in pts],
                        [r["forward_s"] for r in pts],
                        ls=ls,
                        marker="o",
                        label=f"{mode}, {n} samples",
                    )
            for s in sorted({r["size"] for r in scaling}):
                pts = sorted(
                    [r for r in scaling if r["mode"] == mode and r["size"] == s], key=lambda r: r["n_samples"]
                )
                if len(pts) > 1:
                    axes[1].loglog(
                        [r["n_samples"] for r in pts],
                        [r["forward_s"] for r in pts],
                        ls=ls,
                        marker="o",
                        label=f"{mode}, {s} px",
                    )
        axes[0].set_xlabel("covered pixels x (1/coverage): image pixels")
        axes[1].set_xlabel("surface samples")
        for ax in axes:
            ax.set_ylabel("forward time (s)")
            ax.grid(True, which="both", alpha=0.2)
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(DOCS / "benchmarks_scaling.png", dpi=110)
        out.append("benchmarks_scaling.png")
    return out


def write_report(quick: bool = False) -> Path:
    DOCS.mkdir(exist_ok=True)
    lines = [
        "# Benchmarks",
        "",
        "Generated by `python -m benchmarks` (`--quick` for the short mode) from `benchmarks/results/*.json`; "
        "do not edit by hand.  Steady-state times exclude compilation, which has its own column.  Each "
        "section names the machine and the command that produced it.",
        "",
    ]

    versus, _ = _load("versus_mitsuba.json")
    if versus and "accuracy" in versus["forward"]:
        f = versus["forward"]
        acc = f["accuracy"]
        inv = versus["inverse"]
        same = versus["inverse_same_reference"]
        o, mo, mm = inv["ours_on_own_target"], inv["ours_on_mitsuba_target"], inv["mitsuba_on_mitsuba_target"]

        def reach(x):
            return "not reached" if x is None else f"{x:.2f} s"

        def ratio(x):
            return "-" if x is None else f"{x:.2g}x"

        lines += [
            "## Against brute-force path tracing (Mitsuba 3 `llvm_ad_rgb`)",
            "",
            _machine_line(versus, "versus_mitsuba"),
            "",
            f"Marble cube, {versus['settings']['size']} px, index-matched. Ratios are Mitsuba's time over ours. "
            "*At equal accuracy* both are measured against the same reference (a converged Mitsuba render, or the "
            "true coefficients of a Mitsuba target); *precision* compares each renderer with its own converged answer "
            "and says how fast each converges, not how right it is.",
            "",
            "| | this library | Mitsuba 3 | ratio |",
            "|---|---|---|---|",
            f"| forward at equal accuracy: relative RMSE {_pct(acc['ours_rel_rmse_vs_mitsuba_reference'])} vs the "
            f"Mitsuba reference | {_ms(f['ours']['forward_s'])} ms (+ prepare {f['ours']['prepare_s']:.1f} s once) "
            f"| {acc['mitsuba_seconds_to_match']:.3f} s ({acc['mitsuba_spp_to_match']:.2g} spp) "
            f"| **{ratio(acc['speed_ratio_forward'])}** ({ratio(acc['speed_ratio_including_prepare'])} incl. prepare) |",
            f"| forward precision: relative RMSE {_pct(f['ours']['rel_rmse_vs_own_converged'])} vs own converged image "
            f"| {_ms(f['ours']['forward_s'])} ms | {f['mitsuba']['seconds_to_match']:.2f} s "
            f"({f['mitsuba']['spp_to_match']:.0f} spp, extrapolated) | {ratio(f['speed_ratio_forward'])} |",
            f"| inverse at equal accuracy on the Mitsuba target: time to {_pct(same['common_error'])} coefficient error "
            f"(the better of the two final errors) | {reach(same['ours_seconds'])} (least squares ends at "
            f"{_pct(mo['final_error'])}) | {reach(same['mitsuba_seconds'])} (prbvolpath + Adam, best "
            f"{_pct(mm['best_error'])} in {mm['budget_s']:.0f} s) | **{ratio(same['speed_ratio'])}** |",
            f"| inverse precision: time to 5% error, each on a target of its own model (from {_pct(inv['initial_error'])}) "
            f"| {reach(o['seconds_to_5pct'])} | {reach(mm['seconds_to_5pct'])} "
            f"| {ratio(versus.get('speed_ratio_inverse'))} {versus.get('speed_ratio_inverse_bound', '')} |",
            "",
            "The forward model is not right about full transport (its error against Mitsuba is the profile model's, "
            "[profiles.md](profiles.md), plus the half-space assumption on a 20 mm cube), so at equal accuracy Mitsuba "
            "needs few samples; the library's speed buys precision and differentiability, not accuracy.",
            "",
            "Mitsuba spp sweep: "
            + ", ".join(
                f"{p['spp']} spp {p['seconds']:.2f} s / RMSE {_pct(p['rel_rmse'])}"
                for p in f["mitsuba"]["sweep"]
            ),
            "",
        ]

    vs_model, _ = _load("model_vs_mitsuba.json")
    if vs_model and all("models" in v for v in vs_model["materials"].values()):
        lines += [
            "## Each model against Mitsuba 3 (full radiative transfer)",
            "",
            _machine_line(vs_model, "model_vs_mitsuba"),
            "",
            f"Cube, {vs_model['size']} px, Mitsuba volpath {vs_model['spp']} spp x {vs_model['passes']} passes; "
            "mean |ours / Mitsuba - 1| over the eroded mask (pixels above 2% of the maximum) and the ratio of mean radiance (R, G, B).",
            "",
            "| scene | MC rel. stderr | model | mean rel. error | radiance ratio |",
            "|---|---|---|---|---|",
        ]
        for name, entry in vs_model["materials"].items():
            for model, e in entry["models"].items():
                lines.append(
                    f"| {name} | {_pct(entry['median_mc_relative_stderr'])} | {model} | "
                    + ", ".join(f"{100 * x:.1f}%" for x in e["mean_relative_error"])
                    + " | "
                    + ", ".join(f"{x:.3f}" for x in e["mean_radiance_ratio_ours_over_mitsuba"])
                    + " |"
                )
        lines.append("")

    tradeoff, _ = _load("tradeoff.json")
    if tradeoff:
        plots = _plots(tradeoff)
        lines += [
            "## Forward-model trade",
            "",
            _machine_line(tradeoff, "tradeoff"),
            "",
            f"Base: {tradeoff['base']} (n_samples {tradeoff['settings']['base_samples']}); one knob moves at a time.",
            "",
        ]
        if "benchmarks_forward.png" in plots:
            lines += ["![forward trade](benchmarks_forward.png)", ""]
        lines += [
            "| material | px | knob | value | prepare s | compile s | forward ms | value+Jacobian s | err vs converged | rel. RMSE vs Mitsuba (eta 1) | peak RSS MB |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in tradeoff.get("forward", []):
            gt = r.get("error_vs_mitsuba_eta1")
            lines.append(
                f"| {r['material']} | {r['size']} | {r['knob']} | {r['value']} | {r['prepare_s']:.1f} | {r['compile_s']:.2f} | "
                f"{_ms(r['forward_s'])} | {r.get('jacobian_s', float('nan')):.3f} | {_pct(r['error_vs_converged']['mean_rel'])} | "
                f"{_pct(gt['rel_rmse']) if gt else '-'} | {r['peak_rss_mb']:.0f} |"
            )
        lines += [
            "",
            "Errors vs converged: mean per-pixel relative error against this model's own converged render. "
            "The Mitsuba column (index-matched copy of the scene) is dominated by the Mitsuba image's own Monte Carlo "
            f"noise at {4 * tradeoff['settings']['mitsuba_spp']} spp and the model error; per-model figures with a "
            "cleaner reference are in the section above.",
            "",
        ]
        if tradeoff.get("fit"):
            lines += [
                "## Fit-level trade",
                "",
                "Marble cube (index-matched), least squares from the default initial guess.",
                "",
            ]
            if "benchmarks_fit.png" in plots:
                lines += ["![fit trade](benchmarks_fit.png)", ""]
            lines += [
                "| target | n_samples | model | fit s | iterations | max coefficient error |",
                "|---|---|---|---|---|---|",
            ]
            for r in tradeoff["fit"]:
                lines.append(
                    f"| {r['target']} | {r['n_samples']} | {r['model']} | {r['fit_s']:.2f} | {r['iterations']} | {_pct(r['max_rel_error'])} |"
                )
            lines.append("")
        if tradeoff.get("scaling"):
            lines += ["## Scaling", ""]
            if "benchmarks_scaling.png" in plots:
                lines += ["![scaling](benchmarks_scaling.png)", ""]
            lines += ["Fitted log-log exponents (time ∝ x^k):", ""]
            for key, fits in tradeoff["scaling"]["exponents"].items():
                lines.append(
                    f"- {key}: "
                    + "; ".join(
                        f"at {k}={v} forward k={e['forward']:.2f}, prepare k={e['prepare']:.2f}"
                        for e in fits
                        for k, v in e.items()
                        if k not in ("forward", "prepare")
                    )
                )
            lines.append("")

    prep, name = _load("prepare.json", "prepare_quick.json")
    if prep:
        lines += [
            f"## Where prepare's time goes (`{name}`)",
            "",
            _machine_line(prep, name),
            "",
            "Stages of `prepare` (s) in steady state (a second call in the process), then the distance histogram "
            "four ways on the same pixels and samples: the octree walk prepare uses (histogram and near-field disk "
            "count in one walk), the walk as it was at 57c6418 (bins by log and search, no leaf fast path, a second "
            "pass for the disk count), a compiled brute-force loop over every pair (numba, the same binning: the "
            "bound for any method that looks at every pair) and the first implementation (jitted-JAX scatter).",
            "",
            "| px | samples | "
            + " | ".join(prep["cases"][0]["prepare_stages_s"])
            + " | tree | tree at 57c6418 | brute force | first (JAX) |",
            "|---|---|" + "---|" * (len(prep["cases"][0]["prepare_stages_s"]) + 4),
        ]

        def timed(c, key):
            if f"{key}_s" not in c:
                return "-"
            return f"{c[f'{key}_s']:.2f} s ({c[f'{key}_pairs_per_s'] / 1e6:.0f} M pairs/s)"

        for c in prep["cases"]:
            lines.append(
                f"| {c['size']} | {c['samples']} | "
                + " | ".join(f"{v:.2f}" for v in c["prepare_stages_s"].values())
                + " | "
                + " | ".join(timed(c, k) for k in ("tree", "former_tree", "brute_force", "former_jax"))
                + " |"
            )
        first = prep["cases"][0]
        if "prepare_first_call_stages_s" in first:
            lines += [
                "",
                f"{first['size']} px, {first['samples']:,} samples: the first call in a process takes "
                f"{first['prepare_first_call_stages_s']['total']:.2f} s (compiles included), a call after a "
                f"change of camera ({first['size'] - 1} px: new array shapes) "
                f"{first['prepare_new_camera_stages_s']['total']:.2f} s.",
            ]
        lines += [
            "",
            "Largest histogram difference over the largest bin, tree vs brute force: "
            + ", ".join(
                f"{c['samples']} samples {c['tree_vs_brute_force_max_abs_diff_over_max']:.1e}"
                for c in prep["cases"]
            )
            + "; tree vs the tree at 57c6418: "
            + ", ".join(
                f"{c['samples']} samples {c.get('tree_vs_former_tree_max_abs_diff_over_max', float('nan')):.1e}"
                for c in prep["cases"]
            )
            + " (a sample at a bin edge may land on either side in float rounding).",
            "",
        ]

    render, name = _load("render.json", "render_quick.json")
    if render:
        lines += [
            f"## Renderer benchmark (`{name}`)",
            "",
            _machine_line(render, name),
            "",
            "| px | samples | prepare s | binned fwd ms | binned value+Jac s | exact fwd s | binned vs exact | binned err vs converged | peak RSS MB |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for c in render["cases"]:
            lines.append(
                f"| {c['size']} | {c['samples']} | {c['prepare_s']:.1f} | {_ms(c['binned_forward_s'])} | "
                f"{c['binned_value_jacobian_s']:.3f} | {c['exact_forward_s']:.2f} | {_pct(c['binned_error_vs_exact'])} | "
                f"{_pct(c['binned_error_vs_converged'])} | {c['peak_rss_mb']:.0f} |"
            )
        lines.append("")

    fit, name = _load("fit.json", "fit_quick.json")
    if fit:
        lines += [
            f"## Fit and MCMC (`{name}`)",
            "",
            _machine_line(fit, name),
            "",
            "```json",
            json.dumps({k: v for k, v in fit.items() if k != "machine"}, indent=1)[:3000],
            "```",
            "",
        ]

    samplers, name = _load("samplers.json", "samplers_quick.json")
    if samplers:
        st = samplers["settings"]
        em, nu = samplers["emcee"], samplers["nuts"]
        agree = samplers["agreement"]
        lines += [
            f"## emcee against NUTS (`{name}`)",
            "",
            _machine_line(samplers, name),
            "",
            f"The fit benchmark's posterior ({st['size']} px marble cube, 6 parameters, compressed likelihood, "
            f"{st['precision']}): emcee {st['emcee']['walkers']} walkers x {st['emcee']['steps']:,} steps; NUTS "
            f"(blackjax {st['blackjax']}, window adaptation) {st['nuts']['chains']} chains x "
            f"({st['nuts']['warmup']} warm-up + {st['nuts']['draws']:,} draws). ESS: ArviZ bulk, the smallest over "
            "the parameters (emcee: walkers as chains, after burn-in).",
            "",
            "| sampler | setup + compile s | run s | min bulk ESS | min tail ESS | max R-hat | ESS / s (sampling) | "
            "ESS / s (with burn-in or warm-up) | evaluations |",
            "|---|---|---|---|---|---|---|---|---|",
            f"| emcee | {em['wall_s'] - em['sampling_s']:.1f} | {em['sampling_s']:.1f} | {em['min_ess_bulk']:.0f} | "
            f"{min(d['ess_tail'] for d in em['diagnostics'].values()):.0f} | "
            f"{max(d['r_hat'] for d in em['diagnostics'].values()):.3f} | {em['min_ess_bulk_per_s']:.0f} | "
            f"{em['min_ess_bulk_per_s_with_burn_in']:.0f} | {em['log_prob_evaluations']:,} log-densities |",
            f"| NUTS | {nu['compile_s']:.1f} | {nu['total_s']:.1f} (warm-up {nu['warmup_s']:.1f}) | "
            f"{nu['min_ess_bulk']:.0f} | {min(d['ess_tail'] for d in nu['diagnostics'].values()):.0f} | "
            f"{max(d['r_hat'] for d in nu['diagnostics'].values()):.3f} | {nu['min_ess_bulk_per_s']:.0f} | "
            f"{nu['min_ess_bulk_per_s_with_warmup']:.0f} | {nu['gradient_evaluations']:,} gradients "
            f"({nu['mean_leapfrog_steps']:.1f} per draw, acceptance {nu['acceptance']:.2f}, "
            f"{nu['divergences']} divergences) |",
            "",
            "The two posteriors agree: mean differences "
            + ", ".join(f"{x:+.2f}" for x in agree["mean_difference_in_std"])
            + " posterior stds, std ratios (NUTS / emcee) "
            + ", ".join(f"{x:.2f}" for x in agree["std_ratio_nuts_over_emcee"])
            + f" ({', '.join(samplers['names'])}).",
            "",
        ]

    recover, _ = _load("recover_mitsuba.json")
    if recover and all("models" in v for v in recover["materials"].values()):
        lines += [
            "## Recovery from Mitsuba 3 targets",
            "",
            _machine_line(recover, "recover_mitsuba.json"),
            "",
            f"Cube {recover['settings']['size']} px, index-matched, directional light; the target is Mitsuba's "
            "volumetric path tracing (full transport), its noise std the Monte Carlo error plus shot noise. "
            "Least-squares bias of each coefficient (R, G, B) and whether the MCMC 68% interval covers the truth "
            "(✓/✗), and the fit's adequacy verdict (reduced χ² against its expected spread, residual structure). "
            "The bias is the profile model's error against full transport, not noise; every such fit says it is "
            "inadequate. The shot noise's std is floored at one photon count (below it a pixel reads 0 whatever it "
            "expects: a Mitsuba estimate of 1e-39 for a deep skin1 pixel, exact ~1e-9, had given a zero reading a "
            "1e13σ residual, and skin1 fits ran to σ_s → 0 with reduced χ² up to 4e21). The own-shape "
            "model on the same kind of target: next section.",
            "",
            "| material | model | σ_a bias | σ_s bias | σ_a covered | σ_s covered | reduced χ² | verdict |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for material, data in recover["materials"].items():
            for model, row in data["models"].items():
                bias, cover = _bias_and_cover(row)
                lines.append(
                    f"| {material} | `{model}` | {bias['sigma_a']} | {bias['sigma_s']} | {cover['sigma_a']} | "
                    f"{cover['sigma_s']} | {row['reduced_chi2']:.2g} | {row.get('adequacy', {}).get('verdict', '–')} |"
                )
        lines.append("")
        settings = recover["settings"]
        if all(
            row.get("with_discrepancy") for d in recover["materials"].values() for row in d["models"].values()
        ):
            lines += [
                f"**With a model discrepancy** (`fitting.model_discrepancy`: a smooth multiplicative field, "
                f"polynomials of degree {settings.get('discrepancy_degree')} in the surface position per channel, "
                f"prior RMS {settings.get('discrepancy_std')}, marginalised as a low-rank covariance; built at the "
                "plain fit and refitted twice), the same targets: bias, MCMC 68% coverage, and the verdict on the "
                "whitened residuals.",
                "",
                "| material | model | σ_a bias | σ_s bias | σ_a covered | σ_s covered | reduced χ² | verdict | fit + MCMC s |",
                "|---|---|---|---|---|---|---|---|---|",
            ]
            for material, data in recover["materials"].items():
                for model, full in data["models"].items():
                    row = full["with_discrepancy"]
                    bias, cover = _bias_and_cover(row)
                    chi2 = row["adequacy"]["reduced_chi2"]
                    lines.append(
                        f"| {material} | `{model}` | {bias['sigma_a']} | {bias['sigma_s']} | {cover['sigma_a']} | "
                        f"{cover['sigma_s']} | {'–' if chi2 is None else f'{chi2:.2g}'} | {row['adequacy']['verdict']} | "
                        f"{row['fit_s'] + row['mcmc_s']:.0f} |"
                    )
            lines.append("")

    own, _ = _load("own_shape.json")
    if own:
        lines += [
            "## Exact transport in the object's own shape (path tables) vs Mitsuba 3",
            "",
            _machine_line(own, "own_shape.json"),
            "",
            f'Cube {own["settings"]["size"]} px: index-matched under the directional light, and ("eta 1.5, '
            'environment") behind a smooth η = 1.5 boundary under a uniform environment (a delta light cannot '
            "be reached through it). Reference: Mitsuba 3 volpath without Russian roulette (with it, volpath is "
            "several % low at albedo 0.999: data_synth/_mitsuba.py), each channel rendered with a grey medium, "
            f"{own['settings']['passes']} passes of {own['settings']['mitsuba_spp']} spp (η = 1.5: "
            f"{own['settings'].get('dielectric_mitsuba_spp', '–')}); table: {own['settings']['spp']} paths per "
            "pixel and extinction node. Forward: the table at the truth against the reference (mean radiance "
            "ratio; per-pixel z = difference / combined Monte Carlo std, over all pixels and over the pixels a "
            "fit keeps: table relative std ≤ `fitting.TABLE_RELATIVE_STD` = 10%; elsewhere, on faces far from "
            "the light, the table's estimate is heavy-tailed). Interpolation: the table against a direct walk at "
            "the truth's exact coefficients (same random numbers). Inverse: `fitting.fit_own_shape` (a pbd fit as "
            "the start, or the brightness guess when that fit runs off), tracing included"
            + (
                f", with the tables' correlated error estimated from {own['settings']['table_error']} tables "
                "(`table_error=`; max |z| without it in brackets: from the fit's variance less the tables', "
                "left out where that is negative)"
                if own["settings"].get("table_error")
                else ""
            )
            + ". "
            "Goals (issue 14): mean within 1%, z mean within ±0.1, z std 0.8–1.25; σ_s within 5%, σ_a within 10%.",
            "",
            "| case | mean ratio (R/G/B) | z mean (all / kept) | z std (all / kept) | kept pixels "
            "| interpolation error | σ_a bias | σ_s bias "
            "| max abs z (σ_a, σ_s) | MCMC 68% covers (σ_a, σ_s) | reduced χ² | fit s (with tracing) "
            "| trace s | eval ms |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        covered = total = 0
        for material, d in own["materials"].items():
            f, inv = d["forward"], d["inverse"]
            marks = "–"
            if "mcmc_68_covers_truth" in inv["sigma_a"]:
                flags = {k: inv[k]["mcmc_68_covers_truth"] for k in ("sigma_a", "sigma_s")}
                marks = ", ".join("".join("✓" if c else "✗" for c in flags[k]) for k in flags)
                covered += sum(sum(v) for v in flags.values())
                total += sum(len(v) for v in flags.values())
            kept_mean = f.get("reliable_z_mean", [float("nan")] * 3)
            kept_std = f.get("reliable_z_std", [float("nan")] * 3)
            lines.append(
                f"| {material} | {' / '.join(f'{r:.3f}' for r in f['mean_ratio'])} | "
                f"{' / '.join(f'{z:+.2f}' for z in f['z_mean'])} ; {' / '.join(f'{z:+.2f}' for z in kept_mean)} | "
                f"{' / '.join(f'{z:.2f}' for z in f['z_std'])} ; {' / '.join(f'{z:.2f}' for z in kept_std)} | "
                f"{f.get('reliable_pixels', '–')} of {f['pixels']} | "
                f"{' / '.join(f'{100 * e:+.2f}%' for e in d['interpolation']['mean_relative_error'])} | "
                f"{' / '.join(_spct(b) for b in inv['sigma_a']['relative_bias'])} | "
                f"{' / '.join(_spct(b) for b in inv['sigma_s']['relative_bias'])} | "
                f"{_max_z(inv, 'sigma_a')}, {_max_z(inv, 'sigma_s')} | "
                f"{marks} | "
                f"{inv['reduced_chi2']:.2f} | {inv['seconds_with_tracing']:.0f} | {d['trace']['seconds']:.1f} | "
                f"{d['evaluation_ms']:.2f} |"
            )
        lines += [
            "",
            "The fast models' error on this scene at the fitted material (mean radiance vs the path table, R/G/B): "
            + "; ".join(
                f"{material}: "
                + ", ".join(
                    f"`{m}` {' / '.join(_spct(v) for v in e['mean'])}"
                    for m, e in d["inverse"]["fast_model_error"].items()
                )
                for material, d in own["materials"].items()
            )
            + f". Peak memory {own['peak_rss_mb']:.0f} MiB."
            + _independent_z_sentence(own)
            + _pooling_sentence(own)
            + (f" MCMC 68% intervals cover the truth for {covered} of {total} coefficients." if total else "")
            + (
                " Mitsuba prbvolpath + Adam (lr 0.02, 8 spp per step) on the same target from the same start "
                "for the same wall time, largest coefficient error final (best on the way) against the "
                "own-shape fit's: "
                + "; ".join(
                    f"{material}: {100 * d['inverse']['adam']['final_max_error']:.0f}% "
                    f"({100 * d['inverse']['adam']['best_max_error']:.0f}%, "
                    f"{d['inverse']['adam']['iterations']} steps in {d['inverse']['adam']['budget_s']:.0f} s) vs "
                    f"{100 * d['inverse']['adam']['own_shape_max_error']:.0f}%"
                    for material, d in own["materials"].items()
                    if "adam" in d["inverse"]
                )
                + "."
                if any("adam" in d["inverse"] for d in own["materials"].values())
                else ""
            ),
            "",
        ]

    lines += _z_scores_section()
    lines += _layered_section()
    lines += _layered_fast_section()

    table, name = _load("single_table.json", "single_table_quick.json")
    if table:
        lines += [
            f"## Single scattering tabulated over path length (`{name}`)",
            "",
            _machine_line(table, name),
            "",
            "`single_intervals` (fits with g fixed; default 64) against the direct segment integrals, side "
            "by side: one batched render of 16 walkers (half an emcee step), errors of the single-scattering "
            "term (pixels above 1% of its brightest) and of the whole image (pixels above 0.1% of the "
            "brightest), the least-squares fit, and 1,000 emcee steps of 32 walkers.",
            "",
        ]
        for case in table["cases"]:
            lines += [
                f"{case['material']}, {case['size']} px ({case['pixels']} pixels):",
                "",
                "| intervals | tabulate s | 16-walker render ms | speed-up | single total err | single p99 err "
                "| single max err | image max err | fit s | fit vs direct | MCMC ms/step |",
                "|---|---|---|---|---|---|---|---|---|---|---|",
            ]
            for r in case["rows"]:
                lines.append(
                    f"| {r['single_intervals'] or 'direct'} | {r['tabulate_s']:.2f} | {r['batched_render_ms']:.2f} | "
                    f"{r['batched_speedup_vs_direct']:.1f}x | {_pct(r.get('single_total_rel_error'))} | "
                    f"{_pct(r.get('single_pixel_rel_error_p99'))} | {_pct(r.get('single_pixel_rel_error_max'))} | "
                    f"{_pct(r.get('image_pixel_rel_error_max'))} | {r['fit_s']:.2f} | "
                    f"{_pct(r['fit_rel_difference_vs_direct'])} | "
                    + (
                        f"{r['mcmc_ms_per_step']:.1f} ({r['mcmc_likelihood']}) |"
                        if "mcmc_ms_per_step" in r
                        else "- |"
                    )
                )
            lines.append("")

    profiles, _ = _load("profiles.json")
    if profiles and "render_cost" in profiles:
        cost = profiles["render_cost"]
        lines += [
            "## Profile models",
            "",
            _machine_line(profiles, "profiles.json"),
            "",
            "Accuracy against exact transport: [profiles.md](profiles.md). Cost inside a render (marble cube, "
            f"{cost['size']} px, binned, after compile; compile in brackets):",
            "",
            "| model | forward ms | value + Jacobian ms |",
            "|---|---|---|",
        ]
        for model, t in cost["models"].items():
            lines.append(
                f"| {model} | {1e3 * t['forward_s']:.2f} ({t['forward_compile_s']:.1f} s) | "
                f"{1e3 * t['value_jacobian_s']:.2f} ({t['value_jacobian_compile_s']:.1f} s) |"
            )
        lines.append("")
    for name, what in (
        ("halfspace_tables.json", "shipped with the package"),
        ("halfspace_tables_cache.json", "walked on demand (the default photon count), into the user cache"),
    ):
        tables, _ = _load(name)
        if tables:
            lines += [
                f"## Half-space tables {what} (`{name}`)",
                "",
                _machine_line(tables, name),
                "",
                "| g | eta | incidence cosine | walk | photons | walk s | file KB | truncated fraction |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for r in tables["tables"]:
                rung = "deep" if r.get("ladder_top") is None else f"ladder {r['ladder_top']:g}"
                lines.append(
                    f"| {r['g']:g} | {r['eta']:g} | {r.get('incidence_cosine', 1.0):g} | {rung} | {r['photons']:,} | "
                    f"{r['walk_s']:.0f} | {r['bytes'] / 1024:.0f} | {r['truncated_fraction']:.1e} |"
                )
            lines.append("")
    lines += _calibration_section()
    demo, _ = _load("demo.json")
    if demo:
        st = demo["stages_s"]
        lines += [
            "## The main job (`demo.json`)",
            "",
            _machine_line(demo, "demo.json"),
            "",
            f"`bssrdf demo` ({demo['size']} px marble cube) end to end in a fresh process: {demo['wall_s']:.0f} s "
            "wall ("
            + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in st.items())
            + "); worst recovered "
            f"coefficient {_pct(demo['max_abs_relative_error'])} off, {demo['covered_68']} of "
            f"{demo['coefficients']} 68% intervals contain the truth.",
            "",
        ]
        lines += _demo_other_models(demo)
    path = DOCS / "benchmarks.md"
    path.write_text("\n".join(lines) + "\n")
    write_readme_figures()
    return path


def _z_scores_section() -> list:
    """benchmarks/z_scores.py: the forward z metric on two unbiased estimates of one image."""
    zs, _ = _load("z_scores.json")
    if not zs:
        return []
    st = zs["settings"]
    lines = [
        "### The forward z-score, tested where there is no model error",
        "",
        _machine_line(zs, "z_scores.json"),
        "",
        f"{st['material']}, cube {st['size']} px, directional light, index-matched: one {st['spp']}-path table "
        f"(seed 1) against the mean of {st['reference_tables']} more (other seeds), all at the truth: two "
        "unbiased estimates of one image, so an unbiased z has mean 0. The table's variance from its own paths "
        f"(as the forward z above) or from {st['variance_tables']} independent tables; kept pixels judged by "
        "that variance (own: against the table; independent: against the reference).",
        "",
        "| variance | pixels | pixels (n) | z mean (R/G/B) | z std (R/G/B) | radiance ratio (R/G/B) |",
        "|---|---|---|---|---|---|",
    ]
    for key, row in zs["rows"].items():
        variance, subset = key.split("_")
        lines.append(
            f"| {variance} | {subset} | {row['pixels']} | {' / '.join(f'{z:+.3f}' for z in row['z_mean'])} | "
            f"{' / '.join(f'{z:.2f}' for z in row['z_std'])} | {' / '.join(f'{r:.4f}' for r in row['mean_ratio'])} |"
        )
    return [*lines, ""]


def _independent_z_sentence(own) -> str:
    """Forward z-scores over variances from independent renders (benchmarks/own_shape.py
    ``--independent-variance``), per case."""
    parts = []
    for material, d in own["materials"].items():
        f = d["forward"]
        if "independent_z_mean" not in f:
            continue
        parts.append(
            f"{material}: z mean {' / '.join(f'{z:+.2f}' for z in f['independent_z_mean'])}, std "
            f"{' / '.join(f'{z:.2f}' for z in f['independent_z_std'])} over {f['independent_pixels']} pixels; "
            f"kept {' / '.join(f'{z:+.2f}' for z in f['independent_reliable_z_mean'])}, std "
            f"{' / '.join(f'{z:.2f}' for z in f['independent_reliable_z_std'])} over "
            f"{f['independent_reliable_pixels']}"
        )
    if not parts:
        return ""
    blown = [
        material
        for material, d in own["materials"].items()
        if max(d["forward"].get("independent_reliable_z_std", [0.0])) > 3
    ]
    return (
        " A heavy-tailed pixel's variance estimate rises and falls with its value (a pixel that missed its "
        "rare bright paths also looks less noisy), so z over each image's own variance is biased: low from "
        "the table's, high from the reference's. The same z with the table's variance from two more tables "
        "and the reference's from a second Mitsuba render (other seeds; kept pixels judged by that variance "
        "against the reference): "
        + "; ".join(parts)
        + "."
        + (
            f" For {', '.join(blown)} an independent variance sometimes misses the rare bright paths that one "
            "image caught, and a few pixels with a near-zero variance dominate the mean: there no per-pixel "
            "z tests bias, and the test below measures what the own-variance z reads without any model error."
            if blown
            else ""
        )
    )


def _pooling_sentence(own) -> str:
    """The single-table fit and the two pooled estimates (least squares, noise-corrected) and
    which one the fit reported (fitting.pool_table_error), per case."""

    def both(values):
        return (
            f"σ_a {' / '.join(_spct(b) for b in values[:3])}, σ_s {' / '.join(_spct(b) for b in values[3:])}"
        )

    parts = []
    for material, d in own["materials"].items():
        te = d["inverse"].get("table_error", {})
        if not te.get("pooled"):
            continue
        text = f"{material}: one table {both(te['single_table_relative_bias'])}"
        if "pooled_uncorrected_relative_bias" in te:
            text += f"; pooled least squares {both(te['pooled_uncorrected_relative_bias'])}"
        if "pooled_corrected_relative_bias" in te:
            text += (
                f"; noise-corrected {both(te['pooled_corrected_relative_bias'])}; reported: "
                f"{'noise-corrected' if te['pooled_estimate'] == 'corrected' else 'least squares'} "
                f"(squared bias {te['uncorrected_squared_bias']:.2f} against the correction's "
                f"added variance {te['correction_added_variance']:.2f})"
            )
        elif "pooled_estimate" not in te:  # results from before the choice: always corrected
            text += "; reported: noise-corrected"
        parts.append(text)
    if not parts:
        return ""
    return (
        " The inverse fits above are on the table-error tables pooled (`fitting.pool_table_error`). "
        "A table's noise biases a weakly constrained fit by ~1 / paths; minimising χ² less the variance "
        "the tables' spread estimates removes that bias but adds its own noise, so the fit reports the "
        "estimate of smaller estimated mean square error (squared bias b^T S^-1 b of least squares "
        "against the correction's added variance, S the corrected estimate's covariance). Per case, "
        "bias R/G/B: " + "; ".join(parts) + "."
    )


def _max_z(inverse, key):
    """Largest |z| of a coefficient, with the one without the table error in brackets."""
    text = f"{max(abs(z) for z in inverse[key]['z']):.1f}"
    plain = inverse[key].get("z_without_table_error")
    if not plain:
        return text
    # NaN where the fit's variance less the table error's is negative (the noise-corrected fit's
    # covariance is not exactly their sum): the others' largest
    finite = [abs(z) for z in plain if math.isfinite(z)]
    return text + (f" ({max(finite):.1f})" if finite else "")


def _fits_line(entry):
    """Per region of a layered fit: signed biases and Laplace z (R / G / B) per coefficient."""
    parts = []
    for name, region in entry["regions"].items():
        for key in ("sigma_a", "sigma_s"):
            c = region[key]
            plain = c.get("z_without_table_error")
            parts.append(
                f"{name} {'σ_a' if key == 'sigma_a' else 'σ_s'} {' / '.join(_spct(b) for b in c['bias'])} "
                f"(z {' / '.join(f'{z:+.1f}' for z in c['z'])}"
                + (f"; without the table error {' / '.join(f'{z:+.1f}' for z in plain)}" if plain else "")
                + ")"
            )
    return "; ".join(parts)


def _ratios(values):
    return " / ".join(f"{v:.3f}" for v in values)


def _layered_fast_section() -> list:
    fast, _ = _load("layered_fast.json")
    if not fast:
        return []
    st = fast["settings"]
    lines = [
        "## The fast layered model (two-layer diffusion) vs the exact walk",
        "",
        _machine_line(fast, "layered_fast.json"),
        "",
        f"A planar layer of {st['layer']} over {st['base']} (a {st['box_mm'][0]:g} × {st['box_mm'][1]:g} × "
        f"{st['box_mm'][2]:g} mm box whose shell of thickness d is the layer), {st['size']} px over the middle "
        f"21 mm of its top face. Exact: the walk through the two regions ({st['spp']} paths per pixel). "
        "Models on the outer box: `bssrdf_jax.models.TwoLayerDiffusion` (the layer known), and pbd of one "
        "medium alone (what ignoring the layer gives); `tabulated` (exact half-space transport, normal "
        "incidence) of the layer alone: where the layer is thick, the floor of any profile model here (the "
        "incidence angle's and the box's error). d in mean free paths of the layer's green channel "
        f"({st['mean_free_path_mm']:.3f} mm). Mean radiance ratio to the walk per channel R / G / B (the "
        "environment's mirror reflection removed from both); in brackets the RMS per-pixel relative difference "
        "(the walk's own per-pixel noise is in the last column).",
        "",
    ]
    for setup, block in fast["setups"].items():
        title = (
            "uniform environment, eta 1.3 (measures the total diffuse reflectance)"
            if setup == "environment"
            else f"point light {st['light_height_mm']:g} mm above the face, index-matched (the profile's shape)"
        )
        lines += [
            f"**{title}**",
            "",
            "| d (mfp) | d (mm) | two-layer diffusion | pbd, layer alone | pbd, base alone | tabulated, layer alone | walk noise per pixel | walk s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for row in block["rows"]:
            cells = []
            for name in ("two_layer_diffusion", "pbd_layer_only", "pbd_base_only", "tabulated_layer_only"):
                m = row["models"].get(name)
                if m is None:
                    cells.append("–")
                    continue
                cells.append(f"{_ratios(m['mean_ratio'])} ({max(m['pixel_rel_rms']):.0%})")
            lines.append(
                f"| {row['thickness_mfp']:g} | {row['thickness_mm']:.3f} | {' | '.join(cells)} | "
                f"{max(row['walk_pixel_rel_std_rms']):.1%} | {row['walk_seconds']:.0f} |"
            )
        lines.append("")
        inverse_rows = [row for row in block["rows"] if "inverse" in row]
        if inverse_rows:
            lines += [
                "Inverse on these images: one medium's σ_a and σ_s fitted (LM, from 1.3× σ_a and σ_s / 1.3), the "
                "other known; relative error R / G / B.",
                "",
                "| d (mfp) | free | model | σ_a error | σ_s error |",
                "|---|---|---|---|---|",
            ]
            for row in inverse_rows:
                for key, r in row["inverse"].items():
                    free, model = key.split("/")
                    if "error" in r:
                        lines.append(
                            f"| {row['thickness_mfp']:g} | {free.split('_')[0]} | {model} | failed: {r['error']} | |"
                        )
                        continue
                    lines.append(
                        f"| {row['thickness_mfp']:g} | {free.split('_')[0]} | {model} | "
                        f"{' / '.join(f'{100 * v:+.0f}%' for v in r['sigma_a_rel_error'])} | "
                        f"{' / '.join(f'{100 * v:+.0f}%' for v in r['sigma_s_rel_error'])} |"
                    )
            lines.append("")
    timing = fast.get("render_timing", {})
    if timing:
        lines += [
            "Render cost on the same prepared box (binned, jitted, steady state; compile apart): two-layer "
            f"diffusion {1e3 * timing['two_layer_diffusion']['seconds']:.2f} ms, pbd "
            f"{1e3 * timing['pbd']['seconds']:.2f} ms; with the gradient in σ_a "
            f"{1e3 * timing['two_layer_diffusion_grad']['seconds']:.2f} ms and "
            f"{1e3 * timing['pbd_grad']['seconds']:.2f} ms.",
            "",
        ]
    return lines


def _layered_section() -> list:
    layered, _ = _load("layered.json")
    if not layered:
        return []
    st = layered["settings"]
    lines = [
        "## Layered objects (nested media) vs Mitsuba 3",
        "",
        _machine_line(layered, "layered.json"),
        "",
        *(
            ["**The run is not complete: only the stages below finished.**", ""]
            if layered.get("complete") is False
            else []
        ),
        f"{st['size']} px. Forward: the exact walk through the regions (`bssrdf_jax.transport.walk_direct`, "
        f"{st['spp']} paths per pixel, every region absorbing by weight) against Mitsuba volpath with nested "
        f"media (a dielectric per interface with interior and exterior media, {st['passes']} passes of "
        f"{st['mitsuba_spp']} spp, each channel a grey medium). z = difference / combined Monte Carlo std, over "
        "the pixels where the combined relative std is at least 1e-3 (below it a pixel's paths nearly all "
        "miss the media; there Mitsuba's image lies up to 5e-4 below the exact 1 of a path through clear "
        "glass, a float32 leak at mesh edges, many sigma of a near-zero error) and over all pixels. "
        "Goals (issue 17): mean within 2%, z mean within ±0.1, z std 0.8–1.25.",
        "",
        "| case | pixels | mean ratio (R/G/B) | z mean (R/G/B) | z std (R/G/B) | z mean, all pixels | walk s | Mitsuba s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, f in layered["forward"].items():
        zn, za = f["z_noisy"], f["z_all"]
        lines.append(
            f"| {label} | {zn['pixels']} of {f['pixels']} | {' / '.join(f'{r:.4f}' for r in f['mean_ratio'])} | "
            f"{' / '.join(f'{z:+.2f}' for z in zn['mean'])} | {' / '.join(f'{z:.2f}' for z in zn['std'])} | "
            f"{' / '.join(f'{z:+.2f}' for z in za['mean'])} | {f['walk_seconds']:.1f} | {f['mitsuba_seconds']:.1f} |"
        )
    independent = [
        f"{label}: z mean {' / '.join(f'{z:+.2f}' for z in f['independent_z_noisy']['mean'])}, std "
        f"{' / '.join(f'{z:.2f}' for z in f['independent_z_noisy']['std'])} "
        f"({f['independent_z_noisy']['pixels']} pixels)"
        for label, f in layered["forward"].items()
        if "independent_z_noisy" in f
    ]
    if independent:
        lines += [
            "",
            "The same z with both variances from independent renders (another walk and another Mitsuba render, "
            "other seeds; z over each image's own variance estimate is biased where pixels are heavy-tailed, "
            "see the z-score test above): " + "; ".join(independent) + ".",
        ]
    seeds, _ = _load("layered_seeds.json")
    if seeds:
        over = seeds["over_seeds"]
        lines += [
            "",
            _machine_line(seeds, "layered_seeds.json"),
            "",
            f"The {seeds['case']} at {over['seeds']} seeds ({', '.join(seeds['seeds'])}; the same renders and "
            f"settings, {seeds['settings']['size']} px), for whether one seed's z mean beside the goal is chance: "
            f"per seed the z mean lies in {' / '.join(f'{a:+.2f}…{b:+.2f}' for a, b in zip(over['z_mean_min'], over['z_mean_max'], strict=True))} "
            f"(R / G / B), averaged over the seeds {' / '.join(f'{z:+.3f}' for z in over['z_mean'])}; z std "
            f"{over['z_std_min']:.2f}–{over['z_std_max']:.2f}; the mean radiance ratio over the seeds is "
            + " / ".join(
                f"{r:.4f} ± {e:.4f}"
                for r, e in zip(over["mean_ratio"], over["mean_ratio_error"], strict=True)
            )
            + ".",
        ]
    lines += [
        "",
        "Inverse: a Mitsuba target of the index-matched two-layer sphere (skin1 1 mm over skin2) under the "
        "directional light, shot noise 1e5, fitted by `fitting.fit_layers` from 1.3× the truth's σ_a and "
        "σ_s / 1.3 (tables traced around the start; a new one when the optimum lies near a ladder's end). "
        "Bias and Laplace z per channel R / G / B.",
        "",
        "| free | table spp | result | reduced χ² | verdict | tables | pooled estimate | fit s (tracing) "
        "| MCMC 68% covers (95%) | notes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def marks(values):
        return "".join("✓" if c else "✗" for c in values)

    for e in layered["inverse"]:
        cover = "–"
        if "mcmc" in e:
            cover = "; ".join(
                f"{k.replace('sigma_a', 'σ_a').replace('sigma_s', 'σ_s')} {marks(v)}"
                + (f" ({marks(e['mcmc']['covered_95'][k])})" if "covered_95" in e["mcmc"] else "")
                for k, v in e["mcmc"]["covered_68"].items()
            )
        pooled = "–"
        if e.get("pooled_estimates"):
            pe = e["pooled_estimates"]
            pooled = "noise-corrected" if pe["chosen"] == "corrected" else "least squares"
            if "uncorrected_squared_bias" in pe:
                pooled += (
                    f" (bias² {pe['uncorrected_squared_bias']:.2f} vs added variance "
                    f"{pe['correction_added_variance']:.2f})"
                )
        elif e.get("table_error_pooled"):
            pooled = "least squares"
        notes = " ".join(
            n.split(":")[0] + (":" + n.split(":", 1)[1] if "combination" in n else "") for n in e["notes"]
        )
        chi2 = e["reduced_chi2"]
        lines.append(
            f"| {' + '.join(e['free'])}, screen {_screen(e)} | {e['spp']} | {_fits_line(e)} | {'–' if chi2 is None else f'{chi2:.2f}'} | "
            f"{e['verdict']} | {e['rounds']} | {pooled} | {e['seconds']:.0f} ({e['trace_seconds']:.0f}) | {cover} | "
            f"{notes or '–'} |"
        )
    cal = layered.get("calibration", {})

    def _n(c):
        return len(c["z"]) * len(c["z"][0]) if c.get("z") else 0

    if cal:
        lines += [
            "",
            "Calibration of the one-region fits: more Mitsuba targets (other seeds), each fitted with its own "
            "table (other seeds), Laplace z over every coefficient, the pixel screen at "
            "`max_table_relative_std=0.1` or, where marked unscreened, off (`fit_layers`' default)"
            + (
                f", the tables' own error in the likelihood (`fit_layers(..., table_error={st['table_error']})`)"
                if st.get("table_error")
                else ""
            )
            + ": "
            + "; ".join(
                f"{name} ({c['targets']} targets, {c['spp']} spp): z mean {c['z_mean']:+.2f}, std {c['z_std']:.2f}, "
                f"68% intervals cover {100 * c['covered_68']:.0f}% ({_coverage_count(c['covered_68'], _n(c), 0.6827)}), "
                f"95% cover {100 * c['covered_95']:.0f}% ({_coverage_count(c['covered_95'], _n(c), 0.9545)})"
                + (
                    f" (without the table error: z std {c['without_table_error']['z_std']:.2f}, 68% cover "
                    f"{100 * c['without_table_error']['covered_68']:.0f}%, 95% cover "
                    f"{100 * c['without_table_error']['covered_95']:.0f}%)"
                    if c.get("without_table_error")
                    else ""
                )
                + (
                    f"; emcee's 68% intervals cover {100 * c['mcmc_covered_68']:.0f}% "
                    f"({_coverage_count(c['mcmc_covered_68'], _n(c), 0.6827)}), 95% cover "
                    f"{100 * c['mcmc_covered_95']:.0f}% ({_coverage_count(c['mcmc_covered_95'], _n(c), 0.9545)})"
                    if c.get("mcmc_covered_68") is not None
                    else ""
                )
                + (
                    f", {sum(c['fitted_pixels']) / len(c['fitted_pixels']):.0f} pixels fitted on average"
                    if c.get("fitted_pixels")
                    else ""
                )
                + f", {c['seconds_per_fit']:.0f} s per fit"
                for name, c in cal.items()
                if c.get("z_mean") is not None
            )
            + ". The p values test each count against the nominal 68.27% / 95.45% as if the coefficients were "
            "independent; the six of one fit are not (they share a target and a table), so a small p is weaker "
            "evidence than it reads." + f" Peak memory {layered['peak_rss_mb']:.0f} MiB.",
        ]
    return (
        lines
        + _layered_tables_lines(cal.get("core"))
        + _layered_interpolation_lines()
        + _layered_screen_lines()
        + [""]
    )


def _layered_tables_lines(core_calibration) -> list:
    tables, _ = _load("layered_tables.json")
    if not tables or not tables.get("arms"):
        return []
    st = tables["settings"]
    lines = [
        "",
        _machine_line(tables, "layered_tables.json"),
        "",
        f"The core's calibration taken apart (`benchmarks.layered_tables`): the same {st['targets']} targets and "
        "table seeds, fitted with the targets' own noise std (Mitsuba's pass spread, which rises and falls with "
        "each heavy-tailed pixel's value, so a weighted fit leans on the pixels that came out low) or with another "
        "Mitsuba render's std (independent of the image's noise), and with N tables behind the tables' error "
        "(N - 1 degrees of freedom in its covariance), with or without the screen that leaves out pixels whose "
        "table estimate's relative std (from the table's own paths) exceeds 0.1. 'Table share': the median share "
        "of a coefficient's variance "
        "that is the tables' error; 'bias removed': the pooled estimate less its estimated bias b."
        + (
            ""
            if tables.get("complete")
            else f" **The run was stopped before its end: of its arms ({st['arms']}) only those below completed.**"
        ),
        "",
        "| std | tables | screen | z mean | z mean per coefficient (σ_a R/G/B, σ_s R/G/B) | z std | Laplace 68% | "
        "Laplace 95% | z mean, bias removed | emcee 68% | emcee 95% | table share | s per fit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for arm in tables["arms"].values():
        z = [f["z"] for f in arm["fits"]]
        n = len(z) * len(z[0])

        def count(key, nominal, arm=arm, n=n):
            return "–" if arm.get(key) is None else _coverage_count(arm[key], n, nominal)

        removed = arm.get("z_bias_removed_mean")
        lines.append(
            f"| {arm['variance']} | {arm['tables']} | {_screen(arm)} | {arm['z_mean']:+.2f} | {_column_means(z)} "
            f"| {arm['z_std']:.2f} | {count('covered_68', 0.6827)} | {count('covered_95', 0.9545)} | "
            f"{'–' if removed is None else f'{removed:+.2f}'} | {count('mcmc_covered_68', 0.6827)} | "
            f"{count('mcmc_covered_95', 0.9545)} | {arm['table_share_median']:.2f} | {arm['seconds_per_fit']:.0f} |"
        )
    if (
        core_calibration
        and core_calibration.get("z")
        and f"own:{core_calibration['table_error_tables']}" not in tables["arms"]
    ):
        lines += [
            "",
            f"The own-std, {core_calibration['table_error_tables']}-table arm with the screen is layered.json's core calibration "
            f"above (the same targets, tables and code): z mean {core_calibration['z_mean']:+.2f}, per coefficient "
            + _column_means(core_calibration["z"])
            + f", z std {core_calibration['z_std']:.2f}.",
        ]
    return lines


def _screen(arm) -> str:
    """An arm's max_table_relative_std (arms from before it was recorded ran at 0.1, then the default)."""
    screen = arm.get("max_table_relative_std", 0.1)
    return "off" if screen is None else f"{screen:g}"


def _layered_interpolation_lines() -> list:
    interp, _ = _load("layered_interpolation.json")
    if not interp or not interp.get("configs"):
        return []
    st = interp["settings"]
    lines = [
        "",
        _machine_line(interp, "layered_interpolation.json"),
        "",
        f"The core's table against the exact walk with the same random numbers, at the truth "
        f"(`benchmarks.layered_interpolation`, {st['size']} px, {st['spp']} spp, seeds {st['seeds']}): the "
        "table's bias common to every seed (ladder interpolation, spline smoothing in σ_t, albedo nodes), "
        "which `table_error` (the spread over seeds) cannot see. 'Shift': the fit's shift the table-minus-walk "
        "difference gives, linearised at the truth, in a calibration target's noise standard errors (not the "
        "fit's, which also hold the tables' error); mean over seeds ± its standard error.",
        "",
        "| σ_t ratio | σ_t smoothing | nodes | mean radiance error (R/G/B) | shift (σ_a R/G/B, σ_s R/G/B) "
        "| shift spread over seeds |",
        "|---|---|---|---|---|---|",
    ]
    for key, c in interp["configs"].items():
        ratio, mode = key.split(":")
        lines.append(
            f"| {ratio} | {'cubic spline' if mode == 'smooth' else 'none'} | {c['runs'][0]['sigma_t_nodes']} | "
            + " / ".join(
                f"{100 * m:+.3f} ± {100 * e:.3f}%"
                for m, e in zip(c["mean_relative_error_mean"], c["mean_relative_error_stderr"], strict=True)
            )
            + " | "
            + " / ".join(
                f"{m:+.2f} ± {e:.2f}" for m, e in zip(c["shift_mean"], c["shift_mean_stderr"], strict=True)
            )
            + " | "
            + " / ".join(f"{v:.2f}" for v in c["shift_std"])
            + " |"
        )
    return lines


def _layered_screen_lines() -> list:
    screen, _ = _load("layered_screen.json")
    if not screen or not screen.get("targets"):
        return []
    st = screen["settings"]
    labels = {
        "screened": "screen 0.1",
        "all": "every pixel",
        "all_without_dropped": "every pixel but the dropped",
    }
    lines = [
        "",
        _machine_line(screen, "layered_screen.json"),
        "",
        f"What the pixel screen drops on the two-layer sphere (`benchmarks.layered_screen`, {st['size']} px, "
        f"{st['spp']}-path tables, the core free, no tables' error): the calibration targets above, each fitted "
        "with the screen at 0.1, with every pixel (`fit_layers`' default), and with every pixel but those the "
        "screen dropped (the same pixel set as the screened fit, kept fixed). Blue coefficients fitted / truth "
        "(Laplace z); the dropped pixels' median target radiance against the kept pixels' (blue), their mean "
        "distance to the silhouette in pixels against the kept pixels', and their residual z at the every-pixel "
        "fit.",
        "",
        "| target | dropped | "
        + " | ".join(f"{label}: blue σ_a, σ_s" for label in labels.values())
        + " | dropped / kept radiance (B) | silhouette distance | dropped rows | residual z |",
        "|---|---|" + "---|" * len(labels) + "---|---|---|---|",
    ]
    for t in screen["targets"]:
        d = t["dropped"]
        cells = []
        for name in labels:
            f = t["fits"][name]
            cells.append(
                f"{f['pixels']} px: ×{f['ratio'][2]:.2f} ({f['z'][2]:+.1f}), ×{f['ratio'][5]:.2f} ({f['z'][5]:+.1f})"
            )
        if d["count"]:
            extra = (
                f"{d['median_radiance'][2]:.4f} / {d['kept_median_radiance'][2]:.4f} | "
                f"{d['mean_silhouette_distance']:.1f} / {d['kept_mean_silhouette_distance']:.1f} | "
                f"{min(d['rows'])}–{max(d['rows'])} | {d['residual_z_mean']:+.2f} ± {d['residual_z_std']:.2f}"
            )
        else:
            extra = "– | – | – | –"
        lines.append(f"| {t['seed']} | {d['count']} | " + " | ".join(cells) + f" | {extra} |")
    summary = screen.get("summary")
    if summary:
        apart = max(
            abs(a / b - 1)
            for t in screen["targets"]
            for a, b in zip(
                t["fits"]["screened"]["ratio"], t["fits"]["all_without_dropped"]["ratio"], strict=True
            )
        )
        lines += [
            "",
            "Worst |log(fitted / truth)| over the targets' coefficients: "
            + ", ".join(f"{labels[n]} {summary[n]['abs_log_error_max']:.2f}" for n in labels)
            + f". The fit on every pixel but the dropped and the screened fit differ by at most {100 * apart:.2f}% "
            "in any coefficient: what moves the screened fit is the pixels it leaves out, not its re-choice of "
            "them at each reweighting.",
        ]
    return lines


def _calibration_section() -> list:
    calib, _ = _load("calibration.json")
    if not calib:
        return []
    settings = calib["settings"]
    names = calib["sampling"]["names"]
    lines = [
        "## Calibration of the error bars (`calibration.json`)",
        "",
        _machine_line(calib, "calibration.json"),
        "",
        "**The renderer's own sampling error** (the demo's scene: 96 px marble cube, shot noise 2e4, "
        f"pbd, {settings['fit_single_nodes']} single-scattering nodes). {settings['seeds']} independent "
        "preparations per sample count render the truth; each render's difference from a converged one "
        f"({settings['reference_samples']:,} samples, two preparations) is projected through the least-squares "
        "solution: the coefficient error it causes, in posterior standard deviations (bias = mean over "
        "preparations +- its standard error, spread = their std). The last column is the coverage a 68% "
        "interval then has when that error is left out of the likelihood (68% when it is negligible).",
        "",
        "| samples | prepare s | pixel variance / noise variance | bias (sigmas) | spread (sigmas) | implied 68% coverage |",
        "|---|---|---|---|---|---|",
    ]
    for case in calib["sampling"]["cases"]:
        bias = ", ".join(
            f"{b:+.2f}+-{e:.2f}" for b, e in zip(case["bias_sigma"], case["bias_stderr_sigma"], strict=True)
        )
        spread = ", ".join(f"{x:.2f}" for x in case["spread_sigma"])
        cover = f"{min(case['implied_coverage_68']):.0%}-{max(case['implied_coverage_68']):.0%}"
        lines.append(
            f"| {case['samples']:,} | {case['prepare_s']:.1f} | {case['pixel_variance_over_noise']:.4f} | "
            f"{bias} | {spread} | {cover} |"
        )
    lines += [
        "",
        f"Coefficients in the order {', '.join(names)}.",
        "",
        f"**Simulation-based calibration** (Talts et al. 2018): {settings['sbc_targets']} targets per material, "
        f"{settings['sbc_size']} px cube, truths log sigma ~ N(log preset, {settings['prior_log_std']}^2); each "
        f"target is this renderer's image ({settings['target_samples']:,} independent surface samples) with shot "
        f"noise {settings['noise']}, fitted by least squares from the brightness guess with an independent "
        f"preparation of {settings['fit_samples']:,} samples and {settings['fit_single_nodes']} single-scattering "
        "nodes. Coverage of the Laplace intervals and the "
        "uniformity of the truth's rank among 99 posterior draws (chi-square over 10 bins; p < 0.01 fails):",
        "",
        "| material | coefficient | 68% covered | 95% covered | binomial p (68%, 95%) | z mean | z std | rank p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    from scipy import stats

    for entry in calib["sbc"]:
        n = entry["targets"]
        for j, name in enumerate(entry["names"]):
            p68 = _binomial_p(entry["covered_68"][j], n, 0.6827)
            p95 = _binomial_p(entry["covered_95"][j], n, 0.9545)
            lines.append(
                f"| {entry['material']} | {name} | {entry['covered_68'][j]:.0%} | {entry['covered_95'][j]:.0%} | "
                f"{p68:.2f}, {p95:.2f} | "
                f"{entry['z_mean'][j]:+.2f} | {entry['z_std'][j]:.2f} | {entry['rank_uniformity_p'][j]:.2f} |"
            )
    n = calib["sbc"][0]["targets"]
    inside = []
    for nominal, low, high in ((0.6827, 0.60, 0.76), (0.9545, 0.90, 0.985)):
        lo, hi = math.ceil(low * n - 1e-9), math.floor(high * n + 1e-9)
        inside.append(stats.binom.cdf(hi, n, nominal) - stats.binom.cdf(lo - 1, n, nominal))
    count = sum(len(e["names"]) for e in calib["sbc"])
    lines += [
        "",
        f"The binomial p tests each coverage count against the nominal 68.27% / 95.45% over {n} targets "
        "(p < 0.01 fails). The issue's bands (68%: 60-76%, 95%: 90-98.5%) are narrower than that sampling "
        f"spread at {n} targets: a perfectly calibrated method lands inside both for one coefficient with "
        f"probability {inside[0] * inside[1]:.2f}, and for all {count} with {(inside[0] * inside[1]) ** count:.2f} "
        "(independent coefficients), so the binomial and rank tests are the criterion used here.",
    ]
    lines += [
        "",
        "The goal (issue 15): 68% intervals cover in 60-76% and 95% intervals in 90-98.5% of targets. "
        + "; ".join(
            f"{e['material']}: median reduced chi^2 {e['reduced_chi2_median']:.2f}, "
            f"{e['inadequate']} of {e['targets']} fits flagged inadequate"
            for e in calib["sbc"]
        )
        + ".",
        "",
        "![SBC rank histograms](calibration.png)",
        "",
    ]
    if calib.get("renderer_error"):
        lines += [
            "**The renderer's error in the likelihood** (`fitting.renderer_error`, issue 15 item 1): the same SBC "
            f"at {settings['low_samples']:,} fit samples; each target is fitted from one preparation with the "
            f"noise only, then with the error's low-rank covariance from {settings['preparations']} "
            "re-preparations (Woodbury) in the likelihood. The last rows repeat part 2 (plain fits at "
            f"{settings['fit_samples']:,} samples) for comparison. Cost per target after the first (compile "
            "excluded).",
            "",
            "| material | fit | 68% covered | 95% covered | z mean | z std | s per target |",
            "|---|---|---|---|---|---|---|",
        ]
        part2 = {e["material"]: e for e in calib["sbc"]}
        for entry in calib["renderer_error"]:
            t = entry["seconds_per_target"]
            base = t["prepare"] + t["fit"]
            cases = (
                (f"{entry['fit_samples']:,} samples, noise only", entry["noise_only"], f"{base:.2f}"),
                (
                    f"{entry['fit_samples']:,} samples + renderer error",
                    entry["with_renderer_error"],
                    f"{base + t['renderer_error'] + t['refit']:.2f}",
                ),
                (
                    f"{settings['fit_samples']:,} samples, noise only (part 2)",
                    part2[entry["material"]],
                    f"{part2[entry['material']].get('prepare_and_fit_s_per_target', float('nan')):.2f}",
                ),
            )
            for label, cov, cost in cases:
                lines.append(
                    f"| {entry['material']} | {label} | "
                    f"{min(cov['covered_68']):.0%}-{max(cov['covered_68']):.0%} | "
                    f"{min(cov['covered_95']):.0%}-{max(cov['covered_95']):.0%} | "
                    f"{min(cov['z_mean']):+.2f}..{max(cov['z_mean']):+.2f} | "
                    f"{min(cov['z_std']):.2f}-{max(cov['z_std']):.2f} | {cost} |"
                )
        lines += [
            "",
            "Median spread of the renderer's error over the noise's posterior std, per coefficient: "
            + "; ".join(
                f"{e['material']} " + ", ".join(f"{x:.2f}" for x in e["spread_sigma_median"])
                for e in calib["renderer_error"]
            )
            + ".",
            "",
        ]
    if calib.get("single_nodes"):
        lines += [
            "**Single-scattering nodes** (the SBC's scene at each preset, one target of "
            f"{settings['target_samples']:,} samples and 32 nodes, shot noise {settings['noise']}): the shift "
            "of the fitted coefficients when the fit uses fewer nodes than 64, in posterior standard "
            "deviations (a bias the likelihood does not know of), and the steady least-squares time.",
            "",
            "| material | nodes | shift (sigmas) | fit s |",
            "|---|---|---|---|",
        ]
        for entry in calib["single_nodes"]:
            lines.append(f"| {entry['material']} | 64 | 0 (reference) | {entry['fit_s_reference']:.2f} |")
            for row in entry["rows"]:
                shift = ", ".join(f"{x:+.2f}" for x in row["shift_sigma"])
                lines.append(f"| {entry['material']} | {row['nodes']} | {shift} | {row['fit_s']:.2f} |")
        lines += ["", f"Coefficients in the order {', '.join(names)}.", ""]
    return lines


README = ROOT / "README.md"
_BEGIN = "<!-- figures: generated by benchmarks/report.py; do not edit by hand -->"
_END = "<!-- figures: end -->"


def _stamp(report, name):
    from benchmarks._common import staleness

    commit = (report["machine"].get("commit") or "unknown")[:8]
    stale = staleness(report, _script(name))
    return f"`{name}`, commit {commit}" + (f"; **stale: {stale}**" if stale else "")


def readme_figures() -> list:
    """The README's measured figures, each from its results file (with its commit)."""
    out = []
    profiles, _ = _load("profiles.json")
    if profiles and "totals" in profiles:
        out += [
            f"**Accuracy against exact half-space transport** ({_stamp(profiles, 'profiles.json')}; "
            "[docs/profiles.md](docs/profiles.md)): worst signed error of the total reflectance against "
            "adding-doubling (albedo 0.3-0.9999, g = 0) and of the radial profile against the photon tracer "
            "(0.05-20 mfp, bins with tracer error < 1%), per eta:",
            "",
            "| model | eta = 1 | eta = 1.3 | eta = 1.5 |",
            "|---|---|---|---|",
        ]
        for model in profiles["models"]:
            cells = []
            for eta in (1.0, 1.3, 1.5):
                tot = [
                    r[model]
                    for r in profiles["totals"]
                    if r["g"] == 0.0 and r["eta"] == eta and r["albedo"] >= 0.3
                ]
                prof = [
                    r["profile_all_0.05-20_se0.01"]
                    for r in profiles["models"][model]
                    if r["g"] == 0.0
                    and r["eta"] == eta
                    and r["albedo"] >= 0.3
                    and r["profile_all_0.05-20_se0.01"] is not None
                ]
                worst = lambda xs: max(xs, key=abs) if xs else None  # noqa: E731
                cells.append(f"total {_spct(worst(tot))}, profile {_spct(worst(prof))}")
            out.append(f"| `{model}` | " + " | ".join(cells) + " |")
        cost = profiles.get("render_cost")
        if cost:
            out += [
                "",
                f"Cost inside a render ({cost['size']} px marble cube, binned, after compile): "
                + "; ".join(
                    f"`{m}` {1e3 * t['forward_s']:.1f} ms forward, {1e3 * t['value_jacobian_s']:.1f} ms value + Jacobian"
                    for m, t in cost["models"].items()
                )
                + ".",
            ]
        inc = profiles.get("incidence")
        per_angle, _ = _load("incidence.json")
        if per_angle:
            rows = [r for r in per_angle["totals"] if r["incidence_cosine"] < 1.0]
            normal = max((r["normal_table_error"] for r in rows), key=abs)
            model = max((r["incidence_model_error"] for r in rows), key=abs)
            out += [
                "",
                f"The incidence angle ({_stamp(per_angle, 'incidence.json')}): the multiply scattered light of a beam "
                f"at 46-80 degrees differs from a normally incident one's by up to {_spct(normal)} (g = 0, eta 1-1.5, "
                f"albedo 0.5-0.99, photon tracer); `tabulated_incidence` is within {_spct(model)} of it "
                "([docs/profiles.md](docs/profiles.md)). Not modelled by any profile: the object's shape.",
            ]
        elif inc:
            worst60 = max(inc, key=lambda e: abs(e["rel_change_60"]))
            out += [
                "",
                "Not modelled by any profile: the incidence angle (total reflectance at 60 degrees differs from normal "
                f"incidence by up to {_spct(worst60['rel_change_60'])}, at eta {worst60['eta']}, albedo {worst60['albedo']}) "
                "and the object's shape.",
            ]
        out.append("")
    versus, _ = _load("versus_mitsuba.json")
    if versus and "accuracy" in versus.get("forward", {}):
        acc, same = versus["forward"]["accuracy"], versus["inverse_same_reference"]
        ratio = "-" if same["speed_ratio"] is None else f"{same['speed_ratio']:.2g}x"
        out += [
            f"**Against Mitsuba 3** ({_stamp(versus, 'versus_mitsuba.json')}): at equal accuracy against the same "
            f"reference, the forward render is {acc['speed_ratio_forward']:.2g}x Mitsuba's speed "
            f"({acc['speed_ratio_including_prepare']:.2g}x with prepare), the inverse {ratio}; the library's precision "
            f"(each renderer against its own converged image) is {versus['forward']['speed_ratio_forward']:.2g}x "
            "Mitsuba's. Details: [docs/benchmarks.md](docs/benchmarks.md).",
            "",
        ]
    fit, name = _load("fit.json", "fit_quick.json")
    if fit:
        out += [
            f"**Fitting** ({_stamp(fit, name)}): {fit['size']} px marble cube, {fit['fit_samples']} samples: least squares "
            f"{fit['least_squares_steady_s']:.2f} s after compile ({fit['least_squares_iterations']} iterations, first call "
            f"{fit['least_squares_first_call_s']:.1f} s); MCMC {fit['mcmc_walkers']} walkers x {fit['mcmc_steps']} steps "
            f"{fit['mcmc_s']:.0f} s ({fit['mcmc_ms_per_step']:.1f} ms per step, {fit['mcmc_likelihood']} likelihood; "
            f"{fit['mcmc_direct_ms_per_step']:.1f} ms rendering every pixel).",
            "",
        ]
    prep, name = _load("prepare.json", "prepare_quick.json")
    if prep:
        out += [
            f"**Preparation** ({_stamp(prep, name)}): "
            + "; ".join(
                f"{c['size']} px, {c['samples']:,} samples: {c['prepare_stages_s']['total']:.1f} s "
                f"(histogram {c['prepare_stages_s']['histogram']:.1f} s"
                + (
                    f"; {c['prepare_first_call_stages_s']['total']:.1f} s as the first call in a process"
                    if "prepare_first_call_stages_s" in c
                    else ""
                )
                + ")"
                for c in prep["cases"]
            )
            + ".",
            "",
        ]
    tradeoff, _ = _load("tradeoff.json")
    if tradeoff and tradeoff.get("forward"):
        rows = [
            r
            for r in tradeoff["forward"]
            if r["material"] == "marble" and r["size"] == min(x["size"] for x in tradeoff["forward"])
        ]
        out += [
            f"**Knobs** ({_stamp(tradeoff, 'tradeoff.json')}; marble cube, {rows[0]['size']} px; mean relative error "
            "against this model's converged render, forward time after compile):",
            "",
            "| knob | value | error | forward ms |",
            "|---|---|---|---|",
        ]
        for r in rows:
            if r["knob"] in ("n_samples", "n_bins", "n_single_nodes", "n_depth", "mode"):
                out.append(
                    f"| `{r['knob']}` | {r['value']} | {_pct(r['error_vs_converged']['mean_rel'])} | {_ms(r['forward_s'])} |"
                )
        out.append("")
    demo, _ = _load("demo.json")
    if demo:
        out += [
            f"**The main job** ({_stamp(demo, 'demo.json')}): `bssrdf demo` takes {demo['wall_s']:.0f} s end to end "
            f"(least squares {demo['stages_s']['least_squares_incl_compile']:.1f} s and MCMC "
            f"{demo['stages_s']['mcmc_incl_compile']:.1f} s, compiles included); worst coefficient "
            f"{_pct(demo['max_abs_relative_error'])} off.",
            "",
        ]
        out += _demo_other_models(demo)
    calib, _ = _load("calibration.json")
    if calib:
        cover = [c for e in calib["sbc"] for c in e["covered_68"]]
        cover95 = [c for e in calib["sbc"] for c in e["covered_95"]]
        out += [
            f"**Calibration** ({_stamp(calib, 'calibration.json')}): over {calib['settings']['sbc_targets']} own-model "
            f"targets per material (marble, skin1), the fit's 68% intervals cover the truth in {min(cover):.0%}-"
            f"{max(cover):.0%} and its 95% intervals in {min(cover95):.0%}-{max(cover95):.0%} of targets, per "
            "coefficient (docs/benchmarks.md, with the renderer's own sampling error by sample count).",
            "",
        ]
    layered, _ = _load("layered.json")
    if layered:
        forward = layered["forward"]
        ratios = [r for f in forward.values() for r in f["mean_ratio"]]
        z_means = [z for f in forward.values() for z in f["z_noisy"]["mean"]]
        z_stds = [z for f in forward.values() for z in f["z_noisy"]["std"]]
        best = {}
        for e in layered["inverse"]:
            key = " + ".join(e["free"]) + f" free (screen {_screen(e)})"
            if key not in best or e["spp"] > best[key]["spp"]:
                best[key] = e
        fits = []
        for key, e in best.items():
            worst_a = max(abs(b) for r in e["regions"].values() for b in r["sigma_a"]["bias"])
            worst_s = max(abs(b) for r in e["regions"].values() for b in r["sigma_s"]["bias"])
            worst_z = max(abs(z) for r in e["regions"].values() for c in r.values() for z in c["z"])
            fits.append(
                f"{key}, {e['spp']} spp: σ_s within {100 * worst_s:.0f}%, σ_a within {100 * worst_a:.0f}%, "
                f"|z| ≤ {worst_z:.1f}, {e['seconds']:.0f} s"
            )
        out += [
            f"**Layered objects** ({_stamp(layered, 'layered.json')}; {layered['settings']['size']} px): against "
            "Mitsuba's nested media (glass of milk, two-layer sphere), mean radiance ratio "
            f"{min(ratios):.4f}-{max(ratios):.4f}, per-pixel z mean {min(z_means):+.2f}…{max(z_means):+.2f}, std "
            f"{min(z_stds):.2f}-{max(z_stds):.2f}. Fits from a Mitsuba target of the two-layer sphere: "
            + "; ".join(fits)
            + " (docs/benchmarks.md).",
            "",
        ]
    fast, _ = _load("layered_fast.json")
    if fast:
        parts = []
        for setup, block in fast["setups"].items():
            ratios = [r for row in block["rows"] for r in row["models"]["two_layer_diffusion"]["mean_ratio"]]
            alone = [
                r
                for row in block["rows"]
                for name in ("pbd_layer_only", "pbd_base_only")
                for r in row["models"][name]["mean_ratio"]
            ]
            thick = [row["thickness_mfp"] for row in block["rows"]]
            label = "environment, η 1.3" if setup == "environment" else "point light, index-matched"
            parts.append(
                f"{label}: mean radiance ratio {min(ratios):.3f}-{max(ratios):.3f} over {min(thick):g}-{max(thick):g} "
                f"mean free paths (pbd of one medium alone: {min(alone):.2f}-{max(alone):.2f})"
            )
        timing = fast.get("render_timing", {})
        speed = ""
        if timing:
            speed = (
                f"; a render takes {1e3 * timing['two_layer_diffusion']['seconds']:.2f} ms against pbd's "
                f"{1e3 * timing['pbd']['seconds']:.1f} ms"
            )
        out += [
            f"**Fast layered model** ({_stamp(fast, 'layered_fast.json')}): `TwoLayerDiffusion` against the exact walk "
            f"of a flat layer of {fast['settings']['layer']} over {fast['settings']['base']}: "
            + "; ".join(parts)
            + speed
            + " (docs/benchmarks.md, with the fits).",
            "",
        ]
    tables, _ = _load("halfspace_tables.json")
    cache, _ = _load("halfspace_tables_cache.json")
    if tables:
        rows = tables["tables"]
        groups = {}
        for r in rows:
            rung = "deep walk" if r.get("ladder_top") is None else f"ladder walk at {r['ladder_top']:g}"
            if r.get("incidence_cosine", 1.0) != 1.0:
                rung += f", incidence cosine {r['incidence_cosine']:g}"
            groups.setdefault((r["g"], rung), []).append(r)

        def etas(rs):
            return ", ".join(f"{r['eta']:g}" for r in rs)

        parts = [
            f"g = {g:g}, {rung}: {len(rs)} (η {etas(rs)}), "
            + "/".join(sorted({f"{r['photons']:,}" for r in rs}))
            + " photons, "
            + f"{min(r['walk_s'] for r in rs):.0f}-{max(r['walk_s'] for r in rs):.0f} s each"
            for (g, rung), rs in sorted(groups.items())
        ]
        commits = sorted({(r.get("commit") or "unknown")[:8] for r in rows})
        # one on-demand table: its deep walk and every ladder walk (rows from before the ladder,
        # deep walks alone, are left out)
        walks, on_demand = {}, {}
        for r in cache["tables"] if cache else []:
            if r.get("incidence_cosine", 1.0) == 1.0:
                walks.setdefault((r["g"], r["eta"]), []).append(r)
        for key, rs in walks.items():
            if any(r.get("ladder_top") is None for r in rs) and any(r.get("ladder_top") for r in rs):
                on_demand[key] = sum(r["walk_s"] for r in rs)
        cache = cache if on_demand else None
        out += [
            f"**Half-space tables** ({_stamp(tables, 'halfspace_tables.json')}; rows from commits "
            f"{', '.join(commits)}): {len(rows)} files shipped, {sum(r['bytes'] for r in rows) / 1024:.0f} KB in all; "
            + "; ".join(parts)
            + (
                f". An on-demand table (every walk of one g, η) takes {min(on_demand.values()):.0f}-"
                f"{max(on_demand.values()):.0f} s ((g, η) = "
                + ", ".join(f"({g:g}, {eta:g})" for g, eta in sorted(on_demand))
                + f"; {_stamp(cache, 'halfspace_tables_cache.json')})"
                if cache
                else ""
            )
            + ".",
            "",
        ]
    return out or ["(no results yet: run `python -m benchmarks`)", ""]


def write_readme_figures() -> Path:
    text = README.read_text()
    if _BEGIN not in text or _END not in text:
        raise ValueError(f"README.md lacks the markers {_BEGIN!r} ... {_END!r}")
    head, rest = text.split(_BEGIN, 1)
    _, tail = rest.split(_END, 1)
    README.write_text(head + _BEGIN + "\n" + "\n".join(readme_figures()) + _END + tail)
    return README
