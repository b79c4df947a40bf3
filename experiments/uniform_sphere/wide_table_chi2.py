import pickle, numpy as np, bssrdf_jax as bj, data_synth, jax.numpy as jnp

size = 24
target = pickle.load(open(f"/tmp/uniform_sphere_uni_target{size}.pkl", "rb"))
base = data_synth.scenes.sphere(size=size)
scene = data_synth.scenes.relit(base, [bj.EnvironmentLight(1.0)])
sa_t = np.array([0.0021, 0.0041, 0.0071])
ss_t = np.array([2.19, 2.62, 3.0])
sa_f = np.array([0.001994, 0.003587, 0.005491])
ss_f = np.array([0.4527, 0.5157, 0.4735])
fitm = bj.Material(sa_f, ss_f, 0.0, 1.5)
st = np.asarray(fitm.sigma_t)
import sys

spp = int(sys.argv[1]) if len(sys.argv) > 1 else 64
ratio = float(sys.argv[2]) if len(sys.argv) > 2 else 1.5
tab = bj.trace_paths(
    scene,
    fitm,
    sigma_t_range=(st.min() / 16, st.max() * 16),
    spp=spp,
    seed=17,
    progress=False,
    sigma_t_ratio=ratio,
)
print("nodes", np.round(np.exp(tab.log_sigma_t), 3))
rows = np.asarray(tab.pixel_index)
keep = target.mask.reshape(-1)[rows]
print("table pixels", len(rows), "in mask", keep.sum())
rows = rows[keep]
img = target.image.reshape(-1, 3)[rows].astype(float)
sd = target.noise_std.reshape(-1, 3)[rows].astype(float)
cases = {
    "truth": (sa_t, ss_t),
    "fit": (sa_f, ss_f),
    "sa_f,ss1.05": (sa_f, np.array([1.05, 1.357, 0.818])),
    "sa_f,ss*2": (sa_f, 2 * ss_f),
    "truth ss*0.2": (sa_t, 0.2 * ss_t),
    "sa_f ss_t": (sa_f, ss_t),
}
for k, (a, s) in cases.items():
    m = bj.Material(a, s, 0.0, 1.5)
    v = np.asarray(tab.render_pixels(m)).reshape(-1, 3)[keep]
    var = np.asarray(tab.pixel_variance(m)).reshape(-1, 3)[keep]
    chi = ((v - img) ** 2 / (sd**2 + var)).sum(0)
    chi0 = ((v - img) ** 2 / (sd**2)).sum(0)
    print(
        f"{k:15s} table chi2 {np.round(chi, 1)}  (target var only {np.round(chi0, 1)}) var share {np.median(var / sd**2):.2f}"
    )
