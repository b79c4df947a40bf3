"""Layered objects: nested regions (LayeredScene), their exact walk, path tables and fits."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import bssrdf_jax as bj
import data_synth
from bssrdf_jax.transport import walk_direct


def _sphere(radius):
    return trimesh.creation.icosphere(subdivisions=2, radius=radius)


def _camera(size=12, distance=20.0):
    return bj.Camera((0.0, 0.0, distance), (0.0, 0.0, 0.0), (0, 1, 0), 40.0, size, size)


def _two_spheres(outer, core, size=12, lights=None, thickness=1.5):
    regions = [
        bj.Region("outer", _sphere(6.0), outer),
        bj.Region("core", _sphere(6.0 - thickness), core, inside="outer"),
    ]
    return bj.LayeredScene(regions, _camera(size), lights or [bj.EnvironmentLight(1.0)])


# ---------------- scene description: bad nesting refused, before any rendering ----------------


def test_layered_scene_refuses_bad_nesting():
    m = bj.Material(0.01, 1.0, 0.0, 1.3)
    cam = _camera()
    env = [bj.EnvironmentLight(1.0)]
    with pytest.raises(ValueError, match="strictly inside"):  # the child pokes out of its parent
        shifted = _sphere(3.0)
        shifted.apply_translation((4.5, 0, 0))
        bj.LayeredScene([bj.Region("a", _sphere(6.0), m), bj.Region("b", shifted, m, inside="a")], cam, env)
    with pytest.raises(ValueError, match="overlap"):  # two siblings that intersect
        left, right = _sphere(2.0), _sphere(2.0)
        left.apply_translation((-1.0, 0, 0))
        right.apply_translation((1.0, 0, 0))
        bj.LayeredScene(
            [
                bj.Region("a", _sphere(6.0), m),
                bj.Region("b", left, m, inside="a"),
                bj.Region("c", right, m, inside="a"),
            ],
            cam,
            env,
        )
    with pytest.raises(ValueError, match="cycle"):
        bj.LayeredScene(
            [bj.Region("a", _sphere(6.0), m, inside="b"), bj.Region("b", _sphere(3.0), m, inside="a")],
            cam,
            env,
        )
    with pytest.raises(ValueError, match="names no region"):
        bj.LayeredScene([bj.Region("a", _sphere(6.0), m, inside="nope")], cam, env)
    with pytest.raises(ValueError, match="unique"):
        bj.LayeredScene(
            [bj.Region("a", _sphere(6.0), m), bj.Region("a", _sphere(3.0), m, inside="a")], cam, env
        )
    with pytest.raises(ValueError, match="open edges"):
        bj.Region("a", trimesh.Trimesh(*_open_box()), m)
    with pytest.raises(ValueError, match="needs its index"):
        bj.Region("glass", _sphere(6.0), None)
    with pytest.raises(ValueError, match="differs from its medium"):
        bj.Region("a", _sphere(6.0), m, eta=1.5)
    # a delta light cannot be reached through a smooth dielectric interface
    with pytest.raises(ValueError, match="EnvironmentLight"):
        _two_spheres(m, m, lights=[bj.DirectionalLight((0, -1, 0), 1.0)])
    with pytest.raises(ValueError, match="inside the object"):
        bj.LayeredScene(
            [bj.Region("a", _sphere(6.0), m)], bj.Camera((0, 0, 1.0), (0, 0, -1), (0, 1, 0), 40, 8, 8), env
        )


def _open_box():
    box = trimesh.creation.box(extents=(2, 2, 2))
    return box.vertices, box.faces[:-1]


# ---------------- the walk: closed forms and a second implementation ----------------


def test_white_furnace_of_nested_dielectrics():
    """No absorption anywhere, a uniform environment of radiance L: every path leaves with weight 1
    whatever its refractions, Fresnel reflections and total internal reflections (they conserve
    energy, and the eta^2 radiance factors of entering and leaving cancel), so every pixel is L
    exactly, with no variance."""
    milk = bj.Material(0.0, 1.7, 0.3, 1.33)
    scene = data_synth.scenes.glass_of_milk(size=10, milk=milk, radiance=0.7)
    values, variance = walk_direct(scene, spp=64)
    assert np.allclose(values, 0.7, rtol=0, atol=1e-12)
    assert np.all(variance < 1e-24)


def test_index_matched_layers_of_one_medium_match_the_single_mesh_walk():
    """Two nested regions of the same medium and index are one homogeneous sphere: the layered
    walk (labelled interfaces crossed straight) must match the single-mesh walker's image, within
    their Monte Carlo errors (different random numbers)."""
    m = bj.Material(0.05, 1.2, 0.0, 1.4)
    layered = _two_spheres(m, m, size=12)
    single = bj.Scene(_sphere(6.0), _camera(12), [bj.EnvironmentLight(1.0)])
    a, var_a = walk_direct(layered, spp=256, seed=1)
    b, var_b = walk_direct(single, m, spp=256, seed=2)
    assert a.shape == b.shape
    _assert_same_image(a, var_a, b, var_b)


def _assert_same_image(a, var_a, b, var_b):
    """Two estimates of one grey image (channel 0): totals within 4 combined sigma, per-pixel
    z-scores centred and of unit spread where both are well sampled (a silhouette pixel that one
    path reached has a one-sample variance, not a Gaussian error)."""
    a, b, var_a, var_b = a[:, 0], b[:, 0], var_a[:, 0], var_b[:, 0]
    assert abs(a.sum() - b.sum()) < 4 * np.sqrt(var_a.sum() + var_b.sum())
    sampled = (var_a > 0) & (var_b > 0) & (np.sqrt(var_a) < 0.2 * a) & (np.sqrt(var_b) < 0.2 * b)
    assert sampled.sum() > 50
    z = (a - b)[sampled] / np.sqrt(var_a + var_b)[sampled]
    assert abs(z.mean()) < 0.25 and 0.75 < z.std() < 1.3, (z.mean(), z.std())


def test_layered_walk_under_a_directional_light_matches_the_single_mesh_walk():
    """The same with index-matched boundaries and a directional light: next-event connections
    sum the optical depth of every region the shadow ray crosses."""
    m = bj.Material(0.05, 1.2, 0.0, 1.0)
    light = [bj.DirectionalLight((0.3, -1.0, -0.5), 1.0)]
    layered = _two_spheres(m, m, size=12, lights=light)
    single = bj.Scene(_sphere(6.0), _camera(12), light)
    a, var_a = walk_direct(layered, spp=256, seed=1)
    b, var_b = walk_direct(single, m, spp=256, seed=2)
    _assert_same_image(a, var_a, b, var_b)


# ---------------- tables: one free region, two free regions ----------------


@pytest.fixture(scope="module")
def sphere_pair():
    outer = bj.Material([0.03, 0.05, 0.1], [0.8, 0.9, 1.0], 0.0, 1.0)
    core = bj.Material(0.02, 1.2, 0.0, 1.0)
    return (
        _two_spheres(outer, core, size=10, lights=[bj.DirectionalLight((0.3, -1.0, -0.5), 1.0)]),
        outer,
        core,
    )


def test_one_region_table_interpolates_its_own_walks(sphere_pair):
    """A table of one free region (the other coloured: one table per channel) at the truth
    against the direct walk with the same random numbers (the table's alpha0, seed, spp): the
    difference is the interpolation in sigma_t alone."""
    scene, outer, core = sphere_pair
    table = bj.trace_paths(scene, region="core", spp=32, progress=False)
    assert table.n_channels == 3 and table.region == "core"
    image = np.asarray(table.render_pixels(core), np.float64)
    direct, _ = walk_direct(scene, core, spp=32, alpha0=table.alpha0, region="core")
    assert abs(image.mean() / direct.mean() - 1) < 0.01
    with pytest.raises(ValueError, match="eta"):
        table.check_material(bj.Material(0.02, 1.2, 0.0, 1.3))


def test_joint_table_matches_its_walks_and_finite_differences(sphere_pair, x64):
    """Both regions free: the joint table at the truth against a direct walk of the same paths,
    and its gradient in each region's coefficients against central finite differences."""
    scene, outer, core = sphere_pair
    table = bj.trace_joint_paths(scene, ("outer", "core"), spp=16, n_albedos=8, progress=False)
    image = np.asarray(table.render_pixels((outer, core)), np.float64)
    from bssrdf_jax.transport._path_table import _LayeredWalker

    walker = _LayeredWalker(scene, ("outer", "core"))
    direct = np.zeros_like(image)
    for c in range(3):
        ratios = (
            np.array([float(outer.albedo[c]) / table.alpha0[0]]),
            np.array([float(core.albedo[c]) / table.alpha0[1]]),
        )
        sums, *_ = walker.walk_joint(
            walker.rows,
            16,
            0,
            (float(outer.sigma_t[c]), float(core.sigma_t[c])),
            table.alpha0,
            (0.0, 0.0),
            ratios,
            10**6,
        )
        direct[:, c] = (sums[:, :, 0, 0] / 16) @ walker.colors[:, c]
    assert np.all(np.abs(image.mean(0) / direct.mean(0) - 1) < 0.01)

    def total(sigma_a_outer, sigma_s_core):
        a = bj.Material(jnp.full(3, sigma_a_outer), outer.sigma_s, 0.0, 1.0)
        b = bj.Material(core.sigma_a, jnp.full(3, sigma_s_core), 0.0, 1.0)
        return jnp.sum(table.render_pixels((a, b), check=False))

    x = (0.05, 1.2)
    grad = jax.grad(total, argnums=(0, 1))(*x)
    for k in range(2):
        h = 1e-5 * x[k]
        up = list(x)
        down = list(x)
        up[k] += h
        down[k] -= h
        fd = (float(total(*up)) - float(total(*down))) / (2 * h)
        assert abs(float(grad[k]) - fd) <= 1e-6 * max(abs(fd), 1.0), (k, float(grad[k]), fd)
    with pytest.raises(ValueError, match="region 'outer'"):
        table.check_materials((bj.Material(0.05, 100.0, 0.0, 1.0), core))
    # pooled with a re-trace (another seed): the render is the mean of the two (linear in the
    # entries), the variance a quarter of the sum, the paths the sum
    again = bj.trace_joint_paths(scene, ("outer", "core"), spp=16, n_albedos=8, seed=1, progress=False)
    pooled = bj.transport.pool_joint_tables([table, again])
    np.testing.assert_allclose(
        np.asarray(pooled.render_pixels((outer, core))),
        0.5 * (image + np.asarray(again.render_pixels((outer, core)), np.float64)),
        rtol=1e-6,  # the tables' entries are float32
    )
    np.testing.assert_allclose(
        np.asarray(pooled.pixel_variance((outer, core))),
        0.25
        * (np.asarray(table.pixel_variance((outer, core))) + np.asarray(again.pixel_variance((outer, core)))),
        rtol=1e-6,
    )
    assert pooled.stats_dict()["spp"] == 32 and pooled.stats_dict()["pooled_seeds"] == (0, 1)
    other = bj.trace_joint_paths(scene, ("outer", "core"), spp=4, n_albedos=6, progress=False)
    with pytest.raises(ValueError, match="differs from table 0"):
        bj.transport.pool_joint_tables([table, other])
    # traced in two splits (samples 0..7 and 8..15 of every pixel): pooled, they are the table
    halves = bj.trace_joint_paths(scene, ("outer", "core"), spp=16, n_albedos=8, progress=False, splits=2)
    assert [h.stats_dict()["spp"] for h in halves] == [8, 8]
    np.testing.assert_allclose(
        np.asarray(bj.transport.pool_joint_tables(halves).render_pixels((outer, core)), np.float64),
        image, rtol=0, atol=1e-5 * np.abs(image).max(),
    )  # fmt: skip


def test_layered_fits_refuse_bad_arguments_before_tracing(sphere_pair):
    import fitting

    scene, outer, core = sphere_pair
    image = np.zeros((10, 10, 3))
    with pytest.raises(ValueError, match="neither a coefficient"):
        fitting.fit(image, scene, free="skin")
    with pytest.raises(ValueError, match="at most two regions"):
        fitting.fit(image, _three_regions(), free=("a", "b", "c"))
    with pytest.raises(ValueError, match="not free"):
        fitting.fit(image, scene, free="core", init={"outer": outer})
    with pytest.raises(ValueError, match="index"):
        fitting.fit(image, scene, free="core", init={"core": bj.Material(0.02, 1.2, 0.0, 1.3)})
    with pytest.raises(ValueError, match="shape"):
        fitting.fit(np.zeros((8, 8, 3)), scene, free="core")
    with pytest.raises(ValueError, match="exact transport"):
        fitting.fit(image, scene, free="core", model="pbd")
    with pytest.raises(ValueError, match="table_error"):
        fitting.Tables(table_error=2)
    with pytest.raises(ValueError, match="noise model"):
        fitting.fit(image, scene, free="core", tables=fitting.Tables(table_error=4))


def _three_regions():
    a = bj.Region("a", _sphere(6.0), bj.Material(0.05, 0.9, 0.0, 1.0))
    b = bj.Region("b", _sphere(4.0), bj.Material(0.05, 0.9, 0.0, 1.0), inside="a")
    c = bj.Region("c", _sphere(2.0), bj.Material(0.05, 0.9, 0.0, 1.0), inside="b")
    return bj.LayeredScene([a, b, c], _camera(10), [bj.EnvironmentLight(1.0)])


@pytest.mark.slow
def test_layered_fit_recovers_the_core_with_the_outer_layer_known():
    """A core fitted behind a known outer layer, from an independent walk's image (other random
    numbers, 4x the paths of each of the table's three splits) with shot noise, on the splits pooled, by the noise-corrected
    objective: every coefficient within 4 of its standard errors, and those informative.  Grey
    layers: one table serves the three channels (a third of the walks); benchmarks measure
    coloured layers and fewer paths, where the table's noise pulls the fit further than its error
    bars say."""
    import warnings

    import fitting
    from fitting._problem import without_low_rank

    outer = bj.Material(0.05, 0.9, 0.0, 1.0)
    core = bj.Material(0.04, 1.3, 0.0, 1.0)
    scene = _two_spheres(outer, core, size=16, lights=[bj.DirectionalLight((0.3, -1.0, -0.5), 1.0)])
    target = data_synth.make_target(
        scene, None, backend="paths", noise="shot:1e5", spp=2048, seed=11, progress=False
    )
    start = bj.Material(np.asarray(core.sigma_a) * 1.3, np.asarray(core.sigma_s) / 1.3, 0.0, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fitting.fit(
            target, scene, free="core", init={"core": start},
            tables=fitting.Tables(spp=1536, table_error=3, noise_correction="always"),
        )  # fmt: skip
    assert out.rung == "layered"
    # the whole object is fitted by default (every pixel of the target's mask), the dim pixels
    # that a one-object fit's screen would drop included
    table = out.tables[0]
    rows = np.asarray(table.pixel_index)[: table.n_pixels]
    assert out.problem.select[0].shape[0] == int(target.mask.reshape(-1)[rows].sum())
    fitted = out.materials["core"]
    spread = np.sqrt(np.asarray(table.pixel_variance(fitted), np.float64))
    value = np.abs(np.asarray(table.render_pixels(fitted, check=False), np.float64))
    assert np.any(spread > fitting.TABLE_RELATIVE_STD * value), "no pixel the screen would drop"
    dtype = jnp.result_type(float)
    theta = jnp.asarray(out.params, dtype)
    # the tables' error joins as I + V V^T with V in the span of J: the covariance is exactly the
    # noise's (J^T J)^-1 plus the estimate's spread over tables (Woodbury)
    bare = without_low_rank(out.problem)
    plain = dataclasses.replace(bare, draws=None)
    jac = np.asarray(jax.jacfwd(plain.residuals)(theta), np.float64)
    plain_cov = np.linalg.inv(jac.T @ jac)
    np.testing.assert_allclose(
        out.covariance, plain_cov + out.table_error["covariance"], rtol=0.05, atol=1e-7
    )
    # fitted on the table's three splits pooled, by the noise-corrected objective; both estimates kept
    assert out.tables[0].stats_dict()["pooled_seeds"] == (0, 0, 0)
    pooled = out.table_error["pooled"]
    assert pooled["chosen"] == "corrected"
    np.testing.assert_array_equal(pooled["corrected"], out.params)
    assert pooled["uncorrected_squared_bias"] >= 0 and pooled["correction_added_variance"] >= 0
    draws = out.problem.draws[0]
    assert len(draws) == 3
    # the correction, against numpy: the weighted variance of the draws' mean, summed
    selected = np.asarray(out.problem.select[0])
    values = np.stack([np.asarray(t.render_pixels((fitted,)), np.float64)[selected] for t in draws])
    weight = np.asarray(out.problem.weight[0], np.float64)
    expected = np.sum(values.var(axis=0, ddof=1) / 3 * weight**2)
    np.testing.assert_allclose(float(bare.noise_correction(theta)), expected, rtol=1e-4)
    # the estimate is the corrected objective's stationary point
    gradient = np.asarray(
        jax.grad(lambda t: jnp.sum(bare.residuals(t) ** 2) - bare.noise_correction(t))(theta)
    )
    step = np.linalg.solve(jac.T @ jac, gradient) / 2
    assert np.max(np.abs(step) / np.sqrt(np.diag(out.covariance))) < 0.05, step
    for key in ("sigma_a", "sigma_s"):
        value, truth, error = (
            np.asarray(getattr(fitted, key)),
            np.asarray(getattr(core, key)),
            out.stderr[f"core.{key}"],
        )
        assert np.all(np.abs(value - truth) < 4 * error), (key, value, truth, error)
    assert np.all(out.stderr["core.sigma_s"] < 0.3 * np.asarray(core.sigma_s)), out.stderr
    # MCMC: centred on the estimate, as wide as the Laplace covariance (noise and tables' error;
    # measured with seed 0: sigma_s medians within 0.06 sigma, half-widths 1.00-1.05 of the
    # stderr).  With the tables' error in the likelihood instead, the median sigma_s was 2.0 for
    # an estimate of 1.41 +- 0.18.
    chain = fitting.mcmc(out, n_steps=3000, progress=False, seed=1)
    for key in ("sigma_a", "sigma_s"):
        s = chain.summary[f"core.{key}"]
        value, error = np.asarray(getattr(fitted, key)), out.stderr[f"core.{key}"]
        assert np.all(np.abs(np.asarray(s["q50"]) - value) < 0.5 * error), (key, s, value, error)
        width = (np.asarray(s["q84"]) - np.asarray(s["q16"])) / 2
        assert np.all((width > 0.7 * error) & (width < 1.4 * error)), (key, width, error)


@pytest.mark.slow
def test_layered_fit_records_its_fallback_when_the_corrected_objective_fails(monkeypatch):
    """When the noise-corrected objective fails (a jackknife refit leaving the tables, say), the
    fit reports the pooled least squares, with C / N + b b^T as the tables' error, and says so in
    ``warnings`` (what the CLI prints).  The failure is forced."""
    import fitting
    import fitting._tables

    def failing(*args, **kwargs):
        raise FloatingPointError("forced by the test")

    monkeypatch.setattr(fitting._tables, "solve_corrected", failing)
    outer = bj.Material(0.05, 0.9, 0.0, 1.0)
    core = bj.Material(0.04, 1.3, 0.0, 1.0)
    scene = _two_spheres(outer, core, size=12, lights=[bj.DirectionalLight((0.3, -1.0, -0.5), 1.0)])
    target = data_synth.make_target(
        scene, None, backend="paths", noise="shot:1e5", spp=1024, seed=12, progress=False
    )
    with pytest.warns(UserWarning, match="no minimum inside the tables"):
        out = fitting.fit(target, scene, free="core", tables=fitting.Tables(spp=768, table_error=3))
    recorded = [w for w in out.warnings if "noise-corrected objective has no minimum" in w]
    assert len(recorded) == 1 and "forced by the test" in recorded[0], out.warnings
    pooled = out.table_error["pooled"]
    assert pooled["chosen"] == "uncorrected" and "corrected" not in pooled
    np.testing.assert_array_equal(out.params, pooled["uncorrected"])
    # the least squares' error holds its bias: C / N + b b^T less b b^T is still a covariance
    b = np.asarray(out.table_error["bias"], np.float64)
    assert np.any(b != 0)
    rest = np.linalg.eigvalsh(np.asarray(out.table_error["covariance"], np.float64) - np.outer(b, b))
    assert rest.min() > -1e-6 * np.abs(rest).max(), rest
    assert out.summary()["table_error"]["pooled"]["chosen"] == "uncorrected"


@pytest.mark.slow  # ~35 s; the default tier fits a layered object through the CLI
def test_a_hidden_core_coefficient_is_a_bound_not_a_crash():
    """A core behind a shell that its blue light hardly crosses: a fit from far off runs its blue
    albedo to the table's top; it returns (no exception) with that coefficient as a bound, and
    the bound holds the truth."""
    import warnings

    import fitting

    outer = bj.Material([0.02, 0.05, 1.5], [1.0, 1.0, 1.0], 0.0, 1.0)  # blue: absorbed in the shell
    core = bj.Material([0.01, 0.03, 0.02], [1.2, 1.2, 1.2], 0.0, 1.0)
    scene = _two_spheres(outer, core, size=10, lights=[bj.DirectionalLight((0.3, -1.0, -0.5), 1.0)])
    target = data_synth.make_target(
        scene, None, backend="paths", noise="shot:2e4", spp=256, seed=13, progress=False
    )
    start = bj.Material(np.asarray(core.sigma_a) * 3, np.asarray(core.sigma_s) / 2, 0.0, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fitting.fit(
            target, scene, free="core", init={"core": start}, tables=fitting.Tables(spp=64, table_error=0)
        )  # the tables' own error is the slow tier's (test_layered_recovery...): here the bound
    blue = [out.intervals[f"core.{k}[B]"] for k in ("sigma_a", "sigma_s")]
    assert any(iv.kind != "interval" for iv in blue), [iv.describe() for iv in blue]
    for iv, key in zip(blue, ("sigma_a", "sigma_s"), strict=True):
        assert iv.contains(float(np.asarray(getattr(core, key))[2])), iv.describe()


# ---------------- data_synth: the JSON form, the Mitsuba scene ----------------


def test_layered_spec_builds_nested_regions_and_names_bad_fields(tmp_path):
    spec = {
        "regions": [
            {"name": "glass", "mesh": "sphere", "eta": 1.5},
            {"name": "milk", "mesh": "sphere", "scale": 0.8, "inside": "glass", "material": "lowfat milk"},
        ],
        "lights": ["env:2"],
    }
    scene = data_synth.scenes.layered_from_spec(spec, size=8)
    assert scene.names == ["glass", "milk"] and scene.region("milk").eta == pytest.approx(1.33, abs=1e-6)
    assert scene.region("glass").medium is None and float(scene.lights[0].radiance[0]) == 2.0
    bad = json.loads(json.dumps(spec))
    bad["regions"][1]["scale"] = 1.2  # the milk pokes through the glass
    with pytest.raises(ValueError, match="strictly inside"):
        data_synth.scenes.layered_from_spec(bad)
    bad["regions"][1] = {
        "name": "milk",
        "mesh": "sphere",
        "scale": 0.5,
        "inside": "glass",
        "material": {"sigma_a": 0.1},
    }
    with pytest.raises(ValueError, match="regions\\[1\\].material needs sigma_s"):
        data_synth.scenes.layered_from_spec(bad)
    bad["regions"][1] = {"name": "milk", "mesh": "sphere", "colour": 1}
    with pytest.raises(ValueError, match="unknown keys \\['colour'\\]"):
        data_synth.scenes.layered_from_spec(bad)


def test_mitsuba_scene_of_nested_media():
    """Each region a shape whose dielectric has the region's index inside and the enclosing
    region's outside (null where they are equal), with interior and exterior media."""
    pytest.importorskip("mitsuba")
    from data_synth._mitsuba import _layered_shapes

    scene = data_synth.scenes.glass_of_milk(size=8)
    shapes = _layered_shapes(scene, {"glass": "g.ply", "milk": "m.ply"})
    glass, milk = shapes["region0"], shapes["region1"]
    assert glass["bsdf"] == {"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0}
    assert "interior" not in glass and "exterior" not in glass
    assert milk["bsdf"]["int_ior"] == pytest.approx(1.33, abs=1e-6) and milk["bsdf"]["ext_ior"] == 1.5
    assert milk["interior"]["type"] == "homogeneous" and "exterior" not in milk
    m = bj.Material(0.02, 1.0, 0.0, 1.0)
    matched = _layered_shapes(
        _two_spheres(m, m, lights=[bj.DirectionalLight((0, -1, 0), 1.0)]), {"outer": "a", "core": "b"}
    )
    assert (
        matched["region1"]["bsdf"] == {"type": "null"}
        and matched["region1"]["exterior"]["type"] == "homogeneous"
    )
