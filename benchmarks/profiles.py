"""Profile models vs exact transport: the error table and plots of docs/profiles.md.

    python -m benchmarks.profiles

References (tests/reference): the Monte Carlo photon tracer's radial exit profiles per
scattering order (mc_profiles.npz) and adding-doubling total reflectance (adding_doubling.csv).
Each model's profile is averaged over the Monte Carlo's radial bins (8-point Gauss-Legendre per
bin) and compared bin by bin where the Monte Carlo's own relative standard error is below 5%.
Radii are in reduced mean free paths 1/sigma_t'.  Also times one profile evaluation per model.
Writes benchmarks/results/profiles.json, docs/profiles.md and docs/profiles.png.
"""

from __future__ import annotations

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
MC_STDERR_LIMIT = 0.05
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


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
    """The Monte Carlo's medium: sigma_t = 1 mm^-1, so lengths are mean free paths."""
    return bj.Material(sigma_a=1.0 - albedo, sigma_s=albedo, g=g, eta=eta)


def bin_averages(edges, material, model, orders):
    """Model profile averaged over the annuli of ``edges`` (B,), channel 0."""
    lo, hi = edges[:-1, None], edges[1:, None]
    r = 0.5 * (lo + hi) + 0.5 * (hi - lo) * _GL_X[None, :]
    weight = 0.5 * (hi - lo) * _GL_W[None, :] * 2 * np.pi * r
    values = np.asarray(bj.profiles.radial_profile(jnp.asarray(r), material, model, orders))[..., 0]
    return (values * weight).sum(1) / (np.pi * (edges[1:] ** 2 - edges[:-1] ** 2))


def compare(model, config, mc, exact, index):
    albedo, g, eta = (float(x) for x in config)
    m = material_of(albedo, g, eta)
    mfp = 1.0 / (1.0 - albedo * g)  # reduced mean free path in MC units
    edges = mc["edges"]
    centers = np.sqrt(edges[1:] * edges[:-1]) / mfp
    row = {"albedo": albedo, "g": g, "eta": eta, "reduced_albedo": float(np.asarray(m.albedo_reduced)[0])}
    orders_list = ["all"] + (["multiple"] if bj.profiles.separates_single(model) else [])
    for orders in orders_list:
        ref = mc["profile"][index].sum(0) if orders == "all" else mc["profile"][index][1]
        ref_err = np.sqrt((mc["stderr"][index] ** 2).sum(0)) if orders == "all" else mc["stderr"][index][1]
        ours = bin_averages(edges, m, model, orders)
        good = (ref > 0) & (ref_err < MC_STDERR_LIMIT * np.maximum(ref, 1e-300))
        rel = np.where(good, ours / np.where(ref > 0, ref, 1) - 1, np.nan)
        for name, (a, b) in {"0.1-10": (0.1, 10.0), "0.05-20": (0.05, 20.0), "1-3": (1.0, 3.0)}.items():
            sel = good & (centers >= a) & (centers <= b)
            row[f"profile_{orders}_maxabs_{name}"] = float(np.nanmax(np.abs(rel[sel]))) if sel.any() else None
        row[f"profile_{orders}_rel"] = rel.tolist()
        total = float(np.asarray(bj.profiles.reflectance(m, model, orders))[0])
        if orders == "all":
            key = (albedo, g, eta)
            row["total_all"] = total
            row["total_exact"] = exact.get(key)
            row["total_all_rel_err"] = None if key not in exact else total / exact[key] - 1
            row["total_mc"] = float(mc["total"][index].sum())
        else:
            row["total_multiple"] = total
            row["total_multiple_mc"] = float(mc["total"][index][1])
            row["total_multiple_rel_err"] = total / float(mc["total"][index][1]) - 1
    row["centers_mfp"] = centers.tolist()
    return row


def time_profile(model, n=4096, repeats=20):
    """Steady-state seconds per evaluation of n radii x 3 channels (float64 here), and compile."""
    m = bj.Material((0.01, 0.02, 0.05), (1.0, 1.0, 1.0), 0.0, 1.3)
    r = jnp.geomspace(0.01, 50.0, n)
    orders = "multiple" if bj.profiles.separates_single(model) else "all"
    fn = jax.jit(lambda m: bj.profiles.radial_profile(r, m, model, orders))
    t0 = time.perf_counter()
    fn(m).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn(m).block_until_ready()
    return (time.perf_counter() - t0) / repeats, compile_s


def write_docs(report):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mc, _ = load_references()
    configs = [tuple(c) for c in mc["configs"]]
    show = [
        (0.5, 0.0, 1.0),
        (0.9, 0.0, 1.0),
        (0.99, 0.0, 1.0),
        (0.999, 0.0, 1.0),
        (0.99, 0.0, 1.3),
        (0.9, 0.0, 1.5),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
    edges = mc["edges"]
    for ax, config in zip(axes.flat, show, strict=True):
        i = configs.index(config)
        m = material_of(*config)
        r = np.sqrt(edges[1:] * edges[:-1])
        ref_all = mc["profile"][i].sum(0)
        ax.loglog(r, ref_all * r, "k.", ms=4, label="Monte Carlo, all orders")
        ax.loglog(r, mc["profile"][i][1] * r, ".", color="0.6", ms=4, label="Monte Carlo, orders >= 2")
        for model, style in zip(bj.profiles.MODELS, ("C3-", "C0-", "C2-"), strict=True):
            ax.loglog(r, bin_averages(edges, m, model, "all") * r, style, lw=1.2, label=f"{model}")
            if bj.profiles.separates_single(model):
                ax.loglog(r, bin_averages(edges, m, model, "multiple") * r, style, lw=0.8, alpha=0.6, ls="--")
        ax.set_xlim(0.03, 30)
        ax.set_ylim(np.nanmax(ref_all * r) * 1e-4, np.nanmax(ref_all * r) * 3)
        ax.set_title(f"albedo {config[0]}, g {config[1]}, eta {config[2]}")
        ax.set_xlabel("r (mean free paths)")
        ax.set_ylabel("r R(r)")
        ax.grid(True, which="both", alpha=0.2)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("Radial profiles vs Monte Carlo (dashed: the model's multiple scattering only)")
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "profiles.png", dpi=110)

    lines = [
        "# Profile models vs exact transport",
        "",
        "Generated by `python -m benchmarks.profiles` (do not edit by hand).  Machine: "
        f"{report['machine']['cpu']}, {report['machine']['cores']} cores; jax {report['machine']['jax']}.",
        "",
        "Semi-infinite medium, normally incident pencil beam, per unit flux entering.  References: "
        "adding-doubling total reflectance (`iadpython`, tests/reference/adding_doubling.csv) and a "
        f"Monte Carlo photon tracer ({int(mc['n_photons']):,} photons per medium, "
        "tests/reference/photon_tracer.py) for the radial profile by scattering order.  Profile errors are "
        "the largest |model / Monte Carlo - 1| over the Monte Carlo's radial bins in the stated range "
        "of reduced mean free paths, where its own standard error is below 5%.",
        "",
        "![profiles](profiles.png)",
        "",
    ]
    for model in bj.profiles.MODELS:
        lines += [
            f"## `{model}`",
            "",
            "| albedo | g | eta | total (exact) | total (model) | rel. err | profile 0.1-10 mfp | 1-3 mfp | multiple only 0.1-10 mfp |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for row in report["models"][model]["rows"]:

            def pct(x):
                return (
                    "-" if x is None else f"{100 * x:+.1f}%" if isinstance(x, float) and abs(x) < 100 else "-"
                )

            lines.append(
                f"| {row['albedo']} | {row['g']} | {row['eta']} | "
                f"{row['total_exact'] if row['total_exact'] is not None else '-'} | {row['total_all']:.4f} | "
                f"{pct(row['total_all_rel_err'])} | {pct(row['profile_all_maxabs_0.1-10'])} | "
                f"{pct(row['profile_all_maxabs_1-3'])} | {pct(row.get('profile_multiple_maxabs_0.1-10'))} |"
            )
        t = report["models"][model]["timing"]
        lines += [
            "",
            f"One evaluation of 4,096 radii x 3 channels (float64, jit): {1e3 * t['seconds']:.3f} ms "
            f"(compile {t['compile_s']:.2f} s).",
            "",
        ]
    (ROOT / "docs" / "profiles.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    mc, exact = load_references()
    report = {"machine": machine(), "models": {}}
    for model in bj.profiles.MODELS:
        rows = [compare(model, config, mc, exact, i) for i, config in enumerate(mc["configs"])]
        seconds, compile_s = time_profile(model)
        report["models"][model] = {"rows": rows, "timing": {"seconds": seconds, "compile_s": compile_s}}
        for row in rows:
            print(
                f"{model:14s} a={row['albedo']:<6} g={row['g']} eta={row['eta']}: total {row['total_all']:.4f} "
                f"vs {row['total_exact']} ({row['total_all_rel_err']}); profile 0.1-10: "
                f"{row['profile_all_maxabs_0.1-10']}; ms 0.1-10: {row.get('profile_multiple_maxabs_0.1-10')}"
            )
    print(f"wrote {write_json('profiles.json', report)}")
    write_docs(report)
    print("wrote docs/profiles.md, docs/profiles.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
