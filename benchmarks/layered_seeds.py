"""The layered forward comparison at several seeds: is a z mean beside the ±0.1 goal in
layered.json a bias or one seed's chance?

    python -m benchmarks.layered_seeds [--seeds 10,30,40,50,60] [--size 32]

Renders benchmarks.layered's two-layer sphere under the environment (skin1 1 mm over skin2,
η 1.3) with the exact walk and with Mitsuba 3 volpath at each seed (seed 10 is layered.json's),
as benchmarks.layered does, and reports per seed and over the seeds the mean radiance ratio
(with its standard error) and the per-pixel z mean and std.  Writes results/layered_seeds.json.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", default="10,30,40,50,60")
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=1024, help="paths per pixel of the exact walk")
    parser.add_argument("--mitsuba-spp", type=int, default=32)
    parser.add_argument("--passes", type=int, default=64)
    args = parser.parse_args()
    import data_synth
    from benchmarks.layered import _forward

    seeds = [int(s) for s in args.seeds.split(",")]
    scene = data_synth.scenes.two_layer_sphere(size=args.size)
    report = {
        "machine": machine(),
        "settings": vars(args),
        "case": "two-layer sphere, environment",
        "seeds": {},
    }
    for seed in seeds:
        entry = _forward(scene, args, seed=seed)
        report["seeds"][str(seed)] = entry
        print(
            seed,
            "mean ratio",
            np.round(entry["mean_ratio"], 4),
            "+-",
            np.round(entry["mean_ratio_error"], 4),
            "z",
            np.round(entry["z_noisy"]["mean"], 3),
            np.round(entry["z_noisy"]["std"], 3),
            flush=True,
        )
    entries = list(report["seeds"].values())
    z = np.array([e["z_noisy"]["mean"] for e in entries])
    ratio = np.array([e["mean_ratio"] for e in entries])
    ratio_error = np.array([e["mean_ratio_error"] for e in entries])
    report["over_seeds"] = {
        "seeds": len(entries),
        "mean_ratio": ratio.mean(0).tolist(),
        "mean_ratio_error": (np.sqrt((ratio_error**2).sum(0)) / len(entries)).tolist(),
        "z_mean": z.mean(0).tolist(),
        "z_mean_min": z.min(0).tolist(),
        "z_mean_max": z.max(0).tolist(),
        "z_std_min": float(min(min(e["z_noisy"]["std"]) for e in entries)),
        "z_std_max": float(max(max(e["z_noisy"]["std"]) for e in entries)),
    }
    report["peak_rss_mb"] = peak_rss_mb()
    print("over seeds", report["over_seeds"], flush=True)
    print(f"wrote {write_json('layered_seeds.json', report)}")


if __name__ == "__main__":
    main()
