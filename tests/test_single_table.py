"""Single scattering tabulated over path length (fits with g fixed) against the direct evaluation."""

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import assert_coefficient_gradients
from test_render import _small_sphere_prepared, cube_scene

import bssrdf_jax as bj


@pytest.fixture(scope="module")
def scenes():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    cam = bj.Camera(origin=(0, 0, 20), target=(0, 0, 0), up=(0, 1, 0), fov_deg=35, width=16, height=16)
    env = bj.Scene(mesh, cam, [bj.EnvironmentLight((1.0, 1.0, 1.0))])
    return {
        "cube": bj.prepare(cube_scene(48), eta=1.5, n_samples=2048, progress=False),
        "sphere": _small_sphere_prepared(),  # a directional and a point light
        "environment": bj.prepare(
            env, eta=1.3, n_samples=1024, n_single_nodes=8, n_env_directions=8, progress=False
        ),
    }


MATERIALS = {
    "marble": (bj.materials.get("marble").sigma_a, bj.materials.get("marble").sigma_s, 0.0),
    "forward": (bj.materials.get("marble").sigma_a, bj.materials.get("marble").sigma_s, 0.8),
    "huge sigma_t": (1.0, 1000.0, 0.3),
    "sigma_s -> 0": (0.001, 0.01, -0.3),
}


def _single(prep, material, table=None):
    out = bj.render_pixels(prep, material, terms=("single",), single_table=table) - prep.constant
    return np.asarray(out)[: prep.n_pixels]


@pytest.mark.parametrize("scene_name", ["cube", "sphere", "environment"])
@pytest.mark.parametrize("material_name", list(MATERIALS))
def test_table_matches_direct_segment_integrals(scenes, scene_name, material_name):
    prep = scenes[scene_name]
    sigma_a, sigma_s, g = MATERIALS[material_name]
    material = bj.Material(sigma_a, sigma_s, g, prep.eta)
    direct = _single(prep, material)
    bright = direct > 1e-2 * direct.max(0)
    errors = {}
    for n in (32, 128, 512):
        tabled = _single(prep, material, bj.tabulate_single_scattering(prep, g, n))
        total = np.max(np.abs(tabled.sum(0) / direct.sum(0) - 1))
        worst = np.max(np.abs(tabled - direct)[bright] / direct[bright])
        errors[n] = (total, worst)
    # the default of the fits (128 intervals): image totals within 3e-5 (measured worst 1.1e-5,
    # g = 0.8 under the environment), every pixel above 1% of the brightest within 3e-3 (measured
    # worst 1.4e-3, on the cube's unlit face where the light crosses the whole cube)
    assert errors[128][0] < 3e-5
    assert errors[128][1] < 3e-3
    # third order in the interval width: 4x finer intervals, the worst pixel >= 8x better or at
    # float32 rounding
    assert errors[512][1] < max(errors[128][1] / 8, 3e-6)
    assert errors[512][0] <= max(errors[32][0], 1e-6)


def test_table_gradients_match_finite_differences(x64):
    prep = _small_sphere_prepared()
    table = bj.tabulate_single_scattering(prep, 0.2, 64)
    sigma_a = np.array([0.05, 0.2, 0.6])
    sigma_s = np.array([2.0, 1.5, 1.0])

    def pixel_sum(sa, ss):
        img = bj.render(prep, bj.Material(sa, ss, g=0.2, eta=1.3), single_table=table, model="pbd")
        weights = jnp.linspace(0.5, 1.5, img.size).reshape(img.shape)
        return jnp.sum(weights * img)

    assert_coefficient_gradients(pixel_sum, sigma_a, sigma_s)


def test_table_refuses_what_it_was_not_made_for(scenes):
    prep = scenes["sphere"]
    table = bj.tabulate_single_scattering(prep, 0.2)
    with pytest.raises(ValueError, match="tabulated for g"):
        bj.render(prep, bj.Material(0.1, 1.0, 0.5, prep.eta), single_table=table)
    with pytest.raises(ValueError, match="pixel rows"):
        bj.render(scenes["cube"], bj.Material(0.1, 1.0, 0.2, 1.5), single_table=table)
    with pytest.raises(ValueError, match="n_intervals"):
        bj.tabulate_single_scattering(prep, 0.2, 1)
    with pytest.raises(ValueError, match="g must lie"):
        bj.tabulate_single_scattering(prep, 1.0)
    scene = bj.Scene(
        trimesh.creation.icosphere(subdivisions=1, radius=5.0),
        bj.Camera(origin=(0, 0, 20), target=(0, 0, 0), up=(0, 1, 0), fov_deg=35, width=8, height=8),
        [bj.DirectionalLight((0, 0, -1), (1, 1, 1))],
    )
    no_single = bj.prepare(scene, eta=1.3, n_samples=256, single=False, progress=False)
    with pytest.raises(ValueError, match="no single-scattering term"):
        bj.tabulate_single_scattering(no_single, 0.0)


@pytest.mark.parametrize(
    "model",
    [
        m if m == bj.models.DEFAULT_MODEL else pytest.param(m, marks=pytest.mark.slow)
        for m in bj.profiles.MODELS
    ],
)
def test_linear_form_reproduces_the_binned_render(scenes, model):
    prep = scenes["environment"]  # its mirror reflection is the constant term
    # (g = 0.5 at eta 1.3: a shipped half-space table; another g would tabulate one, ~80 s)
    material = bj.Material(0.02, (1.0, 1.5, 2.0), 0.5, prep.eta)
    separate = bj.profiles.separates_single(model)
    table = bj.tabulate_single_scattering(prep, 0.5) if separate else None
    terms = None if separate else ("diffusion",)
    form = bj.linear_form(prep, model, terms=terms, single_table=table)
    rendered = np.asarray(bj.render_pixels(prep, material, model=model, terms=terms, single_table=table))
    linear = np.asarray(bj.evaluate_linear(form, material))
    np.testing.assert_allclose(linear, rendered, rtol=2e-5, atol=1e-6 * rendered.max())
    assert bj.linear_weights(form, material).shape == (3, form.n_weights)
    if separate:
        with pytest.raises(ValueError, match="fixed g"):
            bj.linear_form(prep, model)
