import time, warnings, sys, pickle, numpy as np
import bssrdf_jax as bj, data_synth, fitting

size = 24
spp = int(sys.argv[1])
target = pickle.load(open(f"/tmp/uniform_sphere_uni_target{size}.pkl", "rb"))
base = data_synth.scenes.sphere(size=size)
scene = data_synth.scenes.relit(base, [bj.EnvironmentLight(1.0)])
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    result = fitting.fit(
        target, scene, model="own-shape", eta=1.5, tables=fitting.Tables(spp=spp), progress=False
    )
print("fit seconds", time.perf_counter() - t0)
truth = dict(sigma_a=[0.0021, 0.0041, 0.0071], sigma_s=[2.19, 2.62, 3.0])
for k, iv in result.intervals.items():
    key, c = k[:-3], "RGB".index(k[-2])
    t = truth[key][c]
    print(k, iv.describe(), "truth", t, "in95", iv.contains(t))
for w in result.warnings:
    print("W:", w[-400:])
print("shift", result.table_error["pooled"].get("variance_bias") if result.table_error else None)
pool = result.table_error["pooled"]
for k in ("uncorrected", "corrected"):
    if k in pool:
        print(k, np.round(np.exp(np.asarray(pool[k])), 5))
print("chosen", pool["chosen"])
