"""Profile models vs exact transport: the tables and plots of docs/profiles.md.

    python -m benchmarks.profiles [--quick]
    python -m benchmarks.profiles --docs-only   # rewrite the docs from results/profiles.json

References (tests/reference, independent of the package): the photon tracer's radial exit
profiles per scattering order (mc_profiles.npz, 2,000,000 photons per medium) and adding-doubling
total reflectance (adding_doubling.csv, iadpython with 24 quadrature points index-matched, 48 otherwise;
its own quadrature error, at most 5e-5, is in the file).  Each model's
profile is averaged over the tracer's radial bins (8-point Gauss-Legendre per bin; the tabulated
model's bins are differences of its cumulative table) and compared bin by bin where the tracer's
own relative standard error is below 1% (and, for the looser older columns, 5%).  Radii in mean
free paths 1/sigma_t.  Errors are signed: the largest |model / reference - 1|, with its sign.

Also measured, for the tabulated model's design: the exit-direction assumption (the renderer's
Fresnel-weighted diffuse exit against the walk's exit-cosine tallies), the incidence-angle
dependence (the photon tracer at 60 and 80 degrees against normal incidence), energy (where each
model's total exceeds the light that entered), and each model's cost inside a render (the 128 px
marble cube, binned forward and value + Jacobian, side by side).
Writes benchmarks/results/profiles.json, docs/profiles.md and docs/profiles.png.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import bssrdf_jax as bj  # noqa: E402
from benchmarks._common import machine, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "reference"
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
MODELS = bj.models.MODELS


def load_references():
    mc = dict(np.load(REFERENCE / "mc_profiles.npz"))
    exact = {}
    with open(REFERENCE / "adding_doubling.csv") as handle:
        for row in csv.DictReader(handle):
            exact[(float(row["albedo"]), float(row["g"]), float(row["eta"]))] = float(
                row["total_reflectance"]
            )
    return mc, exact


def material_of(albedo, g, eta):
    """The references' medium: sigma_t = 1 mm^-1, so lengths are mean free paths."""
    return bj.Material(sigma_a=1.0 - albedo, sigma_s=albedo, g=g, eta=eta)


_BOUND = {}


def bound(model, g, eta):
    """The model ready for (g, eta): the tabulated one loads (or walks) its table once."""
    key = (model, g, eta)
    if key not in _BOUND:
        _BOUND[key] = bj.models.resolve_model(model).for_material(material_of(0.5, g, eta))
    return _BOUND[key]


def _gauss_bins(edges, profile):
    lo, hi = edges[:-1, None], edges[1:, None]
    r = 0.5 * (lo + hi) + 0.5 * (hi - lo) * _GL_X[None, :]
    weight = 0.5 * (hi - lo) * _GL_W[None, :] * 2 * np.pi * r
    return (np.asarray(profile(jnp.asarray(r)))[..., 0] * weight).sum(1) / (
        np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    )


def bin_averages(edges, material, model, orders):
    """Model profile averaged over the annuli of ``edges``, channel 0."""
    if isinstance(model, bj.models.TabulatedHalfSpace):  # bins: differences of its cumulative table
        value = np.asarray(model.bins(jnp.asarray(edges), material))[:, 0] / (np.pi * np.diff(edges**2))
        if orders == "multiple":
            return value
        return value + _gauss_bins(edges, lambda r: bj.profiles.single_scattering_profile(r, material))
    return _gauss_bins(edges, lambda r: bj.profiles.radial_profile(r, material, model, orders))


def signed_worst(rel):
    rel = np.asarray(rel)
    if rel.size == 0 or np.all(np.isnan(rel)):
        return None
    i = int(np.nanargmax(np.abs(rel)))
    return float(rel[i])


def compare(model_name, config, mc, exact, index):
    albedo, g, eta = (float(x) for x in config)
    model = bound(model_name, g, eta)
    m = material_of(albedo, g, eta)
    mfp = 1.0 / (1.0 - albedo * g)  # reduced mean free path in these units
    edges = mc["edges"]
    centres = np.sqrt(edges[1:] * edges[:-1])
    row = {"albedo": albedo, "g": g, "eta": eta}
    for orders in ["all"] + (["multiple"] if model.separates_single else []):
        ref = mc["profile"][index].sum(0) if orders == "all" else mc["profile"][index][1]
        ref_err = np.sqrt((mc["stderr"][index] ** 2).sum(0)) if orders == "all" else mc["stderr"][index][1]
        ours = bin_averages(edges, m, model, orders)
        rel = np.where(ref > 0, ours / np.where(ref > 0, ref, 1) - 1, np.nan)
        for limit in (0.01, 0.05):
            good = (ref > 0) & (ref_err < limit * np.maximum(ref, 1e-300))
            for name, (a, b) in {"0.05-20": (0.05, 20.0), "0.1-10": (0.1, 10.0), "1-3": (1.0, 3.0)}.items():
                reduced = centres / mfp  # the older columns' ranges are in reduced mfp
                sel = good & (
                    (centres >= a) & (centres <= b) if limit == 0.01 else (reduced >= a) & (reduced <= b)
                )
                row[f"profile_{orders}_{name}_se{limit}"] = signed_worst(rel[sel])
                row[f"bins_{orders}_{name}_se{limit}"] = int(sel.sum())
        row[f"profile_{orders}_rel"] = rel.tolist()
        total = float(np.asarray(bj.profiles.reflectance(m, model, orders))[0])
        key = (albedo, g, eta)
        if orders == "all":
            row["total_all"] = total
            row["total_exact"] = exact.get(key)
            row["total_all_rel_err"] = None if key not in exact else total / exact[key] - 1
        else:
            row["total_multiple"] = total
            row["total_multiple_rel_err"] = total / float(mc["total"][index][1]) - 1
    if isinstance(model, bj.models.TabulatedHalfSpace):
        table = bj.models.half_space_table(g, eta, model.settings, progress=False)
        u = np.sqrt(1 - albedo)
        k = int(np.argmin(np.abs(np.log(table["u_nodes"]) - np.log(u))))
        row["table_photons"] = [int(table["n_photons"])] + [int(x) for x in table.get("ladder_photons", [])]
        row["table_total_stderr_rel"] = float(table["total_stderr"][k] / table["total"][k])
        cumulative, stderr = table["cumulative"][k], table["cumulative_stderr"][k]
        bins = np.diff(cumulative)
        bin_err = np.sqrt(np.maximum(np.diff(stderr**2), 0))  # cumulative errors are nested: differences
        radius = np.sqrt(table["radius_edges"][1:] * table["radius_edges"][:-1])
        sel = (radius >= 0.05) & (radius <= 20) & (bins > 0)
        row["table_bin_stderr_rel_0.05-20"] = [
            float(x) for x in np.percentile(bin_err[sel] / bins[sel], [50, 90, 100])
        ]
        ours = bin_averages(edges, m, model, "all")
        row["noise_0.05-20_se0.01"] = _noise_check(table, k, mc, index, ours)
    return row


def _noise_check(table, k, mc, index, ours):
    """How far the tabulated profile is from the tracer in the criterion's bins (tracer stderr
    < 1%, 0.05-20 mfp), in units of the two Monte Carlo errors together: the tracer's counting
    error and the table's own (its cumulative variance at node k, interpolated in log radius to
    the tracer's edges and differenced).  Also the number of bins beyond 3% that those errors
    alone would give an exact model (sum over bins of P(|N(0, sigma)| > 0.03 ref))."""
    from math import erfc, sqrt

    edges = mc["edges"]
    centres = np.sqrt(edges[1:] * edges[:-1])
    areas = np.pi * np.diff(edges**2)
    ref = mc["profile"][index].sum(0)
    ref_err = np.sqrt((mc["stderr"][index] ** 2).sum(0))
    good = (ref > 0) & (ref_err < 0.01 * np.maximum(ref, 1e-300)) & (centres >= 0.05) & (centres <= 20.0)
    counting = np.sqrt(ref / (float(mc["n_photons"]) * areas))
    variance = np.interp(np.log(edges), np.log(table["radius_edges"]), table["cumulative_stderr"][k] ** 2)
    table_err = np.sqrt(np.maximum(np.diff(variance), 0.0)) / areas
    sigma = np.sqrt(counting**2 + table_err**2)[good]
    diff = (ours - ref)[good]
    z = diff / sigma
    return {
        "bins": int(good.sum()),
        "beyond_3pct": int(np.sum(np.abs(diff) > 0.03 * ref[good])),
        "expected_beyond_3pct": float(
            sum(erfc(0.03 * r / (s * sqrt(2))) for r, s in zip(ref[good], sigma, strict=True))
        ),
        "sum_z2": float(np.sum(z**2)),
        "max_abs_z": float(np.max(np.abs(z))) if z.size else None,
        "table_share_of_variance": float(np.sum((table_err[good] / sigma) ** 2) / max(z.size, 1)),
    }


def totals_grid(exact):
    """Every model's total against adding-doubling, on the reference grid."""
    rows = []
    for (albedo, g, eta), value in sorted(exact.items()):
        row = {"albedo": albedo, "g": g, "eta": eta, "exact": value}
        for model in MODELS:
            total = float(
                np.asarray(bj.profiles.reflectance(material_of(albedo, g, eta), bound(model, g, eta)))[0]
            )
            row[model] = total / value - 1
        rows.append(row)
    return rows


def energy():
    """Where each model returns more light than entered (albedo -> 1)."""
    albedos = np.concatenate([1.0 - np.geomspace(1.0, 1e-6, 61)[::-1], [1.0]])
    out = []
    for eta in (1.0, 1.3, 1.5):
        for model in MODELS:
            m = bound(model, 0.0, eta)
            totals = np.array(
                [float(bj.profiles.reflectance(material_of(a, 0.0, eta), m)[0]) for a in albedos]
            )
            over = albedos[totals > 1.0]
            out.append(
                {
                    "model": model,
                    "eta": eta,
                    "max_total": float(totals.max()),
                    "albedo_at_max": float(albedos[np.argmax(totals)]),
                    "exceeds_1_from_albedo": float(over.min()) if over.size else None,
                }
            )
    return out


def exit_directions():
    """The walk's exit radiance over the renderer's assumption T(mu_o) / (pi (1 - F_dr)), by
    outside exit cosine (16 bins), for orders >= 2: ratio of normalised distributions."""
    out = []
    for eta in (1.0, 1.3, 1.5):
        table = bj.models.half_space_table(0.0, eta, progress=False)
        u_nodes = table["u_nodes"]
        mu = (np.arange(16) + 0.5) / 16
        transmit = 1 - np.asarray(bj.optics.fresnel_reflectance(mu, eta))
        assumed = transmit * mu  # flux per unit outside cosine of a diffuse inside radiance
        assumed = assumed / assumed.sum()
        for albedo in (0.9, 0.99, 0.999):
            k = int(np.argmin(np.abs(u_nodes - np.sqrt(1 - albedo))))
            entry = {"eta": eta, "albedo": float(1 - u_nodes[k] ** 2), "radius_classes": {}}
            for c, name in enumerate(("<0.3 mfp", "0.3-3 mfp", ">3 mfp", "all")):
                counts = table["exit_cosines"][k].sum(0) if name == "all" else table["exit_cosines"][k][c]
                if counts.sum() <= 0:
                    continue
                ratio = (counts / counts.sum()) / assumed
                sel = mu >= 0.2
                entry["radius_classes"][name] = {
                    "ratio": ratio.tolist(),
                    "max_deviation_mu_ge_0.2": float(np.max(np.abs(ratio[sel] - 1))),
                    "normal_over_grazing": float(ratio[-1] / ratio[3]),
                }
            out.append(entry)
    return out


def incidence(n_photons):
    """Total reflectance at 60 and 80 degrees of incidence over normal (the photon tracer)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from reference import photon_tracer

    rng = np.random.default_rng(11)
    out = []
    for eta in (1.0, 1.3, 1.5):
        for albedo in (0.5, 0.9, 0.99):
            totals = []
            for degrees in (0.0, 60.0, 80.0):
                _, tot = photon_tracer.trace(
                    albedo, 0.0, eta, n_photons, rng, cos_incidence=np.cos(np.radians(degrees))
                )
                totals.append(tot.sum() / n_photons)
            r0 = totals[0]
            out.append(
                {
                    "eta": eta,
                    "albedo": albedo,
                    "total_normal": r0,
                    "rel_change_60": totals[1] / r0 - 1,
                    "rel_change_80": totals[2] / r0 - 1,
                    "stderr_rel": float(np.sqrt(r0 * (1 - r0) / n_photons) / r0),
                }
            )
    return out


def render_cost(size):
    """Each model inside a render of the marble cube: binned forward and value + Jacobian (s).

    ``pbd_repeat``: pbd timed a second time, as its own compiled copy among the others (a null
    control): how far two timings of one model differ in this run, the resolution of its ratios."""
    import data_synth

    with jax.enable_x64(False):
        marble = bj.materials.get("marble")
        prepared = bj.prepare(data_synth.scenes.cube(size=size), eta=1.5, n_samples=16384, progress=False)
        theta = jnp.log(jnp.concatenate([marble.sigma_a, marble.sigma_s]))
        functions, out = {}, {}
        for name in (*MODELS, "pbd_repeat"):
            model = bj.models.resolve_model(name.removesuffix("_repeat")).for_material(marble)

            def pixels(t, model=model):
                m = bj.Material(jnp.exp(t[:3]), jnp.exp(t[3:]), marble.g, marble.eta)
                return bj.render_pixels(prepared, m, model=model)

            functions[name] = {"forward": jax.jit(pixels), "value_jacobian": jax.jit(jax.jacfwd(pixels))}
            out[name] = {}
            for label, fn in functions[name].items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(theta))
                out[name][f"{label}_compile_s"] = time.perf_counter() - t0
                out[name][f"{label}_s"] = np.inf
        # the models interleaved, best of 60 rounds: a few ms moves by tens of percent from one
        # moment to the next on a shared machine, and a ratio must not compare different moments;
        # in a new random order each round, since a call after a 50 ms Jacobian starts with cold
        # caches (in a fixed order the model after pbd's Jacobian paid 3-4% more)
        calls = [(name, label, fn) for name, fns in functions.items() for label, fn in fns.items()]
        order = np.random.default_rng(0)
        for _ in range(60):
            for i in order.permutation(len(calls)):
                name, label, fn = calls[i]
                t0 = time.perf_counter()
                jax.block_until_ready(fn(theta))
                out[name][f"{label}_s"] = min(out[name][f"{label}_s"], time.perf_counter() - t0)
        for name in out:
            print(name, out[name], flush=True)
    repeat = out.pop("pbd_repeat")
    return {"size": size, "pixels": prepared.n_pixels, "models": out, "pbd_repeat": repeat}


def _pct(x, digits=1):
    return "-" if x is None else f"{100 * x:+.{digits}f}%"


def write_docs(report):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mc, _ = load_references()
    configs = [tuple(float(v) for v in c) for c in mc["configs"]]
    show = [
        (0.5, 0.0, 1.0),
        (0.9, 0.0, 1.0),
        (0.99, 0.0, 1.0),
        (0.999, 0.0, 1.0),
        (0.99, 0.0, 1.3),
        (0.9, 0.9, 1.5),
    ]
    show = [c for c in show if c in configs]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
    edges = mc["edges"]
    for ax, config in zip(axes.flat, show, strict=False):
        i = configs.index(config)
        m = material_of(*config)
        r = np.sqrt(edges[1:] * edges[:-1])
        ref_all = mc["profile"][i].sum(0)
        ax.loglog(r, ref_all * r, "k.", ms=4, label="Monte Carlo, all orders")
        ax.loglog(r, mc["profile"][i][1] * r, ".", color="0.6", ms=4, label="Monte Carlo, orders >= 2")
        for name, style in zip(MODELS, ("C3-", "C0-", "C2-", "C1-"), strict=True):
            model = bound(name, config[1], config[2])
            ax.loglog(r, bin_averages(edges, m, model, "all") * r, style, lw=1.2, label=name)
        ax.set_xlim(0.03, 30)
        ax.set_ylim(np.nanmax(ref_all * r) * 1e-4, np.nanmax(ref_all * r) * 3)
        ax.set_title(f"albedo {config[0]}, g {config[1]}, eta {config[2]}")
        ax.set_xlabel("r (mean free paths)")
        ax.set_ylabel("r R(r)")
        ax.grid(True, which="both", alpha=0.2)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("Radial profiles (all orders) vs the photon tracer")
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "profiles.png", dpi=110)

    m = report["machine"]
    lines = [
        "# Profile models vs exact transport",
        "",
        f"Generated by `python -m benchmarks.profiles` (do not edit by hand) at commit "
        f"{(m.get('commit') or 'unknown')[:8]}{' (uncommitted changes)' if m.get('dirty') else ''}; "
        f"{m['cpu']}, {m['cores']} cores; jax {m['jax']}.",
        "",
        "Semi-infinite medium, normally incident pencil beam, per unit flux entering.  References (tests/reference, "
        "independent of the package): adding-doubling total reflectance (iadpython; 24 quadrature points index-matched, 48 otherwise, its own error <= 5e-5) and a "
        f"photon tracer ({int(mc['n_photons']):,} photons per medium) for the radial profile by scattering order.  "
        "Errors are signed: the largest |model / reference - 1| with its sign.",
        "",
        "![profiles](profiles.png)",
        "",
        "## Summary",
        "",
        "Worst signed error per model: total reflectance against adding-doubling (albedo 0.3-0.9999), and the "
        "radial profile (all orders) against the photon tracer over 0.05-20 mfp in every bin where the tracer's "
        "standard error is below 1%.",
        "",
        "| model | g | eta | total, albedo >= 0.3 | total, albedo >= 0.9 | profile 0.05-20 mfp (bins) |",
        "|---|---|---|---|---|---|",
    ]
    for name in MODELS:
        for g in sorted({r["g"] for r in report["totals"]}):
            for eta in (1.0, 1.3, 1.5):
                tot = [r for r in report["totals"] if r["g"] == g and r["eta"] == eta and r["albedo"] >= 0.3]
                if not tot:
                    continue
                high = [r for r in tot if r["albedo"] >= 0.9]
                rows = [
                    r
                    for r in report["models"][name]
                    if r["g"] == g and r["eta"] == eta and r["albedo"] >= 0.3
                ]
                prof = [
                    r["profile_all_0.05-20_se0.01"]
                    for r in rows
                    if r["profile_all_0.05-20_se0.01"] is not None
                ]
                bins = sum(r["bins_all_0.05-20_se0.01"] for r in rows)
                lines.append(
                    f"| {name} | {g} | {eta} | {_pct(signed_worst([r[name] for r in tot]))} | "
                    f"{_pct(signed_worst([r[name] for r in high]))} | "
                    f"{_pct(signed_worst(prof)) if prof else '-'} ({bins}) |"
                )
    lines += [""]
    tab = [r for r in report["models"]["tabulated"] if "table_bin_stderr_rel_0.05-20" in r]
    if tab:
        lines += [
            "The tabulated model's own Monte Carlo error (its table's walk): relative standard error of the total "
            f"{100 * min(r['table_total_stderr_rel'] for r in tab):.2f}-{100 * max(r['table_total_stderr_rel'] for r in tab):.2f}%; "
            "per radius bin over 0.05-20 mfp, median / 90th percentile / worst "
            + ", ".join(
                f"{r['albedo']}, g {r['g']}, eta {r['eta']}: "
                + " / ".join(f"{100 * x:.1f}%" for x in r["table_bin_stderr_rel_0.05-20"])
                for r in tab
                if r["g"] == 0.0 and r["albedo"] in (0.9, 0.99)
            )
            + ".",
            "",
        ]
    for name in MODELS:
        lines += [
            f"## `{name}` by medium",
            "",
            "| albedo | g | eta | total (exact) | total (model) | rel. err | profile 0.05-20 mfp (se < 1%) | "
            "profile 0.1-10 reduced mfp (se < 5%) | multiple only, 0.1-10 |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for row in report["models"][name]:
            exact = row["total_exact"]
            lines.append(
                f"| {row['albedo']} | {row['g']} | {row['eta']} | {'-' if exact is None else f'{exact:.5f}'} | "
                f"{row['total_all']:.5f} | {_pct(row['total_all_rel_err'], 2)} | "
                f"{_pct(row['profile_all_0.05-20_se0.01'])} | {_pct(row['profile_all_0.1-10_se0.05'])} | "
                f"{_pct(row.get('profile_multiple_0.1-10_se0.05'))} |"
            )
        lines.append("")
    lines += [
        "## Energy",
        "",
        "The largest total reflectance per unit entering flux over albedo (g = 0) and the albedo above which a "
        "model returns more light than entered. jensen2001 and pbd add exact single scattering to a diffusion "
        "term that already holds some of it.",
        "",
        "| model | eta | max total | at albedo | exceeds 1 from albedo |",
        "|---|---|---|---|---|",
    ]
    for e in report["energy"]:
        above = e["exceeds_1_from_albedo"]
        lines.append(
            f"| {e['model']} | {e['eta']} | {e['max_total']:.4f} | {e['albedo_at_max']:.6g} | "
            + ("never" if above is None else f"{above:.6g}")
            + " |"
        )
    lines += [
        "",
        "## Exit directions",
        "",
        "The renderer spreads the exitance as a Fresnel-weighted diffuse radiance, T(cos_o) / (pi (1 - F_dr)). "
        "The tabulated walk records each photon's outside exit cosine (orders >= 2, 16 bins); the ratio of its "
        "distribution to the assumed one, largest deviation over exit cosines >= 0.2 (view angles up to 78 "
        "degrees) and the ratio at normal to that at cos 0.2:",
        "",
        "| eta | albedo | < 0.3 mfp | 0.3-3 mfp | > 3 mfp | all radii | normal / cos 0.2 (all) |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in report["exit_directions"]:
        rc = e["radius_classes"]
        cells = [
            f"{100 * rc[k]['max_deviation_mu_ge_0.2']:.1f}%" if k in rc else "-"
            for k in ("<0.3 mfp", "0.3-3 mfp", ">3 mfp", "all")
        ]
        lines.append(
            f"| {e['eta']} | {e['albedo']:.4f} | "
            + " | ".join(cells)
            + f" | {rc['all']['normal_over_grazing']:.2f} |"
        )
    lines += [
        "",
        "## Incidence angle",
        "",
        "Every named profile model (the table included) is for a normally incident beam; the renderer uses it for "
        "light from any direction (times T(cos_i) cos_i). Total reflectance (single scattering included) per unit "
        "entering flux at 60 and 80 degrees over normal incidence (photon tracer):",
        "",
        "| eta | albedo | normal | 60 deg | 80 deg | MC rel. stderr |",
        "|---|---|---|---|---|---|",
    ]
    for e in report["incidence"]:
        lines.append(
            f"| {e['eta']} | {e['albedo']} | {e['total_normal']:.4f} | {_pct(e['rel_change_60'])} | "
            f"{_pct(e['rel_change_80'])} | {100 * e['stderr_rel']:.2f}% |"
        )
    lines += _incidence_model_section()
    lines += _exit_basis_section()
    cost = report["render_cost"]
    lines += [
        "",
        "## Cost inside a render",
        "",
        f"Marble cube, {cost['size']} px ({cost['pixels']} pixels), 16,384 samples, binned, float32, after compile, "
        "the best of 30 rounds with the models interleaved "
        "(compile in brackets):",
        "",
        "| model | forward ms | value + Jacobian (6 coefficients) ms |",
        "|---|---|---|",
    ]
    for name, t in cost["models"].items():
        lines.append(
            f"| {name} | {1e3 * t['forward_s']:.2f} ({t['forward_compile_s']:.1f} s) | "
            f"{1e3 * t['value_jacobian_s']:.2f} ({t['value_jacobian_compile_s']:.1f} s) |"
        )
    lines += _default_verdict(report)
    (ROOT / "docs" / "profiles.md").write_text("\n".join(lines) + "\n")


# the exact isotropic, index-matched totals R = 1 - H(1) sqrt(1 - albedo) (Chandrasekhar)
CHANDRASEKHAR = {0.9: 0.41495, 0.99: 0.75272, 0.999: 0.91285}


def _load_incidence():
    path = ROOT / "benchmarks" / "results" / "incidence.json"
    if not path.exists():
        return None
    import json

    return json.loads(path.read_text())


def _incidence_worst(inc):
    """Worst signed errors of the multiply scattered total over the oblique cosines: (incidence
    model, normal-incidence table)."""
    rows = [r for r in inc["totals"] if r["incidence_cosine"] < 1.0]
    return (
        signed_worst([r["incidence_model_error"] for r in rows]),
        signed_worst([r["normal_table_error"] for r in rows]),
    )


def _incidence_check():
    what = (
        "incidence angle: tabulated where it changes the total by > 3%, within 3% of the tracer at 46-80 deg"
    )
    inc = _load_incidence()
    if inc is None:
        return (what, False, "not tabulated")
    model, normal = _incidence_worst(inc)
    return (what, abs(model) <= 0.03, f"{_pct(model)} per angle ({_pct(normal)} normal-incidence table)")


def _exit_basis_section():
    """From benchmarks/results/exit_basis.json (python -m benchmarks.exit_basis), when present."""
    path = ROOT / "benchmarks" / "results" / "exit_basis.json"
    if not path.exists():
        return []
    import json

    basis = json.loads(path.read_text())
    commit = str(basis["machine"].get("commit", "?"))[:8]
    settings = basis["settings"]
    lines = [
        "",
        "### The exit shape's reduced basis",
        "",
        f"(`exit_basis.json`, commit {commit}.) The tabulated model keeps each table's exit shapes "
        f"(48 albedo nodes x {settings['exit_nodes']} exit cosines) in the fewest singular vectors that "
        "reproduce every node's shape within `exit_tolerance` (default "
        f"{settings['default_tolerance']:g}); the shape multiplies the diffusion radiance, so the error left is "
        "the radiance error it adds, and the linear form (MCMC) has one block of histogram columns per vector "
        f"instead of {settings['exit_nodes']}. Vectors kept (largest error left), per shipped table:",
        "",
        "| g | eta | " + " | ".join(f"tolerance {t:g}" for t in settings["tolerances"]) + " |",
        "|---|---|" + "---|" * len(settings["tolerances"]),
    ]
    for row in basis["tables"]:
        cells = " | ".join(f"{r['rank']} ({100 * r['error']:.2f}%)" for r in row["by_tolerance"])
        lines.append(f"| {row['g']:g} | {row['eta']:g} | {cells} |")
    return lines


def _incidence_model_section():
    """From benchmarks/results/incidence.json (python -m benchmarks.incidence), when present."""
    inc = _load_incidence()
    if inc is None:
        return []
    commit = str(inc["machine"].get("commit", "?"))[:8]
    cosines = sorted(
        {r["incidence_cosine"] for r in inc["totals"] if r["incidence_cosine"] < 1.0}, reverse=True
    )
    head = " | ".join(f"{np.degrees(np.arccos(c)):.0f} deg: normal table / per angle" for c in cosines)
    counts = {n for r in inc["totals"] for n in r.get("oblique_deep_photons", [inc["settings"]["photons"]])}
    photons = "/".join(f"{n:,}" for n in sorted(counts))
    lines = [
        "",
        "### Tabulated over the entry angle",
        "",
        "`bssrdf_jax.models.IncidenceTabulatedHalfSpace` walks a table per outside cosine of the beam (nodes "
        f"{', '.join(f'{c:g}' for c in inc['settings']['incidence_nodes'])}; the oblique ones with "
        f"{photons} deep photons and the ladder) and the renderer splits each sample's "
        "irradiance among them by its arrival cosine (`prepare(..., incidence_nodes=...)`). Error of the multiply "
        "scattered total (orders >= 2, per unit entering flux) against the photon tracer "
        f"({inc['settings']['tracer_photons']:,} photons per point), g = 0, for the normal-incidence table and for "
        f"the per-angle tables interpolated in cos (`python -m benchmarks.incidence`, commit {commit}):",
        "",
        f"| eta | albedo | {head} | tracer rel. stderr |",
        "|---|---|" + "---|" * len(cosines) + "---|",
    ]
    for eta in sorted({r["eta"] for r in inc["totals"]}):
        for albedo in sorted({r["albedo"] for r in inc["totals"]}):
            rows = {
                r["incidence_cosine"]: r for r in inc["totals"] if r["eta"] == eta and r["albedo"] == albedo
            }
            cells = " | ".join(
                f"{_pct(rows[c]['normal_table_error'])} / {_pct(rows[c]['incidence_model_error'])}"
                for c in cosines
            )
            worst_se = max(rows[c]["tracer_stderr_rel"] for c in cosines)
            lines.append(f"| {eta} | {albedo} | {cells} | {100 * worst_se:.2f}% |")
    model, normal = _incidence_worst(inc)
    lines += ["", f"Worst: {_pct(model)} per angle, {_pct(normal)} with the normal-incidence table."]
    change = {}
    for r in inc["totals"]:
        if "exit_shape_change_oblique_nodes" in r:
            change[r["eta"]] = max(change.get(r["eta"], 0.0), r["exit_shape_change_oblique_nodes"])
    if change:
        lines[-1] += (
            " Every node's light leaves with the normal node's exit shape (not yet its own); the oblique nodes' own "
            "shapes lie within "
            + ", ".join(f"{100 * v:.1f}% at eta {eta:g}" for eta, v in sorted(change.items()))
            + " of it (exit cosines >= 0.2, the albedos above)."
        )
    cost = inc.get("cost")
    if cost:
        t = cost["models"]
        lines += [
            "",
            f"Cost (marble cube, {cost['size']} px, eta 1.5, its directional light, 16,384 samples, float32, best of 30 "
            f"interleaved): forward {1e3 * t['tabulated_incidence']['forward_s']:.2f} ms per angle vs "
            f"{1e3 * t['tabulated']['forward_s']:.2f} ms (tabulated) and {1e3 * t['pbd']['forward_s']:.2f} ms (pbd); "
            f"value + Jacobian {1e3 * t['tabulated_incidence']['value_jacobian_s']:.1f} vs "
            f"{1e3 * t['tabulated']['value_jacobian_s']:.1f} and {1e3 * t['pbd']['value_jacobian_s']:.1f} ms; "
            f"prepare {cost['prepare_incidence_s']:.1f} s with the split vs {cost['prepare_s']:.1f} s without; "
            f"compile {t['tabulated_incidence']['value_jacobian_compile_s']:.0f} s (value + Jacobian) vs "
            f"{t['tabulated']['value_jacobian_compile_s']:.0f} s.",
        ]
    vm = inc.get("versus_mitsuba")
    if vm:
        lines += [
            "",
            "Against Mitsuba 3 (the cube of benchmarks.model_vs_mitsuba, "
            f"{inc['settings']['size']} px, {inc['settings']['spp']} spp x {inc['settings']['passes']}; the cube's "
            "finite shape is in both): mean radiance ours / Mitsuba per channel, and mean relative error:",
            "",
            "| scene | tabulated ratio | per angle ratio | tabulated error | per angle error |",
            "|---|---|---|---|---|",
        ]
        for label, entry in vm.items():
            a, b = entry["tabulated"], entry["tabulated_incidence"]

            def fmt(values):
                return ", ".join(f"{v:.3f}" for v in values)

            lines.append(
                f"| {label} | {fmt(a['mean_radiance_ratio_ours_over_mitsuba'])} | "
                f"{fmt(b['mean_radiance_ratio_ours_over_mitsuba'])} | {fmt(a['mean_relative_error'])} | "
                f"{fmt(b['mean_relative_error'])} |"
            )
    path = ROOT / "benchmarks" / "results" / "recover_mitsuba_incidence.json"
    if path.exists():
        import json

        rec = json.loads(path.read_text())
        st = rec["settings"]
        lines += [
            "",
            "Recovery from Mitsuba 3 targets (`python -m benchmarks.recover_mitsuba --models "
            f"{st['models']} --out recover_mitsuba_incidence.json`, commit {str(rec['machine'].get('commit'))[:8]}; "
            f"the cube under its directional light, eta 1, {st['size']} px, {st['spp']} spp x {st['passes']}): "
            "least-squares bias per channel, and whether the MCMC 68% interval covers the truth:",
            "",
            "| material | model | sigma_a bias | sigma_s bias | 68% covers (sigma_a; sigma_s) | reduced chi2 |",
            "|---|---|---|---|---|---|",
        ]
        for material, entry in rec["materials"].items():
            for model, r in entry["models"].items():

                def bias(key, r=r):
                    return ", ".join(_pct(x, 0) for x in r[key]["relative_bias"])

                def covers(key, r=r):
                    return sum(r[key]["mcmc_68_covers_truth"])

                lines.append(
                    f"| {material} | {model} | {bias('sigma_a')} | {bias('sigma_s')} | "
                    f"{covers('sigma_a')}/3; {covers('sigma_s')}/3 | {r['reduced_chi2']:.1f} |"
                )
    return lines


def _profile_noise(rows):
    """The profile criterion's bins in units of the two Monte Carlo errors (``_noise_check``),
    summed over the criterion's media; None without them."""
    noise = [r["noise_0.05-20_se0.01"] for r in rows if "noise_0.05-20_se0.01" in r]
    if not noise:
        return None
    from math import exp, sqrt

    from scipy.stats import poisson

    n_bins = sum(x["bins"] for x in noise)
    beyond = sum(x["beyond_3pct"] for x in noise)
    expected = sum(x["expected_beyond_3pct"] for x in noise)
    return {
        "bins": n_bins,
        "beyond": beyond,
        "expected": expected,
        "p_value": float(poisson.sf(beyond - 1, expected)) if beyond else 1.0,
        "exact_fails": 1.0 - exp(-expected),  # P(at least one bin beyond 3%) for an exact model
        "mean_z2": sum(x["sum_z2"] for x in noise) / max(n_bins, 1),
        "z2_band": 3.0 * sqrt(2.0 / max(n_bins, 1)),  # mean of n chi^2_1: sd sqrt(2 / n)
        "max_z": max(x["max_abs_z"] for x in noise if x["max_abs_z"] is not None),
        "table_share": sum(x["table_share_of_variance"] * x["bins"] for x in noise) / max(n_bins, 1),
    }


def _profile_check(worst, noise):
    """The profile criterion (issue 13: within 3% of the tracer wherever its stderr < 1%), met
    where no bin is beyond 3% or, since an exact model's bins scatter beyond 3% by the references'
    noise alone, where the count beyond 3% and the mean square z are what that noise gives."""
    what = "profile within 3% of the tracer where its stderr < 1% (0.05-20 mfp, same sets), up to the references' noise"
    if noise is None:
        return (what, abs(worst) <= 0.03, _pct(worst))
    consistent = noise["p_value"] >= 0.05 and abs(noise["mean_z2"] - 1.0) <= noise["z2_band"]
    measured = (
        f"{_pct(worst)} worst; {noise['beyond']} of {noise['bins']} bins beyond 3% "
        f"({noise['expected']:.1f} expected from noise, p = {noise['p_value']:.2f}); mean z^2 {noise['mean_z2']:.2f}"
    )
    return (what, abs(worst) <= 0.03 or consistent, measured)


def _default_verdict(report):
    """Whether the tabulated model meets the bar set for making it the default (issue 13)."""
    sets = [(g, eta) for g in (0.0, 0.5, 0.9) for eta in (1.0, 1.3, 1.5)]
    totals = [r for r in report["totals"] if (r["g"], r["eta"]) in sets and r["albedo"] >= 0.3]
    worst_total = signed_worst([r["tabulated"] for r in totals])
    chandra = [
        r["tabulated"] * r["exact"] / CHANDRASEKHAR[r["albedo"]] + r["exact"] / CHANDRASEKHAR[r["albedo"]] - 1
        for r in totals
        if r["g"] == 0.0 and r["eta"] == 1.0 and r["albedo"] in CHANDRASEKHAR
    ]
    rows = [
        r
        for r in report["models"]["tabulated"]
        if (r["g"], r["eta"]) in sets and r["albedo"] >= 0.3 and r["profile_all_0.05-20_se0.01"] is not None
    ]
    worst_profile = signed_worst([r["profile_all_0.05-20_se0.01"] for r in rows])
    noise = _profile_noise(rows)
    cost = report["render_cost"]["models"]
    ratio = cost["tabulated"]["forward_s"] / cost["pbd"]["forward_s"]
    ratio_jac = cost["tabulated"]["value_jacobian_s"] / cost["pbd"]["value_jacobian_s"]
    # the resolution: how far pbd's two timings in the same run differ (1 without the control)
    repeat = report["render_cost"].get("pbd_repeat")
    spread, spread_jac = 1.0, 1.0
    if repeat is not None:
        a, b = (
            repeat["forward_s"] / cost["pbd"]["forward_s"],
            repeat["value_jacobian_s"] / cost["pbd"]["value_jacobian_s"],
        )
        spread, spread_jac = max(a, 1 / a), max(b, 1 / b)
    checks = [
        (
            "total within 1% of adding-doubling (albedo 0.3-0.9999, g 0/0.5/0.9, eta 1/1.3/1.5)",
            abs(worst_total) <= 0.01,
            _pct(worst_total),
        ),
        (
            "total within 0.2% of Chandrasekhar's exact values (albedo 0.9, 0.99, 0.999)",
            max(abs(x) for x in chandra) <= 0.002,
            _pct(signed_worst(chandra)),
        ),
        _profile_check(worst_profile, noise),
        (
            "render cost no more than pbd's (forward; value + Jacobian), up to pbd's own repeat",
            ratio <= spread and ratio_jac <= spread_jac,
            f"{ratio:.2f}x; {ratio_jac:.2f}x (pbd against itself: {spread:.2f}x; {spread_jac:.2f}x)",
        ),
        _incidence_check(),
    ]
    met = all(ok for _, ok, _ in checks)
    lines = [
        "",
        "## Should the table be the default model?",
        "",
        "The bar (issue 13), measured above:",
        "",
        "| criterion | met | measured |",
        "|---|---|---|",
    ]
    lines += [f"| {what} | {'yes' if ok else 'no'} | {value} |" for what, ok, value in checks]
    if noise:
        lines += [
            "",
            f"The profile criterion against the two Monte Carlo errors: of its {noise['bins']:,} bins, "
            f"{noise['beyond']} lie beyond 3%, where the tracer's counting error and the table's own would put "
            f"{noise['expected']:.1f} beyond 3% for an exact model (Poisson probability of {noise['beyond']} or "
            f"more: {noise['p_value']:.2g}). In units of those errors together the differences have mean square "
            f"{noise['mean_z2']:.2f} per bin (1 for pure noise, within +-{noise['z2_band']:.2f} at three standard "
            f"deviations; {100 * noise['table_share']:.0f}% of that variance is the table's) and max |z| "
            f"{noise['max_z']:.1f}. A bin whose tracer error is near 1% is 3 of its own standard errors from the 3% "
            "bound, so an exact model would fail the bound as written (no bin beyond 3%) with probability "
            f"{noise['exact_fails']:.0%}: the criterion is met when the bins beyond 3% and the mean square are "
            "what the references' noise gives an exact model (Poisson probability >= 0.05, mean square within "
            "its band).",
        ]
    default = bj.models.DEFAULT_MODEL
    if met:
        verdict = (
            "All met, so the tabulated model is the default (`bssrdf_jax.models.DEFAULT_MODEL`)."
            if default == "tabulated"
            else f"All met: the tabulated model should be the default (it is `{default}`)."
        )
    else:
        verdict = f"Not all met; the default is `{default}`."
    lines += [
        "",
        verdict + " Every table carries Monte Carlo errors of its own (the stderr line under the "
        "summary), which with the tracer's decide the profile column.",
    ]
    walks = {}
    for r in report["models"]["tabulated"]:
        if "table_photons" in r:
            walks[(r["g"], r["eta"])] = r["table_photons"]
    if walks:
        lines += [
            "",
            "Photons per table (the deep walk at albedo 0.9999; the ladder's walks at 0.99 and 0.9): "
            + "; ".join(
                f"g {g}, eta {eta}: " + " / ".join(f"{n:,}" for n in counts)
                for (g, eta), counts in sorted(walks.items())
            )
            + ".",
        ]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer incidence photons, 64 px render")
    parser.add_argument(
        "--docs-only",
        action="store_true",
        help="only rewrite docs/profiles.md and .png from benchmarks/results/profiles.json (and incidence.json)",
    )
    args = parser.parse_args(argv)
    if args.docs_only:
        import json

        write_docs(json.loads((ROOT / "benchmarks" / "results" / "profiles.json").read_text()))
        print("wrote docs/profiles.md, docs/profiles.png")
        return 0
    mc, exact = load_references()
    report = {"machine": machine(), "settings": vars(args), "models": {}}
    for name in MODELS:
        report["models"][name] = [
            compare(name, config, mc, exact, i) for i, config in enumerate(mc["configs"])
        ]
        for row in report["models"][name]:
            print(
                f"{name:14s} a={row['albedo']:<6} g={row['g']} eta={row['eta']}: total {_pct(row['total_all_rel_err'], 2)}; "
                f"profile 0.05-20 {_pct(row['profile_all_0.05-20_se0.01'])}",
                flush=True,
            )
    report["totals"] = totals_grid(exact)
    report["energy"] = energy()
    report["exit_directions"] = exit_directions()
    report["incidence"] = incidence(100_000 if args.quick else 400_000)
    report["render_cost"] = render_cost(64 if args.quick else 128)
    print(f"wrote {write_json('profiles.json', report)}")
    write_docs(report)
    print("wrote docs/profiles.md, docs/profiles.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
