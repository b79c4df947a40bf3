import pickle, numpy as np, bssrdf_jax as bj, data_synth

size = 24
target = pickle.load(open(f"/tmp/uniform_sphere_uni_target{size}.pkl", "rb"))
base = data_synth.scenes.sphere(size=size)
scene = data_synth.scenes.relit(base, [bj.EnvironmentLight(1.0)])
m = target.mask.reshape(-1)
rows = np.flatnonzero(m)
img = target.image.reshape(-1, 3)[rows].astype(float)
sd = target.noise_std.reshape(-1, 3)[rows].astype(float)
sa_t = np.array([0.0021, 0.0041, 0.0071])
ss_t = np.array([2.19, 2.62, 3.0])
sa_f = np.array([0.001994, 0.003587, 0.005491])
ss_f = np.array([0.4527, 0.5157, 0.4735])
cases = {
    "truth": (sa_t, ss_t),
    "fit": (sa_f, ss_f),
    "sa_f,ss1.05": (sa_f, np.array([1.05, 1.357, 0.818])),
    "sa_f,ss*2": (sa_f, 2 * ss_f),
    "truth ss*0.2": (sa_t, 0.2 * ss_t),
    "sa_f ss_t": (sa_f, ss_t),
    "sa_f ss_t*3": (sa_f, 3 * ss_t),
}
for k, (a, s) in cases.items():
    v, var = bj.transport.walk_direct(scene, bj.Material(a, s, 0.0, 1.5), spp=512, seed=11, pixels=rows)
    chi = ((v - img) ** 2 / (sd**2 + var)).sum(0)
    print(
        f"{k:15s} chi2 per channel {np.round(chi, 1)} n={len(rows)} mean ratio {np.round(v.sum(0) / img.sum(0), 4)}"
    )
