"""Per-pixel z-scores of one path table against independent tables of the same scene: a self-test
of the forward metric of benchmarks/own_shape.py, where no model error exists.

    python -m benchmarks.z_scores [--material marble] [--size 64] [--spp 256]
                                  [--reference-tables 3] [--variance-tables 2]

The data_synth cube under its directional light, index-matched, the material's truth.  Table A
(seed 1, ``spp`` paths) against the mean of ``reference-tables`` others (seeds 2, 3, ...), every
table evaluated at the truth.  Both are unbiased estimates of the same image, so a z-score that
measures bias should have mean 0.  z = (A - reference) / sqrt(var_A + var_reference), with var_A
- "own": A's variance estimated from A's own paths (what own_shape's z does);
- "independent": from ``variance-tables`` more tables (other seeds), their mean;
var_reference is the reference tables' own, over their count.  Over all pixels where the
reference is positive, and over the pixels a fit keeps (relative std <= fitting.TABLE_RELATIVE_STD,
judged by A's own variance against A, as own_shape does, or by the independent variance against the
reference).  Also the ratio of A's total radiance to the reference's (a heavy-tailed estimate's
typical sum lies below its mean).
Writes benchmarks/results/z_scores.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks._common import machine, write_json


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--material", default="marble")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--reference-tables", type=int, default=3)
    parser.add_argument("--variance-tables", type=int, default=2)
    args = parser.parse_args(argv)
    if args.reference_tables < 1 or args.variance_tables < 1:
        parser.error("--reference-tables and --variance-tables must be >= 1")

    import bssrdf_jax as bj
    import data_synth
    import fitting

    preset = bj.materials.get(args.material)
    truth = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
    scene = data_synth.scenes.cube(size=args.size)
    t0 = time.perf_counter()
    images, variances = [], []
    for seed in range(1, 2 + args.reference_tables + args.variance_tables):
        table = bj.trace_paths(scene, truth, spp=args.spp, seed=seed, progress=False)
        images.append(np.asarray(table.render_pixels(truth), np.float64))
        variances.append(np.asarray(table.pixel_variance(truth), np.float64))
    trace_s = time.perf_counter() - t0
    split = 1 + args.reference_tables
    image, own = images[0], variances[0]
    reference = np.mean(images[1:split], axis=0)
    reference_var = np.mean(variances[1:split], axis=0) / args.reference_tables
    independent = np.mean(variances[split:], axis=0)
    threshold = fitting.TABLE_RELATIVE_STD
    kept_own = np.all(np.sqrt(own) <= threshold * np.abs(image), axis=1)
    kept_independent = np.all(np.sqrt(independent) <= threshold * np.abs(reference), axis=1)
    rows = {}
    for label, variance, kept in (("own", own, kept_own), ("independent", independent, kept_independent)):
        positive = np.all(reference > 0, axis=1) & np.all(reference_var + variance > 0, axis=1)
        for subset, select in (("all", positive), ("kept", positive & kept)):
            z = (image - reference)[select] / np.sqrt(reference_var[select] + variance[select])
            rows[f"{label}_{subset}"] = {
                "pixels": int(select.sum()),
                "z_mean": z.mean(0).tolist(),
                "z_std": z.std(0).tolist(),
                "mean_ratio": (image[select].sum(0) / reference[select].sum(0)).tolist(),
            }
            print(label, subset, rows[f"{label}_{subset}"], flush=True)
    report = {"machine": machine(), "settings": vars(args), "trace_s": trace_s, "rows": rows}
    print(f"wrote {write_json('z_scores.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
