"""How far is this renderer's full image from Mitsuba 3's volumetric path tracing?

    python -m benchmarks.model_vs_mitsuba [--size 64] [--spp 64] [--passes 4] [--materials marble,skin1]

For each material, the cube scene of data_synth is rendered by both (this renderer: binned, 65536
samples; Mitsuba: volpath, unbounded depth) and the relative error over the mask (eroded by one
pixel: Mitsuba box-filters silhouette pixels) is summarised by its mean and 95th percentile.
Two configurations: the scene's directional light with an index-matched boundary (eta = 1, null
BSDF), and a constant environment with the preset's eta (smooth dielectric).  Mitsuba cannot
render a delta light through a smooth dielectric (no sampled path reaches it), hence the split.
Every profile model is rendered from the same prepared scene against the same Mitsuba image.
A measured figure of each model's error, not a pass/fail bar.
Writes benchmarks/results/model_vs_mitsuba.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from scipy import ndimage

from benchmarks._common import machine, write_json


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--passes", type=int, default=4)
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--materials", default="marble,skin1")
    args = parser.parse_args(argv)

    import bssrdf_jax as bj
    import data_synth
    from bssrdf_jax import io

    report = {
        "machine": machine(),
        "size": args.size,
        "spp": args.spp,
        "passes": args.passes,
        "materials": {},
    }
    configs = []
    for name in args.materials.split(","):
        preset = bj.materials.get(name)
        cube = data_synth.scenes.cube(size=args.size)
        matched = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
        configs.append((f"{name}_directional_eta1", matched, cube))
        env = bj.Scene(cube.mesh, cube.camera, [bj.EnvironmentLight(1.0)])
        configs.append((f"{name}_environment_eta{float(preset.eta):g}", preset, env))
    for name, material, scene in configs:
        t0 = time.perf_counter()
        reference, stderr = data_synth.render_mitsuba(
            scene, material, spp=args.spp, passes=args.passes, progress=True
        )
        mitsuba_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        prepared = bj.prepare(scene, eta=float(material.eta), n_samples=args.samples, progress=False)
        prepare_s = time.perf_counter() - t0
        inner = ndimage.binary_erosion(prepared.mask, iterations=1)
        ref = reference[inner]
        # per channel: pixels above 2% of the channel's maximum (dark pixels are MC noise)
        keep = ref > 0.02 * ref.max(axis=0, keepdims=True)
        mc = (
            float(np.median((stderr[inner] / np.where(keep, ref, 1.0))[keep])) if stderr is not None else None
        )
        report["materials"][name] = {
            "mitsuba_s": mitsuba_s,
            "prepare_s": prepare_s,
            "median_mc_relative_stderr": mc,
            "pixels_per_channel": keep.sum(0).tolist(),
            "models": {},
        }
        for model in bj.profiles.MODELS:
            ours = np.asarray(bj.render(prepared, material, model=model))
            mine = ours[inner]
            rel = np.where(keep, np.abs(mine - ref) / np.where(keep, ref, 1.0), np.nan)
            signed = np.where(keep, (mine - ref) / np.where(keep, ref, 1.0), np.nan)
            entry = {
                "mean_relative_error": np.nanmean(rel, axis=0).tolist(),
                "p95_relative_error": np.nanpercentile(rel, 95, axis=0).tolist(),
                "mean_signed_relative_error": np.nanmean(signed, axis=0).tolist(),
                "mean_radiance_ratio_ours_over_mitsuba": (mine.mean(0) / ref.mean(0)).tolist(),
            }
            report["materials"][name]["models"][model] = entry
            print(name, model, {k: np.round(v, 3).tolist() for k, v in entry.items()}, flush=True)
            if model == bj.profiles.DEFAULT_MODEL:
                io.write_image(f"benchmarks/results/model_vs_mitsuba_{name}_bssrdf.exr", ours)
        io.write_image(f"benchmarks/results/model_vs_mitsuba_{name}_mitsuba.exr", reference)
    print(f"wrote {write_json('model_vs_mitsuba.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
