"""Fit sigma_a and sigma_s to an EXR of an object of known geometry and lighting, then run MCMC.

    python examples/fit_your_image.py IMAGE.exr --mesh object.ply --eta 1.3 \
        --camera 0,0,60:0,0,0:0,1,0:30 --light dir:0,-1,-1:1 --noise-std 0.002

The camera is origin:target:up:fov_deg (mm, degrees; Mitsuba's look-at, fov along x); the image
size comes from the EXR.  Without --noise-std the noise level is estimated from the residuals.
``fitting.fit`` picks the rung of the ladder the scene needs; --scale frees an unknown exposure
per channel (a photograph's).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import trimesh

import bssrdf_jax as bj
import fitting
from bssrdf_jax import io


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("image")
    parser.add_argument("--mesh", required=True)
    parser.add_argument("--eta", type=float, required=True)
    parser.add_argument("--camera", required=True, help="origin:target:up:fov_deg")
    parser.add_argument("--light", action="append", required=True)
    parser.add_argument("--noise-std", type=float, help="per-pixel noise std (radiance units)")
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--scale", action="store_true", help="fit an unknown image scale per channel")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--out", default="fit_out")
    args = parser.parse_args()

    image = io.read_image(args.image)[..., :3]
    origin, target, up, fov = args.camera.split(":")
    camera = bj.Camera(
        [float(v) for v in origin.split(",")],
        [float(v) for v in target.split(",")],
        [float(v) for v in up.split(",")],
        float(fov),
        image.shape[1],
        image.shape[0],
    )
    mesh = trimesh.load(args.mesh, force="mesh")
    scene = bj.Scene(mesh, camera, [bj.parse_light(s) for s in args.light])
    data = image
    if args.noise_std:
        from data_synth import Target

        origins, directions = camera.rays()
        mask = mesh.ray.intersects_any(origins, directions).reshape(image.shape[:2])
        data = Target(image, mask, np.full_like(image, args.noise_std), {})
    free = ("sigma_a", "sigma_s", "scale") if args.scale else ("sigma_a", "sigma_s")
    result = fitting.fit(data, scene, eta=args.eta, free=free, render=fitting.Render(n_samples=args.samples))
    print(json.dumps(result.summary(), indent=2, default=str))
    chain = fitting.mcmc(result, n_steps=args.steps)
    chain.save(f"{args.out}/chain.npz")
    chain.corner_plot(f"{args.out}/corner.png")
    print(json.dumps(chain.summary, indent=2))


if __name__ == "__main__":
    main()
