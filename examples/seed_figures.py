"""Reproduce the seed report's figures: the marble cube lit from the top and the cylinder of milk.

    python examples/seed_figures.py [--out figures] [--size 256] [--samples 65536]

For each object it writes PNGs of: the full BSSRDF (diffusion + single scattering), an opaque
Lambertian surface of the same total diffuse reflectance (the seed's Figures 2 and 3), the
single-scattering-only image (Figures 4, 5) and the diffusion-only image (Figures 6, 7).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import bssrdf_jax as bj
import data_synth
from bssrdf_jax import io


def figures(mesh_name: str, material_name: str, out: Path, size: int, samples: int):
    material = bj.materials.get(material_name)
    mesh = data_synth.scenes.mesh(mesh_name)
    camera = data_synth.scenes.framing_camera(mesh, size)
    scene = bj.Scene(mesh, camera, [bj.DirectionalLight((0.0, -1.0, 0.0), (1.0, 1.0, 1.0))])
    prepared = bj.prepare(scene, eta=float(material.eta), n_samples=samples)
    full = np.asarray(bj.render(prepared, material))
    exposure = io.auto_exposure(full, prepared.mask)  # one exposure for all four images
    images = {
        "bssrdf": full,
        # the same total reflectance as the default profile model (multiple + single scattering)
        "lambertian": np.asarray(bj.render_lambertian(prepared, bj.profiles.reflectance(material))),
        "single": np.asarray(bj.render(prepared, material, terms=("single",))),
        "diffusion": np.asarray(bj.render(prepared, material, terms=("diffusion",))),
    }
    for name, image in images.items():
        path = io.write_image(out / f"{material_name}_{mesh_name}_{name}.png", image, exposure=exposure)
        print(path)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="figures")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--samples", type=int, default=65536)
    args = parser.parse_args()
    out = Path(args.out)
    figures("cube", "marble", out, args.size, args.samples)
    figures("cylinder", "wholemilk", out, args.size, args.samples)


if __name__ == "__main__":
    main()
