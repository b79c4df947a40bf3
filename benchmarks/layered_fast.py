"""The fast layered approximation against the exact walk, for layer thicknesses 0.1-10 mean free paths.

    python -m benchmarks.layered_fast [--size 32] [--spp 1024] [--thickness 0.1,0.3,1,3,10]

A planar layer of skin1 over skin2 (a 50 x 50 x 30 mm box whose shell of thickness d is skin1),
seen from 40 mm above the middle of its top face (a 21 mm field), in two set-ups:
- ``environment``: eta 1.3 for both, a uniform environment (what a skin render meets; on a flat
  face it measures the total diffuse reflectance);
- ``point``: index-matched (eta 1), a point light 4 mm above the face (the profile's shape: the
  irradiance falls off over a few mm).
Thickness ``d`` in mean free paths of the layer's green channel (1 / sigma_t = 0.952 mm).

Each image: the exact walk through the two regions (:func:`bssrdf_jax.transport.render_direct`,
``spp`` paths per pixel), and the profile models on the outer box (``prepare`` once per set-up):
:class:`bssrdf_jax.models.TwoLayerDiffusion` (the layer known, the base the material), and, for
what ignoring the layer costs, ``pbd`` with the layer's material alone and with the base's alone;
``tabulated`` (exact half-space transport under a normally incident beam) with the layer alone is
what no profile model can beat where the layer is thick: its error there is the incidence angle's
and the finite box's.
Per model: the mean radiance ratio to the exact walk per channel (with the walk's standard error),
and the RMS of the per-pixel relative difference (the walk's own noise included; its RMS is given).
The environment's mirror reflection (identical in both) is removed from every image first.
Inverse (``point`` set-up, where the image constrains sigma_a and sigma_s apart): one medium's
coefficients fitted (``fitting.fit``, LM, from 1.3 x the truth's sigma_a and sigma_s / 1.3) to the
exact walk's image, the base with the layer known and the layer with the base known, each with the
two-layer model and with pbd as if the object were that medium alone; relative errors against
that medium's truth.
Render times: best steady state of the jitted render (binned), two-layer model beside pbd, compile apart.
Writes benchmarks/results/layered_fast.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks._common import machine, peak_rss_mb, timed, write_json

WIDTH_MM, HEIGHT_MM = 50.0, 30.0
CAMERA_HEIGHT_MM = 40.0
LIGHT_HEIGHT_MM = 4.0


def _scenes(thickness, eta, setup, size):
    import trimesh

    import bssrdf_jax as bj

    skin1, skin2 = bj.materials.get("Skin1"), bj.materials.get("Skin2")
    layer = bj.Material(skin1.sigma_a, skin1.sigma_s, skin1.g, eta)
    base = bj.Material(skin2.sigma_a, skin2.sigma_s, skin2.g, eta)
    outer = trimesh.creation.box(extents=(WIDTH_MM, WIDTH_MM, HEIGHT_MM))
    inner = trimesh.creation.box(
        extents=(WIDTH_MM - 2 * thickness, WIDTH_MM - 2 * thickness, HEIGHT_MM - 2 * thickness)
    )
    top = HEIGHT_MM / 2
    camera = bj.Camera((0, 0, top + CAMERA_HEIGHT_MM), (0, 0, top), (0, 1, 0), 30.0, size, size)
    if setup == "environment":
        light = bj.EnvironmentLight(1.0)
    else:
        light = bj.PointLight((0, 0, top + LIGHT_HEIGHT_MM), LIGHT_HEIGHT_MM**2)
    regions = [bj.Region("layer", outer, layer), bj.Region("base", inner, base, inside="layer")]
    return bj.LayeredScene(regions, camera, [light]), bj.Scene(outer, camera, [light]), layer, base


def _inverse(exact, prepared, layer, base, thickness):
    import bssrdf_jax as bj
    import fitting
    from bssrdf_jax.models import TwoLayerDiffusion

    out = {}
    for free, truth in (("base", base), ("layer", layer)):
        init = bj.Material(
            np.asarray(truth.sigma_a) * 1.3, np.asarray(truth.sigma_s) / 1.3, truth.g, truth.eta
        )
        fixed = {"layer": layer} if free == "base" else {"base": base}
        models = (
            ("two_layer_diffusion", TwoLayerDiffusion(thickness=thickness, **fixed)),
            (f"pbd_{free}_only", "pbd"),
        )
        for name, model in models:
            t0 = time.perf_counter()
            key = f"{free}_free/{name}"
            try:
                result = fitting.fit(exact.astype(np.float32), prepared, init=init, model=model)
            except Exception as error:  # a failed fit is a result too
                out[key] = {"error": f"{type(error).__name__}: {error}"}
                continue
            out[key] = {
                "sigma_a_rel_error": (
                    np.asarray(result.material.sigma_a) / np.asarray(truth.sigma_a) - 1
                ).tolist(),
                "sigma_s_rel_error": (
                    np.asarray(result.material.sigma_s) / np.asarray(truth.sigma_s) - 1
                ).tolist(),
                "seconds": time.perf_counter() - t0,
            }
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=1024)
    parser.add_argument("--thickness", default="0.1,0.3,1,3,10", help="layer thicknesses, mean free paths")
    args = parser.parse_args(argv)
    import jax

    import bssrdf_jax as bj
    from bssrdf_jax.models import TwoLayerDiffusion

    thicknesses = [float(x) for x in args.thickness.split(",")]
    skin1 = bj.materials.get("Skin1")
    mfp = float(1.0 / np.asarray(skin1.sigma_t)[1])
    report = {
        "machine": machine(),
        "settings": vars(args)
        | {
            "layer": "Skin1",
            "base": "Skin2",
            "mean_free_path_mm": mfp,
            "box_mm": [WIDTH_MM, WIDTH_MM, HEIGHT_MM],
            "light_height_mm": LIGHT_HEIGHT_MM,
        },
        "setups": {},
    }
    for setup, eta in (("environment", 1.3), ("point", 1.0)):
        rows = []
        prepared = None
        for t in thicknesses:
            d = t * mfp
            layered, single, layer, base = _scenes(d, eta, setup, args.size)
            t0 = time.perf_counter()
            exact, std = bj.transport.render_direct(layered, spp=args.spp, seed=17, progress=False)
            walk_seconds = time.perf_counter() - t0
            if prepared is None:
                prepared = bj.prepare(single, eta=eta, progress=False)
                # the mirror reflection: a material that returns nothing from below the surface
                black = bj.Material([1e4] * 3, [1e-6] * 3, 0.0, eta)
                mirror = np.asarray(bj.render(prepared, black, model="jensen2001"), np.float64)
            exact = exact - mirror
            models = {
                "two_layer_diffusion": (TwoLayerDiffusion(thickness=d, layer=layer), base),
                "pbd_layer_only": ("pbd", layer),
                "pbd_base_only": ("pbd", base),
                "tabulated_layer_only": ("tabulated", layer),
            }
            entry = {
                "thickness_mfp": t,
                "thickness_mm": d,
                "walk_seconds": walk_seconds,
                "exact_mean": exact.mean(axis=(0, 1)).tolist(),
                "exact_mean_stderr": (np.sqrt((std**2).sum(axis=(0, 1))) / std[..., 0].size).tolist(),
                "walk_pixel_rel_std_rms": np.sqrt(np.mean((std / exact) ** 2, axis=(0, 1))).tolist(),
                "models": {},
            }
            for name, (model, material) in models.items():
                image = np.asarray(bj.render(prepared, material, model=model), np.float64) - mirror
                entry["models"][name] = {
                    "mean_ratio": (image.mean(axis=(0, 1)) / exact.mean(axis=(0, 1))).tolist(),
                    "pixel_rel_rms": np.sqrt(np.mean((image / exact - 1.0) ** 2, axis=(0, 1))).tolist(),
                }
            if setup == "point":
                entry["inverse"] = _inverse(exact, prepared, layer, base, d)
            rows.append(entry)
            print(
                setup,
                f"d = {t:g} mfp ({d:.3f} mm)",
                {k: np.round(v["mean_ratio"], 3).tolist() for k, v in entry["models"].items()},
                f"walk {walk_seconds:.0f} s",
                flush=True,
            )
            if "inverse" in entry:
                print(
                    "  inverse",
                    {
                        k: {q: np.round(v, 3).tolist() for q, v in r.items() if q != "seconds"}
                        for k, r in entry["inverse"].items()
                    },
                    flush=True,
                )
        report["setups"][setup] = {"eta": eta, "rows": rows}

    # evaluation cost: the jitted binned render, two-layer model beside pbd (same prepared scene)
    layered, single, layer, base = _scenes(mfp, 1.3, "environment", args.size)
    prepared = bj.prepare(single, eta=1.3, progress=False)
    two_layer = jax.jit(lambda m: bj.render(prepared, m, model=TwoLayerDiffusion(thickness=mfp, layer=layer)))
    pbd = jax.jit(lambda m: bj.render(prepared, m, model="pbd"))
    grad_two = jax.jit(
        jax.grad(
            lambda a: bj.render(
                prepared,
                bj.Material(a, base.sigma_s, base.g, base.eta),
                model=TwoLayerDiffusion(thickness=mfp, layer=layer),
            ).sum()
        )
    )
    grad_pbd = jax.jit(
        jax.grad(
            lambda a: bj.render(prepared, bj.Material(a, base.sigma_s, base.g, base.eta), model="pbd").sum()
        )
    )
    timing = {}
    for name, fn, arg in (
        ("two_layer_diffusion", two_layer, base),
        ("pbd", pbd, base),
        ("two_layer_diffusion_grad", grad_two, base.sigma_a),
        ("pbd_grad", grad_pbd, base.sigma_a),
    ):
        compile_seconds, seconds, _ = timed(lambda: fn(arg), repeat=5)
        timing[name] = {"seconds": seconds, "compile_seconds": compile_seconds}
        print("render", name, f"{seconds * 1e3:.2f} ms (compile {compile_seconds:.1f} s)", flush=True)
    report["render_timing"] = timing
    report["peak_rss_mb"] = peak_rss_mb()
    print(f"wrote {write_json('layered_fast.json', report)}")


if __name__ == "__main__":
    main()
