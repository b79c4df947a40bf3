"""Physics core: published table, closed forms, invariants, gradients, bad inputs."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import well_conditioned_fd
from scipy import integrate

import bssrdf_jax as bj
from bssrdf_jax import materials, optics, profiles, single

# Jensen, Marschner, Levoy, Hanrahan 2001, "A Practical Model for Subsurface Light Transport",
# Table 1: total diffuse reflectance R_d (printed to 2 decimals) and diffuse mean free path
# l_d in mm (printed to 2 decimals), per R, G, B channel.
TABLE1 = {
    "Apple": ((0.85, 0.84, 0.53), (6.96, 6.40, 1.90)),
    "Chicken1": ((0.31, 0.15, 0.10), (11.61, 3.88, 1.75)),
    "Chicken2": ((0.32, 0.16, 0.10), (9.44, 3.35, 1.79)),
    "Cream": ((0.98, 0.90, 0.73), (15.03, 4.66, 2.54)),
    "Ketchup": ((0.16, 0.01, 0.00), (4.76, 0.57, 0.39)),
    "Marble": ((0.83, 0.79, 0.75), (8.51, 5.57, 3.95)),
    "Potato": ((0.77, 0.62, 0.21), (14.27, 7.23, 2.04)),
    "Skimmilk": ((0.81, 0.81, 0.69), (18.42, 10.44, 3.50)),
    "Skin1": ((0.44, 0.22, 0.13), (3.67, 1.37, 0.68)),
    "Skin2": ((0.63, 0.44, 0.34), (4.82, 1.69, 1.09)),
    "Wholemilk": ((0.91, 0.88, 0.76), (10.90, 6.58, 2.51)),
}


@pytest.mark.parametrize("name", sorted(TABLE1))
def test_table1_diffuse_mean_free_path(name):
    expected = np.array(TABLE1[name][1])
    got = np.asarray(materials.get(name).diffuse_mean_free_path)
    # printed to 2 decimals: half a unit in the last place
    np.testing.assert_allclose(got, expected, atol=0.005 + 1e-6)


def test_table1_total_diffuse_reflectance():
    residuals = []
    for name, (expected, _) in TABLE1.items():
        got = np.asarray(profiles.total_reflectance(materials.get(name)))
        residuals.append(got - np.array(expected))
    residuals = np.abs(np.array(residuals))
    # Table 1 prints 2 decimals.  All but one entry agree within 0.011; Chicken1 blue (0.126
    # from the closed form vs 0.10 printed) is the outlier.
    assert np.max(residuals) < 0.03
    assert np.sum(residuals > 0.011) <= 1
    assert np.mean(residuals) < 0.005


def test_spectralon_is_albedo_one():
    m = materials.get("spectralon")
    np.testing.assert_allclose(np.asarray(profiles.total_reflectance(m)), 1.0, rtol=1e-6)
    assert np.all(np.isinf(np.asarray(m.diffuse_mean_free_path)))


def test_presets_lookup():
    assert len(materials.names()) == 47
    a = materials.get("MARBLE")
    np.testing.assert_allclose(np.asarray(a.sigma_s), [2.19, 2.62, 3.00], rtol=1e-6)
    assert float(a.eta) == 1.5
    with pytest.raises(KeyError, match="Marble"):
        materials.get("marbel")
    g = materials.get("skin1", g=0.5)
    np.testing.assert_allclose(np.asarray(g.sigma_s_reduced), [0.74, 0.88, 1.01], rtol=1e-6)


def _fresnel_numpy(cos_i, eta):
    """Unpolarized Fresnel reflectance (independent numpy copy; 1 under total internal reflection)."""
    sin2_t = (1 - cos_i**2) / eta**2
    cos_t = np.sqrt(np.maximum(1 - sin2_t, 0.0))
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return np.where(sin2_t >= 1, 1.0, 0.5 * (rs**2 + rp**2))


# ---------- optics ----------


def test_fresnel_normal_incidence_and_tir():
    for eta in (1.0, 1.33, 1.5, 2.5):
        np.testing.assert_allclose(
            float(optics.fresnel_reflectance(1.0, eta)), ((eta - 1) / (eta + 1)) ** 2, rtol=1e-6, atol=1e-9
        )
    # inside glass beyond the critical angle (asin(1/1.5) = 41.8 deg)
    assert float(optics.fresnel_reflectance(np.cos(np.radians(60.0)), 1 / 1.5)) == 1.0
    assert float(optics.fresnel_reflectance(0.0, 1.0)) == 0.0
    assert float(optics.fresnel_reflectance(0.0, 1.5)) == pytest.approx(1.0)


def test_fresnel_brewster_angle():
    eta = 1.5
    cos_b = np.cos(np.arctan(eta))
    # at Brewster's angle the p-polarised reflectance vanishes: R = R_s / 2
    cos_t = np.sqrt(1 - (1 - cos_b**2) / eta**2)
    r_s = ((cos_b - eta * cos_t) / (cos_b + eta * cos_t)) ** 2
    np.testing.assert_allclose(float(optics.fresnel_reflectance(cos_b, eta)), r_s / 2, rtol=1e-5)


@pytest.mark.parametrize("eta", [1.0, 1.1, 1.3, 1.5, 2.0, 2.5])
def test_diffuse_fresnel_exact_vs_quadrature(eta):
    # independent: adaptive quadrature of the internal-side definition, with the TIR kink
    def integrand(mu):
        return 2 * mu * float(_fresnel_numpy(mu, 1.0 / eta))

    mu_c = np.sqrt(max(0.0, 1 - 1 / eta**2))
    expected = mu_c**2 + integrate.quad(integrand, mu_c, 1.0, epsabs=1e-10)[0]
    got = float(optics.diffuse_fresnel_reflectance(eta, "exact"))
    np.testing.assert_allclose(got, expected, atol=2e-6)
    poly = float(optics.diffuse_fresnel_reflectance(eta, "polynomial"))
    if eta >= 1.1:  # the Egan-Hilgeman fit is good to a few 1e-3 over its range
        assert abs(poly - expected) < 6e-3


def test_boundary_factor():
    np.testing.assert_allclose(float(optics.boundary_factor(1.0, "exact")), 1.0, atol=1e-6)
    f = float(optics.diffuse_fresnel_reflectance(1.3))
    np.testing.assert_allclose(float(optics.boundary_factor(1.3)), (1 + f) / (1 - f), rtol=1e-6)


# ---------- profile invariants ----------

PROFILE_MATERIALS = [
    bj.Material(0.01, 1.0),
    bj.Material(0.0, 5.0, eta=1.3),
    bj.Material(1.0, 1.0, g=0.5, eta=1.5),
    materials.get("ketchup"),
    materials.get("marble"),
]


@pytest.mark.parametrize("material", PROFILE_MATERIALS)
def test_dipole_positive_and_decreasing(material):
    r = np.concatenate([[0.0], np.geomspace(1e-4, 1e3, 400)])
    rd = np.asarray(profiles.dipole(r, material))
    assert np.all(np.isfinite(rd)) and np.all(rd >= 0)
    assert np.all(np.diff(rd, axis=0) <= 1e-12 * rd[:-1])


def _gauss_panels(edges, n=32):
    """Composite Gauss-Legendre nodes and weights over consecutive panels."""
    x, w = np.polynomial.legendre.leggauss(n)
    nodes, weights = [], []
    for a, b in itertools.pairwise(edges):
        nodes.append(0.5 * (b - a) * x + 0.5 * (b + a))
        weights.append(0.5 * (b - a) * w)
    return np.concatenate(nodes), np.concatenate(weights)


@pytest.mark.parametrize("material", PROFILE_MATERIALS)
def test_dipole_integrates_to_closed_form(material, x64):
    material = bj.Material(material.sigma_a, material.sigma_s, material.g, material.eta)
    scale = float(np.min(np.asarray(material.z_r)))
    # r = exp(u): int R_d 2 pi r dr = int R_d 2 pi r^2 du, panels spanning 1e-4 z_r .. 1e11 z_r
    # (at albedo 1 the tail decays like 1/r, so the range must be wide)
    u, w = _gauss_panels(np.log(scale) + np.linspace(np.log(1e-4), np.log(1e11), 150))
    r = np.exp(u)
    rd = np.asarray(profiles.dipole(r, material))
    numeric = np.sum((w * 2 * np.pi * r**2)[:, None] * rd, axis=0)
    np.testing.assert_allclose(numeric, np.asarray(profiles.total_reflectance(material)), rtol=1e-7)
    radius = 3.0 * scale
    u, w = _gauss_panels(np.log(radius) + np.linspace(np.log(1e-7), 0.0, 60))
    r = np.exp(u)
    partial = np.sum((w * 2 * np.pi * r**2)[:, None] * np.asarray(profiles.dipole(r, material)), axis=0)
    np.testing.assert_allclose(np.asarray(profiles.disk_reflectance(radius, material)), partial, rtol=1e-7)


def test_disk_tends_to_total():
    m = materials.get("skin1")
    big = np.asarray(profiles.disk_reflectance(1e4, m))
    np.testing.assert_allclose(big, np.asarray(profiles.total_reflectance(m)), rtol=1e-6)
    radii = np.geomspace(1e-3, 1e3, 50)
    disks = np.asarray(profiles.disk_reflectance(radii, m))
    assert np.all(np.diff(disks, axis=0) >= -1e-7)


def test_total_reflectance_bounds_and_monotone_in_albedo():
    albedo = np.linspace(0.0, 1.0, 101)
    sigma_t = 2.0
    for eta in (1.0, 1.3, 2.5):
        totals = np.array(
            [
                np.asarray(profiles.total_reflectance(bj.Material((1 - a) * sigma_t, a * sigma_t, eta=eta)))[
                    0
                ]
                for a in albedo
            ]
        )
        assert np.all(totals >= 0) and np.all(totals <= 1)
        assert np.all(np.diff(totals) > 0)


# ---------- single scattering ----------


def _direct_single_scattering(sigma_a, sigma_s, g, eta, cos_i):
    """R^(1) by brute 3-D quadrature over depth and outgoing direction (no closed-form depth integral)."""
    sigma_t = sigma_a + sigma_s
    cos_i_in = np.sqrt(1 - (1 - cos_i**2) / eta**2)
    sin_i_in = np.sqrt(1 - cos_i_in**2)
    t_in = 1 - _fresnel_numpy(cos_i, eta)
    z, wz = _gauss_panels(np.concatenate([[0.0], np.geomspace(1e-3, 60.0, 40)]) / sigma_t, n=16)
    mu_o, wm = _gauss_panels(np.linspace(0.0, 1.0, 9), n=16)
    phi, wp = _gauss_panels(np.linspace(0.0, 2 * np.pi, 9), n=16)
    z, mu_o, phi = np.meshgrid(z, mu_o, phi, indexing="ij")
    weights = wz[:, None, None] * wm[None, :, None] * wp[None, None, :]
    cos_o_in = np.sqrt(1 - (1 - mu_o**2) / eta**2)
    sin_o_in = np.sqrt(1 - cos_o_in**2)
    mu = sin_i_in * sin_o_in * np.cos(phi) - cos_i_in * cos_o_in
    phase = (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * mu) ** 1.5)
    t_out = 1 - _fresnel_numpy(mu_o, eta)
    beam = t_in * cos_i / cos_i_in * np.exp(-sigma_t * z / cos_i_in)  # flux density at depth z
    # radiance leaving = T_o / eta^2 int sigma_s p beam e^{-sigma_t s} ds, with ds = dz / cos_o'
    integrand = t_out / eta**2 * sigma_s * phase * beam * np.exp(-sigma_t * z / cos_o_in) / cos_o_in * mu_o
    return np.sum(weights * integrand) / cos_i


@pytest.mark.parametrize(
    "sigma_a,sigma_s,g,eta,cos_i",
    [(0.1, 1.0, 0.0, 1.0, 1.0), (0.05, 2.0, 0.6, 1.3, 0.7), (0.5, 0.5, -0.3, 1.5, 0.4)],
)
def test_single_scattering_half_space_vs_direct_integration(sigma_a, sigma_s, g, eta, cos_i, x64):
    m = bj.Material(sigma_a, sigma_s, g, eta)
    got = float(single.total_reflectance(m, cos_i)[0])
    expected = _direct_single_scattering(sigma_a, sigma_s, g, eta, cos_i)
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_single_scattering_isotropic_closed_form():
    # eta = 1, g = 0, normal incidence: R = (albedo / 2) (1 - ln 2)
    m = bj.Material(0.2, 1.8)
    np.testing.assert_allclose(
        np.asarray(single.total_reflectance(m, 1.0)), 0.9 / 2 * (1 - np.log(2)), rtol=1e-6
    )


def test_single_scattering_float32_matches_float64():
    m32 = materials.get("skin2", g=0.8)
    r32 = np.asarray(single.total_reflectance(m32, 0.6))
    d32 = np.asarray(profiles.dipole(np.geomspace(1e-3, 30, 64), m32))
    assert r32.dtype == np.float32
    jax.config.update("jax_enable_x64", True)
    try:
        m64 = bj.Material(np.asarray(m32.sigma_a), np.asarray(m32.sigma_s), np.asarray(m32.g), float(m32.eta))
        r64 = np.asarray(single.total_reflectance(m64, 0.6))
        d64 = np.asarray(profiles.dipole(np.geomspace(1e-3, 30, 64), m64))
        assert r64.dtype == np.float64
    finally:
        jax.config.update("jax_enable_x64", False)
    np.testing.assert_allclose(r32, r64, rtol=2e-6)
    np.testing.assert_allclose(d32, d64, rtol=2e-5)


def test_segment_integral_exact():
    # int_0^L (f0 + (f1-f0) t/L) e^{-(t0 + (t1-t0) t/L)} dt against quadrature, both slopes
    for t0, t1 in [(0.3, 5.0), (5.0, 0.3), (1.0, 1.0 + 1e-6), (0.0, 300.0)]:
        f0, f1, length = 2.0, -1.0, 0.7

        def f(t, t0=t0, t1=t1):
            return (f0 + (f1 - f0) * t / length) * np.exp(-(t0 + (t1 - t0) * t / length))

        expected = integrate.quad(f, 0, length, epsabs=1e-13, limit=200)[0]
        got = float(single.segment_integral(length, t0, t1, f0, f1))
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-10)


# ---------- transformations and gradients ----------


def test_material_is_a_pytree():
    m = materials.get("marble")

    @jax.jit
    def brightness(material):
        return jnp.sum(profiles.total_reflectance(material))

    g = jax.grad(brightness)(m)
    assert isinstance(g, bj.Material)
    jac = jax.jit(jax.jacfwd(lambda sa: profiles.total_reflectance(bj.Material(sa, m.sigma_s, m.g, m.eta))))(
        m.sigma_a
    )
    assert jac.shape == (3, 3) and np.all(np.isfinite(np.asarray(jac)))
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), m, materials.get("skin1"))
    out = jax.vmap(profiles.total_reflectance)(stacked)
    assert out.shape == (2, 3)


SIGMA_A = [0.0, 1e-6, 1e-3, 0.1, 1.0, 10.0]
SIGMA_S = [0.0, 1e-3, 1.0, 100.0, 1e4]
G = [-0.9, 0.0, 0.9]
ETA = [1.0, 1.3, 2.5]


def _mat(sa, ss, g, eta):
    # the checked channel is 0; the others hold ordinary values, so that no zero cotangent
    # meets the (true) infinite d/dsigma_a of a channel at sigma_a = 0 (IEEE 0 * inf = NaN)
    return bj.Material(jnp.stack([sa, 0.01, 0.1]), jnp.stack([ss, 1.0, 2.0]), jnp.stack([g, 0.0, 0.3]), eta)


# Each entry point as a scalar function of (sigma_a, sigma_s, g, eta); traced g and eta keep it
# to one compilation per function.
SCALAR_FUNCTIONS = {
    "dipole(r=0)": lambda sa, ss, g, eta: profiles.dipole(0.0, _mat(sa, ss, g, eta))[0],
    "dipole(r=0.5)": lambda sa, ss, g, eta: profiles.dipole(0.5, _mat(sa, ss, g, eta))[0],
    "dipole(r=5)": lambda sa, ss, g, eta: profiles.dipole(5.0, _mat(sa, ss, g, eta))[0],
    "dipole(r=1e4, underflow)": lambda sa, ss, g, eta: profiles.dipole(1e4, _mat(sa, ss, g, eta))[0],
    "disk(R=0.3)": lambda sa, ss, g, eta: profiles.disk_reflectance(0.3, _mat(sa, ss, g, eta))[0],
    "total": lambda sa, ss, g, eta: profiles.total_reflectance(_mat(sa, ss, g, eta))[0],
    "single(cos=0.8)": lambda sa, ss, g, eta: single.total_reflectance(
        _mat(sa, ss, g, eta), 0.8, n_mu=16, n_phi=16
    )[0],
}


@pytest.mark.parametrize("name", sorted(SCALAR_FUNCTIONS))
def test_gradients_finite_and_match_finite_differences(name, x64):
    f = jax.jit(SCALAR_FUNCTIONS[name])
    value_and_grad = jax.jit(jax.value_and_grad(SCALAR_FUNCTIONS[name], argnums=(0, 1, 2)))
    worst = (0.0, None)
    checked = 0
    for eta, g, sa, ss in itertools.product(ETA, G, SIGMA_A, SIGMA_S):
        if sa + ss == 0:
            continue
        value, (d_sa, d_ss, d_g) = value_and_grad(sa, ss, g, eta)
        value, d_sa, d_ss, d_g = float(value), float(d_sa), float(d_ss), float(d_g)
        where = f"{name} eta={eta} g={g} sigma_a={sa} sigma_s={ss}"
        assert np.isfinite(value), where
        assert np.isfinite(d_ss) and np.isfinite(d_g), where
        if name == "total" and sa == 0.0 and ss > 0:
            # sqrt(sigma_a) behaviour, documented: the true -inf as a huge negative number, so
            # that the other derivatives at sigma_a = 0 are not 0 x inf = NaN
            assert d_sa <= -1e150, where
            continue
        assert np.isfinite(d_sa), where
        cases = (
            (d_sa, lambda t: float(f(t, ss, g, eta)), sa, "sigma_a"),
            (d_ss, lambda t: float(f(sa, t, g, eta)), ss, "sigma_s"),
            (d_g, lambda t: float(f(sa, ss, t - 1.0, eta)), g + 1.0, "g"),  # shift: g + 1 >= 0
        )
        for ad, fn, x, wrt in cases:
            fd, ok = well_conditioned_fd(fn, x)
            if not ok or abs(fd) < 1e-12 * max(abs(value), 1e-300):
                continue
            rel = abs(ad - fd) / abs(fd)
            checked += 1
            if rel > worst[0]:
                worst = (rel, f"{where} d/d{wrt}")
    print(f"{name}: checked {checked} derivatives; worst relative error {worst[0]:.2e} at {worst[1]}")
    assert checked > 150
    assert worst[0] <= 1e-6, worst


def test_log_parameterisation_gradients_finite():
    for log_sa in (np.log(1e-12), np.log(1e-6), 0.0):

        def f(log_sa, log_ss):
            m = bj.Material(jnp.exp(log_sa) * jnp.ones(3), jnp.exp(log_ss) * jnp.ones(3), 0.0, 1.3)
            return (
                profiles.total_reflectance(m)[0]
                + profiles.dipole(1.0, m)[0]
                + single.total_reflectance(m, 1.0)[0]
            )

        grads = jax.grad(f, argnums=(0, 1))(log_sa, np.log(2.0))
        assert all(np.isfinite(float(x)) for x in grads)


# ---------- bad inputs ----------


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(sigma_a=-0.1, sigma_s=1.0), r"sigma_a must be >= 0"),
        (dict(sigma_a=0.1, sigma_s=-1.0), r"sigma_s must be >= 0"),
        (dict(sigma_a=np.nan, sigma_s=1.0), r"sigma_a must be finite"),
        (dict(sigma_a=0.1, sigma_s=np.inf), r"sigma_s must be finite"),
        (dict(sigma_a=0.0, sigma_s=0.0), r"vacuum"),
        (dict(sigma_a=[0.1, 0.2], sigma_s=1.0), r"sigma_a must be a scalar or an RGB triple"),
        (dict(sigma_a=0.1, sigma_s=1.0, g=1.0), r"g must lie in \(-1, 1\)"),
        (dict(sigma_a=0.1, sigma_s=1.0, eta=0.9), r"eta must lie in \[1, 3\]"),
        (dict(sigma_a=0.1, sigma_s=1.0, eta=[1.3, 1.3, 1.3]), r"eta must be a scalar"),
    ],
)
def test_bad_material_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bj.Material(**kwargs)


def test_validation_under_tracing_does_not_inspect_tracers():
    # constructing inside jit must not try to read tracer values (its checks run at runtime,
    # tests/test_inputs.py)
    out = jax.jit(lambda sa: profiles.total_reflectance(bj.Material(sa, 1.0)))(jnp.full(3, 0.1))
    assert out.shape == (3,)
