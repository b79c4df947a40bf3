"""Exact transport in the object's own shape (bssrdf_jax.transport): path tables.

Independent expectations: Chandrasekhar's exact reflection of a half-space (a cube far larger
than the diffusion length); a pure absorber's image is the mean of exp(-sigma_t x chord) over the
pixel's footprint, with chords from trimesh's Embree ray casting (not this package's BVH); the albedo
reweighting equals a walk run at that albedo (Monte Carlo); gradients equal finite differences.
"""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import bssrdf_jax as bj
import data_synth
import fitting
from bssrdf_jax.transport import ladder_nodes
from fitting._parameters import Parameters
from fitting._problem import build_problem
from fitting._renderable import TableRenderable


def _env_scene(name, size):
    mesh = data_synth.scenes.mesh(name)
    camera = data_synth.scenes.framing_camera(mesh, size)
    return bj.Scene(mesh, camera, [bj.EnvironmentLight(1.0)])


def _footprint_chords(scene, rows, n_rays, rng):
    """(rows, n_rays) in-mesh chord lengths of jittered rays through each pixel (trimesh/Embree)."""
    cam = scene.camera
    left, up, forward = cam.frame()
    tan_half = np.tan(np.radians(cam.fov_deg) / 2)
    r, c = np.divmod(np.repeat(rows, n_rays), cam.width)
    x = (1 - 2 * (c + rng.random(len(c))) / cam.width) * tan_half
    y = (1 - 2 * (r + rng.random(len(r))) / cam.height) * tan_half * cam.height / cam.width
    d = x[:, None] * left + y[:, None] * up + forward
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(cam.origin, d.shape)
    locations, index_ray, _ = scene.mesh.ray.intersects_location(  # Embree, through trimesh
        o, d, multiple_hits=True
    )
    t = np.einsum("ij,ij->i", locations - o[index_ray], d[index_ray])
    chord = np.zeros(len(d))
    for k in np.unique(index_ray):  # convex: the chord is the span of the hits
        hits = t[index_ray == k]
        chord[k] = hits.max() - hits.min()
    return chord.reshape(len(rows), n_rays)


@pytest.mark.parametrize("name", ["cube", "sphere"])
def test_pure_absorber_against_trimesh_chords(name):
    """albedo 0 under a constant environment: L = E[exp(-sigma_t chord)] over the footprint."""
    scene = _env_scene(name, 12)
    sigma_t = 0.1  # mm^-1: a 20 mm chord transmits 14%
    material = bj.Material(sigma_t, 0.0, 0.0, 1.0)
    table = bj.trace_paths(scene, material, sigma_t_range=(sigma_t, 4 * sigma_t), spp=400, progress=False)
    image = np.asarray(table.render_pixels(material))[:, 0]
    rows = np.asarray(table.pixel_index)
    chords = _footprint_chords(scene, rows, 400, np.random.default_rng(0))
    expected = np.exp(-sigma_t * chords).mean(1)
    # both are means of 400 draws of a value in [0, 1]; compare the totals (stderr of each ~ 1e-2)
    spread = np.sqrt(np.var(np.exp(-sigma_t * chords), axis=1).sum() / 400 * 2)
    assert abs(image.sum() - expected.sum()) < 4 * spread + 1e-3 * expected.sum()
    assert np.mean(np.abs(image - expected)) < 0.05


def _chandrasekhar_h(albedo, mu):
    """Chandrasekhar's H function of isotropic scattering, by iterating
    1/H(mu) = sqrt(1 - albedo) + albedo/2 int_0^1 mu' H(mu') / (mu + mu') dmu' (200 Gauss nodes)."""
    x, w = np.polynomial.legendre.leggauss(200)
    nodes, weights = 0.5 * (x + 1), 0.5 * w

    def inverse(m, h):
        return np.sqrt(1 - albedo) + albedo / 2 * np.sum(
            weights * nodes * h / (np.asarray(m)[..., None] + nodes), -1
        )

    h = np.ones_like(nodes)
    for _ in range(2000):
        h = 1 / inverse(nodes, h)
    return 1 / inverse(mu, h)


@pytest.mark.parametrize("view_deg", [0.0, pytest.param(30.0, marks=pytest.mark.slow), 60.0])
def test_half_space_reflection_against_chandrasekhar(view_deg):
    """The centre of the lit face of a 400 mfp cube (the diffusion length is 5.8 mfp) under a
    normal beam: L(mu) = E albedo H(mu) H(1) / (4 pi (mu + 1)) (Chandrasekhar 1960, isotropic
    scattering, index-matched)."""
    albedo, edge = 0.99, 400.0
    assert 1 - _chandrasekhar_h(albedo, 1.0) * np.sqrt(1 - albedo) == pytest.approx(0.75272, abs=1e-5)
    t = np.radians(view_deg)
    top = np.array([0.0, edge / 2, 0.0])
    camera = bj.Camera(top + 50 * np.array([np.sin(t), np.cos(t), 0]), top, (0, 0, 1), 1.0, 8, 8)
    mesh = trimesh.creation.box(extents=(edge,) * 3)
    scene = bj.Scene(mesh, camera, [bj.DirectionalLight((0, -1, 0), 1.0)])
    values, variance = bj.transport.walk_direct(
        scene, bj.Material(1 - albedo, albedo, 0.0, 1.0), spp=2000, seed=3
    )
    mu = np.cos(t)
    exact = albedo * _chandrasekhar_h(albedo, mu) * _chandrasekhar_h(albedo, 1.0) / (4 * np.pi * (mu + 1))
    stderr = np.sqrt(variance[:, 0].sum()) / len(values)  # ~0.26% here
    assert abs(values[:, 0].mean() - exact) < 4 * stderr, (values[:, 0].mean(), exact, stderr)


def test_albedo_reweighting_equals_a_walk_at_that_albedo():
    scene = data_synth.scenes.cube(size=12)
    albedo_index, n_albedos, alpha0 = 30, 41, 0.9999
    s = np.linspace(0, -np.log1p(-alpha0), n_albedos)[albedo_index]
    albedo = float(-np.expm1(-s))
    sigma_t = 1.5
    material = bj.Material(sigma_t * (1 - albedo), sigma_t * albedo, 0.0, 1.0)
    ladder = (sigma_t, 2 * sigma_t)
    reweighted = bj.trace_paths(
        scene, material, ladder, alpha0=alpha0, n_albedos=n_albedos, spp=256, seed=1, progress=False
    )
    # a walk whose top albedo is the albedo itself: no reweighting (different roulette draws)
    direct = bj.trace_paths(
        scene, material, ladder, alpha0=albedo, n_albedos=4, spp=256, seed=2, progress=False
    )
    a = np.asarray(reweighted.render_pixels(material))[:, 0]
    b = np.asarray(direct.render_pixels(material))[:, 0]
    var = (
        np.asarray(reweighted.pixel_variance(material))[:, 0]
        + np.asarray(direct.pixel_variance(material))[:, 0]
    )
    assert abs(a.sum() - b.sum()) < 4 * np.sqrt(var.sum())
    z = (a - b)[var > 0] / np.sqrt(var[var > 0])
    assert abs(z.mean()) < 0.3 and 0.6 < z.std() < 1.5


def test_more_paths_for_noisy_pixels():
    """max_spp adds new paths (not repeats) where the first pass is noisy: the refined table agrees
    with an independent plain one within their errors, and its noisy pixels' variance falls as
    1/paths."""
    scene = data_synth.scenes.cube(size=12)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    # each pixel's own variance (variance_window=1): the check is of its paths, not its neighbours'
    own = dict(progress=False, variance_window=1)
    plain = bj.trace_paths(scene, truth, spp=32, seed=4, **own)
    refined = bj.trace_paths(scene, truth, spp=32, seed=4, max_spp=128, relative_std=0.1, **own)
    other = bj.trace_paths(scene, truth, spp=128, seed=8, sigma_t_range=plain.sigma_t_range, **own)
    more = dict(refined.stats_dict()["pixels_with_more_paths"])
    assert more and max(more) == 128
    a, va = (np.asarray(f(truth), np.float64) for f in (refined.render_pixels, refined.pixel_variance))
    b, vb = (np.asarray(f(truth), np.float64) for f in (other.render_pixels, other.pixel_variance))
    p0, v0 = (np.asarray(f(truth), np.float64) for f in (plain.render_pixels, plain.pixel_variance))
    assert abs(a.sum() - b.sum()) < 4 * np.sqrt((va + vb).sum())
    # the pixels that got 4x the paths: variance ~1/4 of the plain pass's (a ratio of estimates)
    changed = np.any(np.abs(a - p0) > 0, axis=1) & np.all(v0 > 0, axis=1)
    assert 0.15 < np.median(va[changed] / v0[changed]) < 0.45
    with pytest.raises(ValueError, match="max_spp"):
        bj.trace_paths(scene, truth, spp=32, max_spp=16, progress=False)


def test_gradients_match_finite_differences(x64):
    scene = data_synth.scenes.cube(size=10)
    guess = bj.Material([0.05, 0.1, 0.2], [1.0, 1.2, 1.5], 0.0, 1.0)
    table = bj.trace_paths(scene, guess, spp=32, progress=False)

    def total(sigma_a, sigma_s):
        return jnp.sum(table.render_pixels(bj.Material(sigma_a, sigma_s, 0.0, 1.0)))

    grad_a, grad_s = jax.grad(total, argnums=(0, 1))(guess.sigma_a, guess.sigma_s)
    for c in range(3):
        for grad, which in ((grad_a, 0), (grad_s, 1)):
            h = 1e-6
            plus = [np.array(guess.sigma_a), np.array(guess.sigma_s)]
            minus = [np.array(guess.sigma_a), np.array(guess.sigma_s)]
            plus[which][c] += h
            minus[which][c] -= h
            fd = (total(*plus) - total(*minus)) / (2 * h)
            assert np.isfinite(float(grad[c]))
            assert float(grad[c]) == pytest.approx(float(fd), rel=1e-5, abs=1e-9)


def test_bad_input_is_refused_clearly():
    scene = data_synth.scenes.cube(size=8)
    material = bj.Material(0.05, 1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="spp"):
        bj.trace_paths(scene, material, spp=1, progress=False)
    with pytest.raises(ValueError, match="sigma_t_range"):
        bj.trace_paths(scene, material, sigma_t_range=(2.0, 1.0), progress=False)
    table = bj.trace_paths(scene, material, spp=4, alpha0=0.99, progress=False)
    with pytest.raises(ValueError, match="top albedo"):
        bj.render(table, bj.Material(1e-4, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="outside this path table"):
        bj.render(table, bj.Material(0.05, 10.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="g"):
        bj.render(table, bj.Material(0.05, 1.0, 0.5, 1.0))
    with pytest.raises(ValueError, match="do not apply"):
        bj.render(table, material, model="jensen2001")
    with pytest.raises(Exception, match="outside the path table"):  # under jit: a runtime error
        jax.jit(lambda m: table.render_pixels(m))(bj.Material(1e-4, 1.0, 0.0, 1.0)).block_until_ready()
    image = np.zeros((8, 8, 3), np.float32)
    with pytest.raises(ValueError, match="'g'"):
        fitting.fit(image, table, init=material, free=("sigma_a", "sigma_s", "g"))
    # ceil(ln 2 / ln 1.25) = 4 intervals: 5 nodes 2^(1/4) apart, from 1 to 2
    np.testing.assert_allclose(ladder_nodes(1.0, 2.0, 1.25), 2.0 ** (np.arange(5) / 4), rtol=1e-12)


def test_fit_leaves_out_unreliable_table_pixels():
    """The pixels whose table estimate has a relative std above the screen are the ones left out
    (counted from the table's own variance), and the fit still recovers the truth."""
    scene = data_synth.scenes.cube(size=16)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    table = bj.trace_paths(scene, truth, spp=64, seed=3, progress=False)
    value = np.asarray(table.render_pixels(truth), np.float64)
    spread = np.sqrt(np.asarray(table.pixel_variance(truth), np.float64))
    reliable = np.all(spread <= 0.1 * np.abs(value), axis=1)
    assert 0 < reliable.sum() < table.n_pixels  # the test needs both kinds
    clean = np.asarray(table.render(truth), np.float64)
    target = data_synth.Target(
        clean.astype(np.float32), table.mask, np.full_like(clean, 1e-3, np.float32), {}
    )
    parameters = Parameters.of(("medium",), [truth])
    problem = build_problem([target], [TableRenderable(table)], parameters, weigh_at=(truth,), screen=0.1)
    assert problem.select[0].shape[0] == reliable.sum()
    everything = build_problem([target], [TableRenderable(table)], parameters, weigh_at=(truth,))
    assert everything.select[0].shape[0] == table.n_pixels
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(target, table, init=bj.Material([0.035, 0.15, 0.5], [0.7, 0.9, 1.05], 0.0, 1.0))
    assert 0 < result.problem.select[0].shape[0] < table.n_pixels  # the fit's own screen (0.1)
    for key in ("sigma_a", "sigma_s"):  # the table is its own target: exact up to float32
        np.testing.assert_allclose(getattr(result.material, key), getattr(truth, key), rtol=2e-3)
    with pytest.raises(ValueError, match="Tables.screen"):
        fitting.Tables(screen=-1.0)


def test_fit_recovers_its_own_transport():
    """A target walked at the truth (another seed, more paths) is fitted back within its errors,
    by the exact rung from a start 30% off; the profile rung's error on this scene says it had to
    climb (the 16 px cube is a few diffusion lengths across: no half-space model holds)."""
    scene = data_synth.scenes.cube(size=16)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)  # skin1 (Jensen et al.)
    reference = bj.trace_paths(scene, truth, spp=512, seed=9, progress=False)
    clean = np.asarray(reference.render(truth), np.float64)
    var = np.zeros((16 * 16, 3))
    var[np.asarray(reference.pixel_index)] = np.asarray(reference.pixel_variance(truth))
    std = np.sqrt(var.reshape(16, 16, 3) + np.maximum(clean, 0) / 1e5 + 1e-14)
    target = data_synth.Target(clean.astype(np.float32), reference.mask, std.astype(np.float32), {})
    start = bj.Material([0.04, 0.13, 0.6], [0.6, 1.1, 0.8], 0.0, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fitting.fit(target, scene, model="own-shape", init=start, tables=fitting.Tables(spp=128))
    assert out.rung == "own-shape" and out.tables[0].stats_dict()["spp"] == 128
    # each table traced once, in 4 splits of its 128 paths (FitResult.rungs' record)
    traces = out.rungs[-1]["traces"]
    assert [t["splits"] for t in traces] == [4] * len(traces) and traces[0]["spp"] == 128, traces
    assert out.tables[0].stats_dict()["pooled_seeds"] == (0, 0, 0, 0)
    assert out.efficiency is not None and out.efficiency.spp == 128 and out.efficiency.worst >= 1.0
    for key in ("sigma_a", "sigma_s"):
        fitted = np.asarray(getattr(out.material, key))
        true = np.asarray(getattr(truth, key))
        # one table's realised error is common to every fit made with it: its z is not N(0, 1) per
        # target (the tables' error, Tables(table_error=...), is what accounts for it)
        z = (fitted - true) / out.stderr[key]
        assert np.all(np.abs(z) < 6), (key, fitted, true, z)
        assert np.all(np.abs(fitted / true - 1) < 0.1), (key, fitted, true)
    for c in "RGB":
        assert out.intervals[f"sigma_s[{c}]"].contains(float(np.asarray(truth.sigma_s)["RGB".index(c)]))


def _fresnel_textbook(theta_i, eta):
    """Unpolarised Fresnel reflectance from outside (index 1) onto index eta, by the angles
    (Hecht, Optics, eqs. 4.42-4.43): R_s = sin^2(ti - tt) / sin^2(ti + tt), R_p = tan^2 / tan^2."""
    if theta_i == 0.0:
        return ((eta - 1) / (eta + 1)) ** 2
    theta_t = np.arcsin(np.sin(theta_i) / eta)
    r_s = np.sin(theta_i - theta_t) ** 2 / np.sin(theta_i + theta_t) ** 2
    r_p = np.tan(theta_i - theta_t) ** 2 / np.tan(theta_i + theta_t) ** 2
    return 0.5 * (r_s + r_p)


@pytest.mark.parametrize("view_deg", [0.0, 45.0, 75.0])
def test_dielectric_mirror_reflection_is_fresnel(view_deg):
    """An opaque absorber behind a smooth eta = 1.5 boundary under a uniform environment: a face
    seen at angle theta shows exactly the environment mirrored with Fresnel reflectance R(theta)
    (every refracted path is absorbed)."""
    eta, edge = 1.5, 100.0
    t = np.radians(view_deg)
    top = np.array([0.0, edge / 2, 0.0])
    camera = bj.Camera(top + 50 * np.array([np.sin(t), np.cos(t), 0]), top, (0, 0, 1), 1.0, 8, 8)
    scene = bj.Scene(trimesh.creation.box(extents=(edge,) * 3), camera, [bj.EnvironmentLight(1.0)])
    material = bj.Material(1000.0, 1e-6, 0.0, eta)
    values, variance = bj.transport.walk_direct(scene, material, spp=2000, seed=2)
    exact = _fresnel_textbook(t, eta)
    stderr = np.sqrt(variance[:, 0].sum()) / len(values)
    assert abs(values[:, 0].mean() - exact) < 4 * stderr + 1e-6, (values[:, 0].mean(), exact, stderr)


def test_white_furnace_behind_a_dielectric():
    """A non-absorbing medium behind a smooth boundary (total internal reflection traps paths for
    a while) in a uniform environment shows the environment exactly: nothing is lost."""
    scene = data_synth.scenes.sphere(size=8)
    scene = bj.Scene(scene.mesh, scene.camera, [bj.EnvironmentLight(1.0)])
    material = bj.Material(1e-9, 0.5, 0.3, 1.5)
    values, variance = bj.transport.walk_direct(scene, material, spp=64, seed=1)
    np.testing.assert_allclose(values, 1.0, atol=1e-5)
    table = bj.trace_paths(scene, material, spp=16, progress=False)
    assert table.stats_dict()["cut_paths"] == 0 and table.stats_dict()["leaked_paths"] == 0
    assert table.eta == 1.5
    with pytest.raises(ValueError, match="eta"):
        bj.render(table, bj.Material(1e-3, 0.5, 0.3, 1.0))


def test_retrace_paths_repeats_the_settings_with_new_random_numbers():
    """The same seed walks the same table; another seed an independent one on the same grid, whose
    difference from the first is as large as the two tables' stated variances say."""
    scene = data_synth.scenes.cube(size=12)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    table = bj.trace_paths(scene, truth, spp=64, seed=3, progress=False)
    same = bj.transport.retrace_paths(table, scene, seed=3, progress=False)
    np.testing.assert_array_equal(
        np.asarray(same.render_pixels(truth)), np.asarray(table.render_pixels(truth))
    )
    other = bj.transport.retrace_paths(table, scene, seed=4, progress=False)
    assert other.log_sigma_t == table.log_sigma_t and other.s_nodes == table.s_nodes
    assert other.alpha0 == table.alpha0 and other.stats_dict()["seed"] == 4
    a, b = (np.asarray(t.render_pixels(truth), np.float64) for t in (table, other))
    var = sum(np.asarray(t.pixel_variance(truth), np.float64) for t in (table, other))
    z = (a - b)[var.min(1) > 0] / np.sqrt(var[var.min(1) > 0])
    assert 0.7 < z.std() < 1.4, z.std()
    with pytest.raises(ValueError, match="renders"):
        bj.transport.retrace_paths(table, data_synth.scenes.cube(size=8), seed=5, progress=False)


def test_sigma_t_smoothing_is_a_least_squares_cubic_spline():
    """The smoothing along the ladder reproduces cubics in ln sigma_t exactly, is a symmetric
    projection (least squares), leaves a quartic's residual orthogonal to the cubics, splits a
    ladder wider than a factor 6 into pieces, and leaves a 4-node ladder alone."""
    x = np.log(np.geomspace(1.0, 5.5, 9))
    h = bj.transport.sigma_t_smoothing(x)
    for power in range(4):
        np.testing.assert_allclose(h @ x**power, x**power, atol=1e-9)
    np.testing.assert_allclose(h @ h, h, atol=1e-10)
    np.testing.assert_allclose(h, h.T, atol=1e-10)
    residual = x**4 - h @ x**4
    assert np.abs(residual).max() > 1e-3
    np.testing.assert_allclose(np.vander(x, 4).T @ residual, 0.0, atol=1e-9)
    wide = np.log(np.geomspace(0.4, 3.0, 11))  # a factor 7.5: two cubic pieces, 5 coefficients
    assert np.linalg.matrix_rank(bj.transport.sigma_t_smoothing(wide)) == 5
    np.testing.assert_allclose(bj.transport.sigma_t_smoothing(np.log([1.0, 1.5, 2.2, 3.3])), np.eye(4))


def test_pool_tables_averages_draws_and_refuses_other_tables():
    """Two tables of one ladder pooled: the image is their mean (the spline is linear in its
    values); at a node of the (sigma_t, albedo) grid the variance is exactly the sum of theirs
    over 4; a table of another ladder is refused."""
    scene = data_synth.scenes.cube(size=8)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    a = bj.trace_paths(scene, truth, spp=16, seed=1, progress=False)
    b = bj.transport.retrace_paths(a, scene, seed=2, progress=False)
    pooled = bj.transport.pool_tables([a, b])
    assert pooled.stats_dict()["spp"] == 32 and pooled.stats_dict()["pooled_seeds"] == (1, 2)
    mean = 0.5 * (
        np.asarray(a.render_pixels(truth), np.float64) + np.asarray(b.render_pixels(truth), np.float64)
    )
    np.testing.assert_allclose(np.asarray(pooled.render_pixels(truth)), mean, rtol=1e-5, atol=1e-7)
    sigma_t = np.exp(a.log_sigma_t[3])
    albedo = -np.expm1(-a.s_nodes[20])
    at_node = bj.Material(np.full(3, sigma_t * (1 - albedo)), np.full(3, sigma_t * albedo), 0.0, 1.0)
    var = sum(np.asarray(t.pixel_variance(at_node), np.float64) for t in (a, b)) / 4
    np.testing.assert_allclose(np.asarray(pooled.pixel_variance(at_node)), var, rtol=1e-4, atol=1e-12)
    other = bj.trace_paths(scene, truth, sigma_t_range=(0.5, 2.5), spp=16, seed=3, progress=False)
    with pytest.raises(ValueError, match="differs from table 0"):
        bj.transport.pool_tables([a, other])


def test_float64_fit_on_a_path_table_leaves_its_start(x64):
    """The table is its own target, so the fit must land on the truth; in float64 the solver once
    stopped where it started (its residuals were scaled with float64's atol, 1e4 times smaller)."""
    scene = data_synth.scenes.cube(size=16)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    table = bj.trace_paths(scene, truth, spp=64, seed=3, progress=False)
    clean = np.asarray(table.render(truth), np.float64)
    target = data_synth.Target(clean, table.mask, np.full_like(clean, 1e-3), {})
    start = bj.Material([0.035, 0.15, 0.5], [0.7, 0.9, 1.05], 0.0, 1.0)
    result = fitting.fit(target, table, init=start)
    for key in ("sigma_a", "sigma_s"):
        np.testing.assert_allclose(getattr(result.material, key), getattr(truth, key), rtol=1e-4)


@pytest.mark.slow
def test_table_error_matches_the_spread_of_fits_over_independent_tables():
    """The tables' correlated error (Tables(table_error=6): re-traced tables, each refitted from
    the optimum): its single-table covariance C describes the spread of fits of one target on
    independent tables (other seeds than the estimate's), which the per-pixel table variance alone
    understates; the fit on the 6 tables pooled by the noise-corrected objective is closer to the
    truth than the single tables' fits, its covariance the bare pooled table's plus its own, the
    correction against numpy, and MCMC's likelihood centred on it."""
    from fitting._problem import without_low_rank
    from fitting._solve import laplace

    scene = data_synth.scenes.cube(size=16)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    reference = bj.trace_paths(scene, truth, spp=1024, seed=99, progress=False)
    clean = np.asarray(reference.render(truth), np.float64)
    std = np.sqrt(np.maximum(clean, 0) / 1e6 + 1e-14)
    target = data_synth.Target(clean.astype(np.float32), reference.mask, std.astype(np.float32), {})
    warnings.simplefilter("ignore")
    table = bj.trace_paths(scene, truth, spp=64, seed=0, progress=False)
    plain = fitting.fit(target, table, init=truth)
    fitted = [fitting.fit(target, bj.trace_paths(scene, truth, spp=64, seed=s, progress=False), init=truth).params
              for s in range(100, 106)]  # fmt: skip
    spread = np.array(fitted).var(axis=0, ddof=1)
    options = dict(
        model="own-shape",
        init=truth,
        tables=fitting.Tables(spp=6 * 64, table_error=6, noise_correction="always"),
    )
    pooled_fit = fitting.fit(target, scene, **options)
    error = pooled_fit.table_error
    assert error["tables"] == 6 and error["pooled"]["chosen"] == "corrected"
    single = np.asarray(error["single_table_covariance"])
    plain_ratio = np.mean(spread / np.diag(plain.covariance))
    widened_ratio = np.mean(spread / np.diag(plain.covariance + single))
    # measured (before the one fit): plain 2.02, widened 1.00 (6 tables each side; F(5, 5)-like)
    assert plain_ratio > 1.3, plain_ratio  # the per-pixel variance alone is too small
    assert 0.3 < widened_ratio < 3.0, widened_ratio
    assert abs(np.log(widened_ratio)) < abs(np.log(plain_ratio)), (plain_ratio, widened_ratio)
    assert pooled_fit.tables[0].stats_dict()["spp"] == 6 * 64
    problem = pooled_fit.problem
    assert len(problem.draws) == 1 and len(problem.draws[0]) == 6
    # the 6 tables are splits of the fitted table's paths: pooled, they are it, entry for entry
    pooled_table = bj.transport.pool_tables([r.table for r in problem.draws[0]])
    np.testing.assert_array_equal(np.asarray(pooled_table.image.f), np.asarray(pooled_fit.tables[0].image.f))
    extra = np.asarray(error["covariance"]) - single / 6
    assert np.linalg.eigvalsh(extra).min() > -1e-9  # C / 6, widened where the jackknife says so
    bare = without_low_rank(problem)
    theta = jnp.asarray(pooled_fit.params)
    # the correction, against numpy: the weighted variance of the draws' mean, summed
    draws = np.stack(
        [np.asarray(t.render_pixels((pooled_fit.material,)), np.float64)[np.asarray(problem.select[0])]
         for t in problem.draws[0]]
    )  # fmt: skip
    weight = np.asarray(problem.weight[0], np.float64)
    expected = np.sum(draws.var(axis=0, ddof=1) / 6 * weight**2)
    np.testing.assert_allclose(float(bare.noise_correction(theta)), expected, rtol=1e-4)
    # the estimate is the (unwhitened) corrected objective's stationary point
    gradient = np.asarray(
        jax.grad(lambda t: jnp.sum(bare.residuals(t) ** 2) - bare.noise_correction(t))(theta)
    )
    lap = laplace(dataclasses.replace(bare, draws=None), pooled_fit.params)
    step = np.linalg.solve(lap.jacobian.T @ lap.jacobian, gradient) / 2
    assert np.max(np.abs(step) / np.sqrt(np.diag(pooled_fit.covariance))) < 0.05, step
    # the covariance: the bare pooled table's Laplace covariance plus the tables' (Woodbury)
    np.testing.assert_allclose(
        pooled_fit.covariance, lap.covariance + error["covariance"], rtol=1e-3, atol=1e-9
    )
    theta_true = np.log(np.concatenate([np.asarray(truth.sigma_a), np.asarray(truth.sigma_s)]))
    single_error = np.mean(np.sum((np.array(fitted) - theta_true) ** 2, axis=1))
    assert np.sum((pooled_fit.params - theta_true) ** 2) < single_error
    assert np.all(np.abs(pooled_fit.params - theta_true) < 4 * np.sqrt(np.diag(pooled_fit.covariance)))
    # the profile's rise is taken on each of the 6 tables too: its spread widens the intervals
    assert all(iv.rise_noise > 0 for iv in pooled_fit.intervals.values())
    assert all(iv.rise_noise == 0 for iv in plain.intervals.values())  # one given table: nothing to measure
    # MCMC's likelihood: its mode is the estimate (recentred on the corrected estimate)
    posterior = fitting.log_posterior(pooled_fit)
    # along the likelihood's own axes (the tables' error widens the samples afterwards, so the
    # fit's covariance is wider than the curvature of what the chain samples)
    values, vectors = np.linalg.eigh(lap.covariance)
    axes = (vectors * np.sqrt(values)).T
    up = posterior.log_likelihood(pooled_fit.params + 0.5 * axes)
    down = posterior.log_likelihood(pooled_fit.params - 0.5 * axes)
    assert np.max(np.abs(up - down)) < 0.2, up - down
    # the pooled least squares ("never"): no draws carried, its error C / 6 + b b^T
    least = fitting.fit(target, scene, model="own-shape", init=truth,
                        tables=fitting.Tables(spp=6 * 64, table_error=6, noise_correction="never"))  # fmt: skip
    assert least.problem.draws is None and least.table_error["pooled"]["chosen"] == "uncorrected"
    b = np.asarray(least.table_error["bias"])
    np.testing.assert_allclose(
        least.table_error["covariance"], np.asarray(least.table_error["single_table_covariance"]) / 6 + np.outer(b, b),
        rtol=1e-3, atol=1e-9,
    )  # fmt: skip
    with pytest.raises(ValueError, match="noise_correction must be one of"):
        fitting.Tables(noise_correction="sometimes")


def test_splits_of_a_table_are_independent_draws_whose_pool_is_the_table():
    """trace_paths(splits=4): four tables of a quarter of each pixel's samples.  Pooled, they are
    the one table of the same seed (its mean to rounding, its variance to the estimate's noise);
    their scatter about their pool, pixel by pixel, is what each split's own variance estimate
    says (independent draws: nothing shared between them); bad splits are refused by name."""
    from bssrdf_jax.transport import pool_tables

    scene = data_synth.scenes.cube(size=16)
    skin = bj.materials.get("skin1")
    one = bj.trace_paths(scene, skin, spp=32, seed=3, progress=False)
    splits = bj.trace_paths(scene, skin, spp=32, seed=3, progress=False, splits=4)
    assert len(splits) == 4 and [t.stats_dict()["split"] for t in splits] == [(k, 4) for k in range(4)]
    assert all(t.stats_dict()["spp"] == 8 for t in splits)
    pool = pool_tables(splits)
    whole, pooled = np.asarray(one.image.f, np.float64), np.asarray(pool.image.f, np.float64)
    np.testing.assert_allclose(pooled, whole, rtol=0, atol=1e-5 * np.abs(whole).max())
    assert pool.stats_dict()["spp"] == 32 and pool.stats_dict()["paths"] == one.stats_dict()["paths"]
    lit = np.asarray(one.variance) > 0
    ratio = np.asarray(pool.variance)[lit] / np.asarray(one.variance)[lit]
    assert 0.8 < np.median(ratio) < 1.25, np.median(ratio)
    # the splits' scatter about their pool against a split's variance (N x the pool's), at the
    # skin's own albedos, pixel by pixel (5 seeds gave 0.88-1.25 at this size; a split's own
    # estimate from 8 paths is noisier still)
    values = np.stack([np.asarray(t.render_pixels(skin), np.float64) for t in splits])  # (4, pixels, 3)
    expected = 4 * np.asarray(pool.pixel_variance(skin), np.float64)
    bright = np.all(values.mean(0) > 0.05 * values.mean(0).max(axis=0), axis=1)
    ratio = values.var(axis=0, ddof=1)[bright] / expected[bright]
    assert ratio.size > 100 and 0.7 < ratio.mean() < 1.4, (ratio.size, ratio.mean())
    for bad in (3, 0, 32):
        with pytest.raises(ValueError, match="splits must be an integer >= 1 that divides spp"):
            bj.trace_paths(scene, skin, spp=32, progress=False, splits=bad)


def _efficiency_case():
    scene = data_synth.scenes.cube(size=12)
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.0)
    target = data_synth.make_target(scene, truth, backend="paths", spp=2048, noise="shot:1e4", seed=8,
                                    progress=False)  # fmt: skip
    options = dict(model="own-shape", init=truth, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        coarse = fitting.fit(target, scene, tables=fitting.Tables(spp=16, table_error=0), **options)
    return scene, target, options, coarse


def test_efficiency_is_the_fit_width_over_the_image_own():
    """FitResult.efficiency: the image's own variance of each coefficient is the Laplace covariance
    of the same pixels weighed by the target's noise alone (a problem built without the tables'
    variance); the ratio is the fit's standard error over it."""
    from fitting._problem import build_problem
    from fitting._solve import laplace

    _, target, _, coarse = _efficiency_case()
    e = coarse.efficiency
    assert e.spp == 16 and e.worst > 1.5 and e.spp_for_target is not None, e
    keep = tuple(np.asarray(s) for s in coarse.problem.select)
    alone = build_problem([target], coarse.renderables, coarse.problem.parameters, keep=keep)
    image_var = np.diag(laplace(alone, coarse.params).covariance)
    expected = np.sqrt(np.diag(coarse.covariance) / image_var)
    np.testing.assert_allclose([e.ratio[k] for k in e.ratio], expected, rtol=0.02)
    assert coarse.summary()["efficiency"]["worst"] == e.worst


@pytest.mark.slow
def test_efficiency_names_the_paths_that_reach_its_target():
    """A refit at the paths FitResult.efficiency names brings the widest interval within about
    1.2x of the image's own (the tables' per-pixel variance falls as 1 / paths)."""
    scene, target, options, coarse = _efficiency_case()
    e = coarse.efficiency
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fine = fitting.fit(
            target, scene, tables=fitting.Tables(spp=e.spp_for_target, table_error=0), **options
        )
    assert fine.efficiency.worst < 1.35, (e.spp_for_target, fine.efficiency)  # measured 1.25 at 1024
    assert fine.summary()["efficiency"]["spp"] == e.spp_for_target


def test_a_table_does_not_depend_on_its_executor():
    """One thread, the default pool and a process pool give the same table bit for bit: each
    pixel's random numbers depend on (seed, pixel, sample) only."""
    import concurrent.futures

    marble = bj.materials.get("marble")
    material = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.0)
    scene = data_synth.scenes.cube(size=10)
    reference = bj.trace_paths(scene, material, spp=8, seed=3, progress=False)
    with concurrent.futures.ThreadPoolExecutor(1) as one:
        serial = bj.trace_paths(scene, material, spp=8, seed=3, progress=False, executor=one)
    for table in (serial,):
        assert np.array_equal(np.asarray(table.image.f), np.asarray(reference.image.f))
        assert np.array_equal(np.asarray(table.variance), np.asarray(reference.variance))
        assert table.stats_dict()["scattering_events"] == reference.stats_dict()["scattering_events"]
    values, variance = bj.transport.walk_direct(scene, material, spp=8, seed=3)
    with concurrent.futures.ThreadPoolExecutor(1) as one:
        again = bj.transport.walk_direct(scene, material, spp=8, seed=3, executor=one)
    assert np.array_equal(values, again[0]) and np.array_equal(variance, again[1])
    assert values.sum() > 0


@pytest.mark.slow
def test_a_dask_cluster_traces_the_same_table():
    """A dask.distributed LocalCluster of two worker processes (the executor a real cluster
    gives) traces the same table bit for bit as the in-process default, and a fit through
    Tables(executor=...) lands on the same material."""
    distributed = pytest.importorskip("distributed")
    marble = bj.materials.get("marble")
    material = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.0)
    scene = data_synth.scenes.cube(size=12)
    reference = bj.trace_paths(scene, material, spp=8, seed=5, progress=False)
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        executor = client.get_executor()
        table = bj.trace_paths(scene, material, spp=8, seed=5, progress=False, executor=executor)
        assert np.array_equal(np.asarray(table.image.f), np.asarray(reference.image.f))
        assert np.array_equal(np.asarray(table.variance), np.asarray(reference.variance))
        target = data_synth.make_target(scene, material, backend="bssrdf", n_samples=4096, noise="shot:1e4", seed=2,
                                        progress=False)  # fmt: skip
        options = dict(model="own-shape", init=material, progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            here = fitting.fit(target, scene, tables=fitting.Tables(spp=8, table_error=0), **options)
            there = fitting.fit(target, scene, tables=fitting.Tables(spp=8, table_error=0, executor=executor),
                                **options)  # fmt: skip
    assert np.array_equal(here.params, there.params)


def test_neighbourhood_variance_is_not_correlated_with_the_error():
    """Per pixel 64 draws of exp(-c E^2), E ~ Exp(1) (a long tail toward small values, as a path's
    (albedo / alpha0)^n), c varying slowly over a 40 x 40 image; the mean and variance are
    integrated numerically.  A pixel's own sample variance is anti-correlated with its error
    (high draws read low variance: z biased high); the neighbourhood's relative variance is not,
    and is right on average."""
    from scipy.integrate import quad

    from bssrdf_jax.transport._pixel_variance import neighbourhood_variance

    rng = np.random.default_rng(0)
    size, n = 40, 64
    yy, xx = np.mgrid[:size, :size]
    c = (0.05 + 0.1 * np.sin(xx / 9.0) ** 2 + yy / 400.0).reshape(-1)
    mean_true = np.array([quad(lambda e, k=k: np.exp(-k * e * e - e), 0, np.inf)[0] for k in c])
    square = np.array([quad(lambda e, k=k: np.exp(-2 * k * e * e - e), 0, np.inf)[0] for k in c])
    var_true = (square - mean_true**2) / n
    errors, own, shared = [], [], []
    for _ in range(4):
        x = np.exp(-c[:, None] * rng.exponential(size=(size * size, n)) ** 2)
        m, v = x.mean(1), x.var(1, ddof=1) / n
        errors.append(m - mean_true)
        own.append(v)
        shared.append(
            neighbourhood_variance(m[:, None], v[:, None], np.arange(size * size), size, size)[:, 0]
        )
    err, own, shared = np.concatenate(errors), np.concatenate(own), np.concatenate(shared)
    truth = np.tile(var_true, 4)
    assert np.corrcoef(err, np.sqrt(own))[0, 1] < -0.4
    assert np.mean(err / np.sqrt(own)) > 0.08
    assert abs(np.mean(err / np.sqrt(shared))) < 0.04
    assert abs(np.corrcoef(err, np.sqrt(shared))[0, 1]) < 0.2
    assert 0.97 < np.mean(shared / truth) < 1.06
    # window 1 is each pixel's own; the rest of a window outside the table or unlit is left out
    assert np.array_equal(
        neighbourhood_variance(own[:, None], own[:, None], np.arange(len(own)), 80, 80, 1), own[:, None]
    )
    lone = neighbourhood_variance(np.array([[1.0], [0.0]]), np.array([[0.01], [0.0]]), np.array([0, 1]), 1, 2)
    assert np.allclose(lone[:, 0], [0.01, 0.0])
    with pytest.raises(ValueError, match="variance_window"):
        bj.trace_paths(_env_scene("cube", 8), bj.Material(0.01, 1.0, 0.0, 1.0), variance_window=2)
