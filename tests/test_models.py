"""The profile-model interface: a model defined here, outside the package, renders and fits.

The Gaussian profile R(r) = alpha' exp(-r^2 / (2 s^2)) / (2 pi s^2), s = width / sigma_t', has the
closed forms int_a^b R 2 pi r dr = alpha' (exp(-a^2 / 2 s^2) - exp(-b^2 / 2 s^2)) and total alpha'.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from test_render import _outside_diffuse_transmittance, slab_scene

import bssrdf_jax as bj
import fitting
from bssrdf_jax import optics


class GaussianProfile(bj.models.ProfileModel):
    """Every order in one Gaussian term: only the profile, the integrals by the defaults."""

    width: float = eqx.field(static=True, default=5.0)
    name: ClassVar[str] = "gaussian"
    separates_single: ClassVar[bool] = False

    def profile(self, r, material):
        r = jnp.asarray(r)[..., None]
        s = self.width / material.sigma_t_reduced
        return material.albedo_reduced * jnp.exp(-0.5 * (r / s) ** 2) / (2 * jnp.pi * s**2)


class ClosedFormGaussian(GaussianProfile):
    """The same profile with its closed-form annulus integral."""

    def disk(self, radius, material, inner=0.0):
        s = self.width / material.sigma_t_reduced
        radius = jnp.asarray(radius)[..., None]
        inner = jnp.asarray(inner)[..., None]
        return material.albedo_reduced * (
            jnp.exp(-0.5 * (inner / s) ** 2) - jnp.exp(-0.5 * (radius / s) ** 2)
        )


MATERIAL = bj.Material(sigma_a=(0.3, 0.6, 1.2), sigma_s=(3.0, 4.0, 5.0), g=0.3, eta=1.3)


def _closed_annuli(edges, material, width=5.0):
    s = width / np.asarray(material.sigma_t_reduced, np.float64)
    albedo = np.asarray(material.albedo_reduced, np.float64)
    e = np.asarray(edges, np.float64)[:, None]
    return albedo * (np.exp(-0.5 * (e[:-1] / s) ** 2) - np.exp(-0.5 * (e[1:] / s) ** 2))


def test_default_integrals_match_the_closed_forms():
    model = GaussianProfile()
    edges = np.concatenate([[0.0], np.geomspace(0.01, 20.0, 40)])
    np.testing.assert_allclose(
        np.asarray(model.bins(edges, MATERIAL)), _closed_annuli(edges, MATERIAL), rtol=1e-5, atol=1e-9
    )
    disk = np.asarray(model.disk(jnp.asarray([0.3, 2.0]), MATERIAL))
    expected = np.concatenate([_closed_annuli([0.0, 0.3], MATERIAL), _closed_annuli([0.0, 2.0], MATERIAL)])
    np.testing.assert_allclose(disk, expected, rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(model.total(MATERIAL)), np.asarray(MATERIAL.albedo_reduced), rtol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(bj.profiles.reflectance(MATERIAL, model)), np.asarray(MATERIAL.albedo_reduced), rtol=1e-5
    )
    with pytest.raises(ValueError, match="does not separate single"):
        bj.profiles.radial_profile(1.0, MATERIAL, model, orders="multiple")
    assert bj.models.resolve_model(model) is model
    with pytest.raises(ValueError, match="model must be one of"):
        bj.models.resolve_model("gaussian")


@pytest.fixture(scope="module")
def slab():
    return bj.prepare(slab_scene(30.0), eta=1.3, n_samples=16384, progress=False)


@pytest.mark.parametrize(
    "model", [GaussianProfile(), ClosedFormGaussian()], ids=["quadrature", "closed form"]
)
def test_user_model_renders_binned_and_exact(slab, model):
    """Away from its edges the slab renders to the planar total, alpha' E T_i cos_i T_o / (pi (1 - F_dr,out))."""
    prep = slab
    binned = np.asarray(bj.render(prep, MATERIAL, model=model))
    exact = np.asarray(bj.render(prep, MATERIAL, model=model, mode="exact", chunk=64))
    theta, eta, e_perp = 30.0, 1.3, 2.0
    cos_i = np.cos(np.radians(theta))
    origin, target = np.array([0, -12, 40.0]), np.array([0, 0, 5.0])
    cos_o = ((origin - target) / np.linalg.norm(origin - target))[2]
    t_i = 1 - float(optics.fresnel_reflectance(cos_i, eta))
    t_o = 1 - float(optics.fresnel_reflectance(cos_o, eta))
    expected = (
        t_o
        / np.pi
        / _outside_diffuse_transmittance(eta)
        * np.asarray(MATERIAL.albedo_reduced)
        * t_i
        * e_perp
        * cos_i
    )
    np.testing.assert_allclose(binned[prep.mask].mean(0), expected, rtol=0.02)
    np.testing.assert_allclose(exact[prep.mask].mean(0), expected, rtol=0.02)
    rel = np.abs(binned[prep.mask] / exact[prep.mask] - 1)  # the renderer's stated binned-vs-exact bounds
    assert np.mean(rel) < 0.005 and np.percentile(rel, 99) < 0.03


def test_user_model_fits():
    import data_synth

    scene = data_synth.scenes.cube(size=32)
    prepared = bj.prepare(scene, eta=1.3, n_samples=4096, n_single_nodes=4, progress=False)
    truth = bj.Material((0.05, 0.1, 0.3), (1.0, 1.5, 2.0), 0.0, 1.3)
    model = ClosedFormGaussian(width=1.5)
    image = np.asarray(bj.render(prepared, truth, model=model))
    init = bj.Material(np.asarray(truth.sigma_a) * 1.3, np.asarray(truth.sigma_s) / 1.3, 0.0, 1.3)
    result = fitting.fit(image, prepared, init=init, model=model)
    assert result.model is model
    np.testing.assert_allclose(np.asarray(result.material.sigma_a), np.asarray(truth.sigma_a), rtol=5e-3)
    np.testing.assert_allclose(np.asarray(result.material.sigma_s), np.asarray(truth.sigma_s), rtol=5e-3)
