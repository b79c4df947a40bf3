"""The two-layer diffusion model (``bssrdf_jax.models.TwoLayerDiffusion``).

Independent expectations: the seed's dipole in closed form in real space (one medium split in two,
and a thick layer, must give it exactly, through the frequency-space solution and the Hankel
transform); a finite-volume solution of the 1-D diffusion equation in frequency space (numpy /
scipy.sparse, written here) for the layered Green's function; finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
from conftest import assert_coefficient_gradients
from test_render import slab_scene

import bssrdf_jax as bj
import fitting
from bssrdf_jax.models import TwoLayerDiffusion
from bssrdf_jax.models._base import ProfileModel
from bssrdf_jax.models._two_layer import two_layer_hat
from bssrdf_jax.models.profiles import dipole, total_reflectance

RADII = np.geomspace(1e-3, 10.0, 25)


def _skin(name, eta=1.3):
    m = bj.materials.get(name)
    return bj.Material(m.sigma_a, m.sigma_s, m.g, eta)


@pytest.mark.parametrize("thickness", [0.3, 3.0])
@pytest.mark.parametrize("eta", [1.0, 1.3])
def test_one_medium_split_in_two_is_its_own_dipole(thickness, eta):
    medium = _skin("Skin1", eta)
    model = TwoLayerDiffusion(thickness=thickness, base=medium)
    got = np.asarray(model.profile(RADII, medium), np.float64)
    expected = np.asarray(dipole(RADII, medium), np.float64)
    # float32 transforms: relative 2e-3, and 1e-7 of the peak absolute far out in the tail
    np.testing.assert_allclose(got, expected, rtol=2e-3, atol=1e-7 * expected.max())
    np.testing.assert_allclose(
        np.asarray(model.total(medium)), np.asarray(total_reflectance(medium)), rtol=1e-5
    )


def test_thick_layer_is_the_layer_dipole_and_integrals_agree():
    layer, base = _skin("Skin1"), _skin("Skin2")
    model = TwoLayerDiffusion(thickness=80.0, base=base)
    np.testing.assert_allclose(
        np.asarray(model.profile(RADII, layer)), np.asarray(dipole(RADII, layer)), rtol=2e-3, atol=1e-8
    )
    # a thin layer: the closed-form total (k = 0) against the default quadrature of the profile
    thin = TwoLayerDiffusion(thickness=0.5, base=base)
    np.testing.assert_allclose(
        np.asarray(thin.total(layer)), np.asarray(ProfileModel.total(thin, layer)), rtol=1e-3
    )
    edges = jnp.asarray(np.concatenate([[0.0], np.geomspace(1e-3, 80.0, 200)]))
    np.testing.assert_allclose(
        np.asarray(thin.bins(edges, layer)).sum(0), np.asarray(thin.total(layer)), rtol=1e-3
    )


def _finite_volume_exitance(k, layer, base, thickness, depth, channel, h=2e-3):
    """D1 dphi/dz at z = 0 for a unit source at ``depth`` (mm), the 2-D Fourier mode k (mm^-1):
    ``-(D phi')' + (sigma_a + D k^2) phi = delta``, phi = 0 at the extrapolated boundary
    ``-2 A D1`` (Jensen's polynomial F_dr), phi / n^2 and D phi' continuous at ``thickness``,
    phi -> 0 deep down; solved in psi = phi / n^2 on a uniform grid (second order)."""

    def coefficients(m):
        sigma_t_reduced = float(
            np.asarray(m.sigma_a)[channel]
            + np.asarray(m.sigma_s)[channel] * (1 - float(np.asarray(m.g)[channel]))
        )
        return 1.0 / (3.0 * sigma_t_reduced), float(np.asarray(m.sigma_a)[channel])

    d1, a1 = coefficients(layer)
    d2, a2 = coefficients(base)
    n1, n2 = float(layer.eta), float(base.eta)
    eta = n1
    f_dr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    z_b = 2.0 * (1 + f_dr) / (1 - f_dr) * d1
    decay = np.sqrt(a2 / d2 + k * k)
    bottom = thickness + depth + 40.0 / decay
    h = (thickness + z_b) / round((thickness + z_b) / h)  # the interface on a node
    z = -z_b + h * np.arange(int(np.ceil((bottom + z_b) / h)) + 1)
    n = len(z)
    mid = 0.5 * (z[1:] + z[:-1])
    # psi = phi / n^2: flux D n^2 psi', absorption (sigma_a + D k^2) n^2 psi
    diffusion = np.where(mid < thickness, d1 * n1**2, d2 * n2**2)
    absorption = np.where(z < thickness, (a1 + d1 * k * k) * n1**2, (a2 + d2 * k * k) * n2**2)
    interface = int(round((thickness + z_b) / h))
    absorption[interface] = 0.5 * ((a1 + d1 * k * k) * n1**2 + (a2 + d2 * k * k) * n2**2)
    main = np.zeros(n)
    main[1:-1] = (diffusion[:-1] + diffusion[1:]) / h**2 + absorption[1:-1]
    main[0] = main[-1] = 1.0
    lower = np.zeros(n - 1)
    upper = np.zeros(n - 1)
    upper[1:] = -diffusion[1:] / h**2
    lower[:-1] = -diffusion[:-1] / h**2
    matrix = scipy.sparse.diags([lower, main, upper], [-1, 0, 1], format="csc")
    source = np.zeros(n)
    at = (depth + z_b) / h  # the delta shared linearly by its two nodes
    source[int(at)] = (1.0 - (at - int(at))) / h
    source[int(at) + 1] = (at - int(at)) / h
    psi = scipy.sparse.linalg.spsolve(matrix, source)
    i0 = int(round(z_b / h))
    slope = (psi[i0 + 1] - psi[i0 - 1]) / (2 * h)
    return d1 * n1**2 * slope


@pytest.mark.parametrize(
    "thickness_mm, base_eta", [(2.0, 1.3), (0.4, 1.3), (2.0, 1.45)]
)  # the source in the layer, in the base, and an index step
def test_frequency_solution_matches_a_finite_volume_solve(thickness_mm, base_eta, x64):
    layer, base = _skin("Skin1"), _skin("Skin2", base_eta)
    ks = np.array([0.0, 0.3, 1.5])
    got = np.asarray(two_layer_hat(jnp.asarray(np.tile(ks + 1e-12, (3, 1))), layer, base, thickness_mm))
    for channel in range(3):
        sigma1 = float(np.asarray(layer.sigma_t_reduced)[channel])
        tau = sigma1 * thickness_mm
        if tau > 1:  # one reduced mean free path deep, in the layer
            depth, strength = 1 / sigma1, float(np.asarray(layer.albedo_reduced)[channel])
        else:  # the rest of that optical depth into the base
            depth = thickness_mm + (1 - tau) / float(np.asarray(base.sigma_t_reduced)[channel])
            albedo1 = float(np.asarray(layer.albedo_reduced)[channel])
            albedo2 = float(np.asarray(base.albedo_reduced)[channel])
            strength = albedo2 + (albedo1 - albedo2) * tau
        for j, k in enumerate(ks):
            expected = strength * _finite_volume_exitance(k, layer, base, thickness_mm, depth, channel)
            np.testing.assert_allclose(got[channel, j], expected, rtol=2e-3)


@pytest.mark.slow
def test_gradients_match_finite_differences(x64):
    layer, base = _skin("Skin1"), _skin("Skin2")
    radii = jnp.asarray([0.05, 0.5, 2.0, 6.0])

    def base_free(sigma_a, sigma_s):
        model = TwoLayerDiffusion(thickness=0.7, layer=layer)
        m = bj.Material(sigma_a, sigma_s, 0.0, 1.3)
        return jnp.sum(model.profile(radii, m) * jnp.asarray([1.0, 2.0, 3.0])) + jnp.sum(model.total(m))

    def layer_free(sigma_a, sigma_s):
        model = TwoLayerDiffusion(thickness=0.7, base=base)
        m = bj.Material(sigma_a, sigma_s, 0.0, 1.3)
        return jnp.sum(model.profile(radii, m) * jnp.asarray([1.0, 2.0, 3.0])) + jnp.sum(model.total(m))

    assert_coefficient_gradients(base_free, base.sigma_a, base.sigma_s, rtol=1e-5)
    assert_coefficient_gradients(layer_free, layer.sigma_a, layer.sigma_s, rtol=1e-5)

    def of_thickness(d):
        return jnp.sum(TwoLayerDiffusion(thickness=d, base=base).profile(radii, layer))

    d, step = 0.7, 1e-6
    fd = (float(of_thickness(d + step)) - float(of_thickness(d - step))) / (2 * step)
    np.testing.assert_allclose(float(jax.grad(of_thickness)(d)), fd, rtol=1e-5)


def test_extremes_are_finite():
    """sigma_a = 0 in both media (everything comes back: total 1), thin layers, r = 0."""
    clear = bj.Material([0.0] * 3, [1.0, 2.0, 4.0], 0.0, 1.3)
    model = TwoLayerDiffusion(thickness=1e-3, base=clear)
    np.testing.assert_allclose(np.asarray(model.total(clear)), 1.0, rtol=1e-4)
    values = model.profile(jnp.asarray([0.0, 1e-3, 1.0, 100.0]), clear)
    assert np.all(np.isfinite(np.asarray(values)))

    def loss(sigma_a):
        m = bj.Material(sigma_a, clear.sigma_s, 0.0, 1.3)
        return jnp.sum(model.profile(jnp.asarray([0.0, 0.5, 5.0]), m)) + jnp.sum(model.total(m))

    assert np.all(np.isfinite(np.asarray(jax.grad(loss)(clear.sigma_a))))


def test_bad_arguments_are_named():
    skin = _skin("Skin1")
    with pytest.raises(ValueError, match="exactly one of layer= and base="):
        TwoLayerDiffusion(thickness=1.0)
    with pytest.raises(ValueError, match="exactly one of layer= and base="):
        TwoLayerDiffusion(thickness=1.0, layer=skin, base=skin)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="thickness must be one finite number > 0 mm"):
            TwoLayerDiffusion(thickness=bad, base=skin)
    with pytest.raises(ValueError, match="TwoLayerDiffusion.base must be a bssrdf_jax.Material"):
        TwoLayerDiffusion(thickness=1.0, base="Skin2")
    with pytest.raises(ValueError, match=r"layer.eta = 1.3 differs from the free base's eta 1.5"):
        bj.models.profiles.radial_profile(
            1.0, _skin("Skin2", 1.5), model=TwoLayerDiffusion(thickness=1.0, layer=skin)
        )


def test_renders_and_fits_the_free_layer():
    """The renderer sees only the interface: a slab renders the planar total away from its
    edges, and a fit recovers the free material from the model's own image."""
    layer, base = _skin("Skin1"), _skin("Skin2")
    prepared = bj.prepare(
        slab_scene(30.0, size=16), eta=1.3, n_samples=16384, n_single_nodes=4, progress=False
    )
    model = TwoLayerDiffusion(thickness=0.5, base=base)
    image = np.asarray(bj.render(prepared, layer, model=model))
    assert np.all(np.isfinite(image))
    init = bj.Material(np.asarray(layer.sigma_a) * 1.3, np.asarray(layer.sigma_s) / 1.3, 0.0, 1.3)
    result = fitting.fit(image, prepared, init=init, model=model)
    np.testing.assert_allclose(np.asarray(result.material.sigma_a), np.asarray(layer.sigma_a), rtol=5e-3)
    np.testing.assert_allclose(np.asarray(result.material.sigma_s), np.asarray(layer.sigma_s), rtol=5e-3)


def test_continuous_where_the_source_crosses_the_interface():
    layer, base = _skin("Skin1"), _skin("Skin2")
    mfp = 1.0 / float(np.asarray(layer.sigma_t_reduced)[1])
    below = TwoLayerDiffusion(thickness=mfp * (1 - 1e-4), base=base).total(layer)
    above = TwoLayerDiffusion(thickness=mfp * (1 + 1e-4), base=base).total(layer)
    np.testing.assert_allclose(float(below[1]), float(above[1]), rtol=1e-3)
