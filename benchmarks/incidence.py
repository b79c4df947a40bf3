"""The light's entry angle: the half-space at oblique incidence, and what tabulating it buys.

    python -m benchmarks.incidence [--photons 1000000] [--tracer-photons 400000] [--size 32]

1. Totals.  The test photon tracer (tests/reference, independent of the package) at outside
   cosines 1, 0.7, 0.5 (60 degrees) and 0.17 (80 degrees): multiply scattered light (orders >= 2,
   what the profile models sum; single scattering is the renderer's exact term) per unit entering
   flux, g = 0, eta 1 / 1.3 / 1.5, albedo 0.5 / 0.9 / 0.99.  Against it: the normal-incidence table
   (``tabulated``, what every profile model uses for light from any direction) and
   ``IncidenceTabulatedHalfSpace``'s hat interpolation of its node tables (nodes
   bssrdf_jax.models.INCIDENCE_NODES; the normal node is the shipped table, the oblique nodes are
   walked here with ``--photons`` deep photons and the default ladder, then cached; shipped
   tables, where they exist, are used instead).  Also: how far the oblique nodes' own exit shapes
   lie from the normal node's, which the renderer gives every node (exit cosines >= 0.2).
2. Cost.  The 128 px marble cube (eta 1.5, its directional light, 16,384 samples): binned forward
   and value + Jacobian (6 coefficients), tabulated vs tabulated_incidence vs pbd, interleaved,
   best of 30 (compile separately); prepare with and without the incidence split.
3. Against Mitsuba 3 (volpath, every order): the cube at ``--size`` px, marble and skin1, under
   its directional light index-matched and under a constant environment with the preset's eta
   (the configurations of benchmarks.model_vs_mitsuba): mean radiance ratio and mean relative
   error over the eroded mask, tabulated vs tabulated_incidence (same prepared scene, same
   Mitsuba image).  The cube's finite shape is in both errors alike.
Writes benchmarks/results/incidence.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj
from benchmarks._common import machine, write_json
from bssrdf_jax.models import _tabulated as tab
from bssrdf_jax.scene._prepare import incidence_hats

ROOT = Path(__file__).resolve().parent.parent
COSINES = (1.0, 0.7, 0.5, float(np.cos(np.radians(80.0))))
ETAS = (1.0, 1.3, 1.5)
ALBEDOS = (0.5, 0.9, 0.99)


def models_for(eta, settings, progress=True):
    normal = bj.models.TabulatedHalfSpace.for_medium(0.0, eta, progress=progress)
    oblique = bj.models.IncidenceTabulatedHalfSpace.for_medium(0.0, eta, settings, progress=progress)
    return normal, oblique


def totals(settings, tracer_photons):
    sys.path.insert(0, str(ROOT / "tests"))
    from reference import photon_tracer

    rng = np.random.default_rng(23)
    out = []
    for eta in ETAS:
        t0 = time.perf_counter()
        normal, oblique = models_for(eta, settings)
        walk_s = time.perf_counter() - t0
        photons = [
            int(
                tab.half_space_table(
                    0.0, eta, dataclasses.replace(settings, incidence_cosine=c), progress=False
                )["n_photons"]
            )
            for c in oblique.cosines[1:]
        ]
        for albedo in ALBEDOS:
            medium = bj.Material(1.0 - albedo, albedo, 0.0, eta)
            node_totals = np.array(
                [float(oblique.at_incidence(k).total(medium)[0]) for k in range(len(oblique.cosines))]
            )
            normal_total = float(normal.total(medium)[0])
            # the renderer gives every node the normal node's exit shape: how far the nodes' own are
            shapes = np.array(
                [
                    np.asarray(oblique.at_incidence(k).exit_shape(medium))[0]
                    for k in range(len(oblique.cosines))
                ]
            )
            seen = bj.models.EXIT_NODES >= 0.2
            exit_change = float(np.max(np.abs(shapes[1:, seen] / shapes[0, seen] - 1)))
            for mu in COSINES:
                _, tot = photon_tracer.trace(albedo, 0.0, eta, tracer_photons, rng, cos_incidence=mu)
                reference = tot[1] / tracer_photons
                interpolated = float(incidence_hats(mu, oblique.cosines) @ node_totals)
                out.append(
                    {
                        "eta": eta,
                        "albedo": albedo,
                        "incidence_cosine": mu,
                        "tracer_multiple": reference,
                        "tracer_stderr_rel": float(np.sqrt(tot[1]) / tot[1]),
                        "normal_table_error": normal_total / reference - 1,
                        "incidence_model_error": interpolated / reference - 1,
                        "exit_shape_change_oblique_nodes": exit_change,
                        "oblique_walks_s": walk_s,
                        "oblique_deep_photons": photons,
                    }
                )
                print({k: round(v, 4) if isinstance(v, float) else v for k, v in out[-1].items()}, flush=True)
    return out


def cost(settings, size=128):
    import data_synth

    marble = bj.materials.get("marble")
    scene = data_synth.scenes.cube(size=size)  # its directional light: docs/profiles.md's cost scene
    out = {"size": size}
    t0 = time.perf_counter()
    plain = bj.prepare(scene, eta=1.5, n_samples=16384, progress=False)
    out["prepare_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    split = bj.prepare(
        scene, eta=1.5, n_samples=16384, progress=False, incidence_nodes=bj.models.INCIDENCE_NODES
    )
    out["prepare_incidence_s"] = time.perf_counter() - t0
    out["pixels"] = plain.n_pixels
    theta = jnp.log(jnp.concatenate([marble.sigma_a, marble.sigma_s]))
    normal, oblique = models_for(1.5, settings, progress=False)
    entries = {
        "pbd": (bj.models.resolve_model("pbd"), plain),
        "tabulated": (normal, plain),
        "tabulated_incidence": (oblique, split),
    }
    functions, timing = {}, {}
    for name, (model, prepared) in entries.items():

        def pixels(t, model=model, prepared=prepared):
            m = bj.Material(jnp.exp(t[:3]), jnp.exp(t[3:]), marble.g, marble.eta)
            return bj.render_pixels(prepared, m, model=model)

        functions[name] = {"forward": jax.jit(pixels), "value_jacobian": jax.jit(jax.jacfwd(pixels))}
        timing[name] = {}
        for label, fn in functions[name].items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(theta))
            timing[name][f"{label}_compile_s"] = time.perf_counter() - t0
            timing[name][f"{label}_s"] = np.inf
    for _ in range(30):  # interleaved: a ratio must not compare different moments
        for name, fns in functions.items():
            for label, fn in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(theta))
                timing[name][f"{label}_s"] = min(timing[name][f"{label}_s"], time.perf_counter() - t0)
    out["models"] = timing
    print(out, flush=True)
    return out


def versus_mitsuba(settings, size, spp, passes):
    from scipy import ndimage

    import data_synth

    out = {}
    for name in ("marble", "skin1"):
        preset = bj.materials.get(name)
        cube = data_synth.scenes.cube(size=size)
        matched = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
        env = bj.Scene(cube.mesh, cube.camera, [bj.EnvironmentLight(1.0)])
        for label, material, scene in (
            (f"{name}_directional_eta1", matched, cube),
            (f"{name}_environment_eta{float(preset.eta):g}", preset, env),
        ):
            reference, _ = data_synth.render_mitsuba(scene, material, spp=spp, passes=passes, progress=False)
            eta = float(material.eta)
            prepared = bj.prepare(
                scene, eta=eta, n_samples=65536, progress=False, incidence_nodes=bj.models.INCIDENCE_NODES
            )
            inner = ndimage.binary_erosion(prepared.mask, iterations=1)
            ref = reference[inner]
            keep = ref > 0.02 * ref.max(axis=0, keepdims=True)
            normal, oblique = models_for(eta, settings, progress=False)
            out[label] = {}
            for model_name, model in (("tabulated", normal), ("tabulated_incidence", oblique)):
                mine = np.asarray(bj.render(prepared, material, model=model))[inner]
                rel = np.where(keep, np.abs(mine - ref) / np.where(keep, ref, 1.0), np.nan)
                out[label][model_name] = {
                    "mean_radiance_ratio_ours_over_mitsuba": (mine.mean(0) / ref.mean(0)).tolist(),
                    "mean_relative_error": np.nanmean(rel, axis=0).tolist(),
                }
            print(label, out[label], flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--photons", type=int, default=1_000_000, help="deep photons per oblique table")
    parser.add_argument("--tracer-photons", type=int, default=400_000)
    parser.add_argument("--size", type=int, default=32, help="Mitsuba comparison image size")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--passes", type=int, default=4)
    args = parser.parse_args(argv)
    settings = dataclasses.replace(tab.TableSettings(), n_photons=args.photons)
    report = {
        "machine": machine(),
        "settings": {**vars(args), "incidence_nodes": list(bj.models.INCIDENCE_NODES)},
    }
    report["totals"] = totals(settings, args.tracer_photons)
    report["cost"] = cost(settings)
    report["versus_mitsuba"] = versus_mitsuba(settings, args.size, args.spp, args.passes)
    print(f"wrote {write_json('incidence.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
