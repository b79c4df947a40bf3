"""Generate docs/benchmarks.md and its plots from benchmarks/results/*.json (no hand-edited numbers).

python -m benchmarks --report
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DOCS = ROOT / "docs"


def _load(*names):
    for name in names:
        path = RESULTS / name
        if path.exists():
            return json.loads(path.read_text()), name
    return None, None


def _machine_line(report, name):
    from benchmarks._common import staleness

    m = report["machine"]
    script = name.replace(".json", "").replace("_quick", "")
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

    for name in ("render.json", "render_quick.json"):
        render, _ = _load(name)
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
            break

    for name in ("fit.json", "fit_quick.json"):
        fit, _ = _load(name)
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
            break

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
            "(✓/✗). The bias is the profile model's error against full transport, not noise.",
            "",
            "| material | model | σ_a bias | σ_s bias | σ_a covered | σ_s covered | reduced χ² |",
            "|---|---|---|---|---|---|---|",
        ]
        for material, data in recover["materials"].items():
            for model, row in data["models"].items():
                bias = {
                    k: " / ".join(f"{100 * b:+.0f}%" for b in row[k]["relative_bias"])
                    for k in ("sigma_a", "sigma_s")
                }
                cover = {
                    k: "".join("✓" if c else "✗" for c in row[k]["mcmc_68_covers_truth"])
                    for k in ("sigma_a", "sigma_s")
                }
                lines.append(
                    f"| {material} | `{model}` | {bias['sigma_a']} | {bias['sigma_s']} | {cover['sigma_a']} | "
                    f"{cover['sigma_s']} | {row['reduced_chi2']:.2g} |"
                )
        lines.append("")

    for name in ("single_table.json", "single_table_quick.json"):
        table, _ = _load(name)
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
            break

    profiles, _ = _load("profiles.json")
    if profiles:
        lines += [
            "## Profile models",
            "",
            "Accuracy against exact transport, and cost per evaluation: [profiles.md](profiles.md).",
            "",
        ]
        for model, data in profiles["models"].items():
            lines.append(
                f"- `{model}`: {1e3 * data['timing']['seconds']:.3f} ms per 4,096 radii x 3 channels "
                f"(compile {data['timing']['compile_s']:.2f} s)"
            )
        lines.append("")
    path = DOCS / "benchmarks.md"
    path.write_text("\n".join(lines) + "\n")
    return path
