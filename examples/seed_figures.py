"""Reproduce the seed report's figures: the marble cube lit from the top and the cylinder of milk.

    python examples/seed_figures.py [--out figures] [--size 256] [--samples 65536] [--paths 64]

For each object it writes PNGs of: the full BSSRDF (diffusion + single scattering), an opaque
Lambertian surface of the same total diffuse reflectance (the seed's Figures 2 and 3), the
single-scattering-only image (Figures 4, 5) and the diffusion-only image (Figures 6, 7).

Then the seed's Figure 8 done properly: its "glass of milk" was a milk cylinder with no glass
(the seed could not render glass around milk).  ``wholemilk_glass_seed.png`` is that cylinder
(the BSSRDF, eta 1.3 to air); ``wholemilk_glass_real.png`` the same milk inside a 1 mm clear
glass wall (eta 1.5; the milk meets the glass at 1.3 / 1.5), by exact transport through the
nested media (``--paths`` per pixel).  Both under a uniform environment, one exposure: a
directional light cannot be seen through a smooth dielectric.  The background is drawn black in
both (in a uniform environment a nearly white object would vanish against it).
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


def glass_of_milk(out: Path, size: int, samples: int, paths: int):
    milk = bj.materials.get("wholemilk")
    real = data_synth.scenes.glass_of_milk(size=size, milk=milk)
    seed = bj.Scene(real.region("glass").mesh, real.camera, real.lights)  # the cylinder, no glass
    prepared = bj.prepare(seed, eta=float(milk.eta), n_samples=samples)
    images = {
        "seed": np.asarray(bj.render(prepared, milk)),
        "real": bj.transport.render_direct(real, spp=paths)[0],
    }
    images["real"][~prepared.mask] = 0.0  # both against black (the environment lights them, unseen)
    exposure = io.auto_exposure(images["seed"], prepared.mask)
    for name, image in images.items():
        print(io.write_image(out / f"wholemilk_glass_{name}.png", image, exposure=exposure))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="figures")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--paths", type=int, default=64, help="paths per pixel of the real glass of milk")
    args = parser.parse_args()
    out = Path(args.out)
    figures("cube", "marble", out, args.size, args.samples)
    figures("cylinder", "wholemilk", out, args.size, args.samples)
    glass_of_milk(out, args.size, args.samples, args.paths)


if __name__ == "__main__":
    main()
