"""fitting: recovery, calibration of the uncertainties, intervals along flat directions, the rung
choice, stability, diagnostics, bad inputs."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bssrdf_jax as bj
import data_synth
import fitting
from fitting._parameters import Parameters
from fitting._problem import build_problem
from fitting._renderable import ProfileRenderable

TRUTH = bj.Material(sigma_a=(0.02, 0.08, 0.3), sigma_s=(1.2, 1.5, 2.0), g=0.0, eta=1.3)


@pytest.fixture(scope="module")
def cube():
    scene = data_synth.scenes.cube(size=20)
    prepared = bj.prepare(scene, eta=1.3, n_samples=2048, n_single_nodes=8, progress=False)
    clean = np.asarray(bj.render(prepared, TRUTH))
    return scene, prepared, clean


def _rel(material, truth):
    return np.concatenate(
        [
            np.asarray(material.sigma_a) / np.asarray(truth.sigma_a) - 1,
            np.asarray(material.sigma_s) / np.asarray(truth.sigma_s) - 1,
        ]
    )


def _quiet(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fitting.fit(*args, **kwargs)


def test_noiseless_recovery_default_init(cube):
    _, prepared, clean = cube
    result = _quiet(clean, prepared)
    assert result.converged and result.rung == "tabulated"
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.005
    # every coefficient's profile interval is a two-sided interval around the estimate
    assert all(
        iv.kind == "interval" and iv.low95 < iv.estimate < iv.high95 for iv in result.intervals.values()
    )


@pytest.mark.parametrize("factor", [0.1, 10.0])
def test_recovery_from_far_away(cube, factor):
    _, prepared, clean = cube
    init = bj.Material(np.asarray(TRUTH.sigma_a) * factor, np.asarray(TRUTH.sigma_s) * factor, 0.0, 1.3)
    result = _quiet(clean, prepared, init=init)
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.005


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["gauss_newton", "bfgs"])
def test_other_solvers(cube, solver):
    _, prepared, clean = cube
    # Gauss-Newton is undamped and BFGS slow in this valley: refinement solvers, started within a
    # factor 2 of the answer (from the brightness guess Gauss-Newton can step sigma_a to underflow;
    # fit then raises, tested below)
    init = bj.Material(np.asarray(TRUTH.sigma_a) * 2, np.asarray(TRUTH.sigma_s) / 2, 0.0, 1.3)
    result = _quiet(clean, prepared, solver=fitting.Solver(name=solver, max_steps=500), init=init)
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.01


@pytest.mark.slow
def test_diverging_solver_raises_clearly(cube):
    _, prepared, clean = cube
    init = bj.Material(np.asarray(TRUTH.sigma_a) * 20, np.asarray(TRUTH.sigma_s) / 4, 0.0, 1.3)
    try:
        result = _quiet(clean, prepared, solver=fitting.Solver(name="gauss_newton", max_steps=500), init=init)
    except FloatingPointError as error:
        assert "solver='lm'" in str(error)
    else:  # or it converged: then to the truth
        assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.01


@pytest.mark.slow
def test_several_views_share_one_material():
    preps = [
        bj.prepare(
            data_synth.scenes.sphere(size=20, light_direction=d),
            eta=1.3,
            n_samples=2048,
            n_single_nodes=8,
            progress=False,
        )  # fmt: skip
        for d in ((0.5, -1.0, -0.4), (-1.0, 0.2, -0.3))
    ]
    images = [np.asarray(bj.render(p, TRUTH)) for p in preps]
    result = _quiet(images, preps)
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.005


def _noisy(clean, mask, photons, seed):
    model = data_synth.NoiseModel("shot", photons=photons)
    rng = np.random.default_rng(seed)
    image = np.where(mask[..., None], model.sample(clean, rng), 0.0)
    return data_synth.Target(image.astype(np.float32), mask, model.std(clean).astype(np.float32), {})


@pytest.mark.slow
def test_calibration_over_noise_seeds():
    """Own-model targets with shot noise (the fit's own samples: no renderer error): Laplace 68%
    intervals cover the truth 50-85% of the time, the profile intervals at 68% as often, and the
    Laplace standard errors agree with the MCMC standard deviations within 30%."""
    scene = data_synth.scenes.cube(size=40)
    prepared = bj.prepare(scene, eta=1.3, n_samples=4096, n_single_nodes=8, progress=False)
    clean = np.asarray(bj.render(prepared, TRUTH))
    covered, profiled, total = 0, 0, 0
    first = None
    for seed in range(20):
        target = _noisy(clean, prepared.mask, 3e3, seed)
        result = _quiet(target, prepared)
        first = first or (target, result)
        for key in ("sigma_a", "sigma_s"):
            truth = np.asarray(getattr(TRUTH, key))
            error = np.abs(np.asarray(getattr(result.material, key)) - truth)
            covered += int(np.sum(error <= result.stderr[key]))
            for c, channel in enumerate("RGB"):
                interval = result.intervals[f"{key}[{channel}]"]
                profiled += int(interval.low68 <= truth[c] <= interval.high68)
            total += 3
    assert 0.5 <= covered / total <= 0.85, covered / total
    assert 0.5 <= profiled / total <= 0.85, profiled / total
    target, result = first
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.ChainTooShortWarning)
        chain = fitting.mcmc(result, n_walkers=24, n_steps=800, max_steps=800, seed=0, progress=False)
    assert 0.2 < chain.acceptance_fraction < 0.7
    for key in ("sigma_a", "sigma_s"):
        ratio = np.asarray(chain.summary[key]["std"]) / result.stderr[key]
        np.testing.assert_array_less(np.abs(ratio - 1), 0.3)
    assert np.all(np.isfinite(chain.autocorr_time)) and chain.burn_in > 0 and chain.thin >= 1


@pytest.mark.slow
def test_verdict_flags_another_models_image_and_not_the_own_models():
    """skin1 cube, 32 px, shot noise 2e4: an own-model target (independent, denser samples) is
    consistent, a dipole (jensen2001) target fitted with pbd is not.  A third of skin1's values
    expect under one photon; their std is the one-count floor, and counted in chi^2 they pull it
    to ~0.8 and hide the dipole's misfit (measured: 1.09, 'consistent')."""
    import dataclasses

    truth = bj.materials.get("skin1")
    scene = data_synth.scenes.cube(size=32)
    prepared = bj.prepare(
        scene, eta=float(truth.eta), n_samples=65536, n_single_nodes=16, seed=1, progress=False
    )
    results = {}
    for model in ("pbd", "jensen2001"):
        target = data_synth.make_target(
            scene, truth, noise="shot:2e4", seed=2, n_samples=262144, model=model, progress=False
        )
        assert target.noise_floored.sum() > 0.2 * 3 * target.mask.sum()
        results[model] = _quiet(target, prepared, model="pbd").adequacy
        if model == "pbd":
            unmasked = _quiet(dataclasses.replace(target, noise_floored=None), prepared, model="pbd").adequacy
    own, other = results["pbd"], results["jensen2001"]
    assert own.verdict == "consistent" and abs(own.chi2_z) < 5, own.message
    assert "noise floor left out" in own.message
    assert unmasked.chi2_z < -3  # the floor's deficit, when counted
    assert other.verdict == "inadequate" and other.reduced_chi2 > 1.3, other.message


def _two_sphere_views(size):
    """Two views of TRUTH (a sphere under two light directions): targets and their renderables."""
    targets, renderables = [], []
    model = bj.models.resolve_model("pbd")
    for k, direction in enumerate(((0.5, -1.0, -0.4), (-1.0, 0.2, -0.3))):
        scene = data_synth.scenes.sphere(size=size, light_direction=direction)
        prep = bj.prepare(scene, eta=1.3, n_samples=1024, n_single_nodes=6, progress=False)
        table = bj.tabulate_single_scattering(prep, 0.0, 64)
        renderables.append(ProfileRenderable(prep, model, table, "binned", None))
        targets.append(
            data_synth.make_target(scene, TRUTH, noise="shot:1e3", seed=k + 1, n_samples=2048, progress=False)
        )
    return targets, renderables


def test_compressed_likelihood_equals_direct_chi_square(x64):
    """The QR-reduced chi^2 of MCMC against the sum over every pixel, two views, with a free
    image scale (float64)."""
    from fitting._compressed import CompressedChiSquare

    targets, renderables = _two_sphere_views(16)
    parameters = Parameters.of(("medium",), [TRUTH], ("sigma_a", "sigma_s"), "channel")
    problem = build_problem(targets, renderables, parameters)
    rng = np.random.default_rng(0)
    thetas = parameters.theta_of([TRUTH]) + 0.05 * rng.standard_normal((5, 9))
    compressed = CompressedChiSquare(problem)(thetas)
    direct = [float(np.sum(np.asarray(problem.residuals(jnp.asarray(t))) ** 2)) for t in thetas]
    np.testing.assert_allclose(compressed, direct, rtol=1e-9)
    assert np.ptp(direct) > 10  # the points differ: the test compares a varying function


def test_low_rank_covariance_whitening_and_compression_equal_the_dense_algebra(x64):
    """A renderer error U (two views, rank 3, random) in the likelihood: the whitened chi^2 of the
    fit and the QR-compressed chi^2 of MCMC both equal r^T (I + V V^T)^-1 r solved densely, with
    V = W U at the fitted pixels (float64)."""
    from fitting._compressed import CompressedChiSquare

    rng = np.random.default_rng(3)
    targets, renderables = _two_sphere_views(16)
    factors = [0.02 * rng.standard_normal((16, 16, 3, 3)) for _ in renderables]
    error = fitting.RendererError(tuple(factors), np.eye(3), np.ones(3), ["a", "b", "c"], 3, 0.0)
    parameters = Parameters.of(("medium",), [TRUTH], ("sigma_a", "sigma_s"))
    plain = build_problem(targets, renderables, parameters)
    whitened = build_problem(targets, renderables, parameters, low_rank=(error,))
    v = np.concatenate(
        [
            (f.reshape(-1, 3, 3)[rows] * np.asarray(w)[..., None]).reshape(-1, 3)
            for f, rows, w in zip(factors, plain.fitted_rows(), plain.weight, strict=True)
        ]
    )
    thetas = parameters.theta_of([TRUTH]) + 0.05 * rng.standard_normal((4, 6))
    dense = []
    for t in thetas:
        r = np.asarray(plain.residuals(jnp.asarray(t)))
        dense.append(float(r @ np.linalg.solve(np.eye(len(r)) + v @ v.T, r)))
    direct = [float(np.sum(np.asarray(whitened.residuals(jnp.asarray(t))) ** 2)) for t in thetas]
    unweighted = [float(np.sum(np.asarray(plain.residuals(jnp.asarray(t))) ** 2)) for t in thetas]
    np.testing.assert_allclose(direct, dense, rtol=1e-9)
    np.testing.assert_allclose(CompressedChiSquare(whitened)(thetas), dense, rtol=1e-9)
    # the low rank changes chi^2 by ~ the rank (random directions), far above the 1e-9 agreement
    assert np.min(np.array(unweighted) - np.array(dense)) > 0.1


@pytest.mark.slow
def test_renderer_error_adds_its_covariance_and_keeps_the_optimum(x64):
    """With V = J L in the span of the Jacobian the optimum stays and the Laplace covariance is
    (J^T J)^-1 + C exactly (Woodbury); C from 4 re-preparations."""
    scene = data_synth.scenes.cube(size=12)
    prepared = bj.prepare(scene, eta=1.3, n_samples=1024, n_single_nodes=6, progress=False)
    target = data_synth.make_target(scene, TRUTH, noise="shot:1e3", seed=4, n_samples=4096, progress=False)
    plain = _quiet(target, prepared, init=TRUTH, render=fitting.Render(renderer_error=None))
    error = fitting.renderer_error(plain, scene, n_preparations=4)
    widened = _quiet(target, prepared, init=plain.material, render=fitting.Render(renderer_error=error))
    assert error.parameter_covariance.shape == (6, 6) and np.all(error.spread_sigma > 0.05)
    # (to the solvers' tolerance: within a hundredth of the smallest standard error)
    np.testing.assert_allclose(
        widened.params, plain.params, atol=1e-2 * np.sqrt(np.diag(plain.covariance)).min()
    )
    np.testing.assert_allclose(
        widened.covariance, plain.covariance + error.parameter_covariance, rtol=1e-4, atol=1e-12
    )
    posterior = fitting.log_posterior(widened)
    assert (
        posterior.likelihood == "compressed"
        and float(np.abs(np.asarray(posterior.problem.whiten[1])).max()) > 0
    )
    # by default a fit given the Scene estimates it itself, and keeps it where it matters
    auto = _quiet(target, scene, model="tabulated", init=TRUTH, render=fitting.Render(n_samples=1024))
    assert auto.renderer_error is not None and auto.renderer_error.n_preparations == 4
    assert np.all(np.diag(auto.covariance) > np.diag(plain.covariance))


def test_noise_correction_rule_compares_squared_bias_with_added_variance():
    """The "auto" rule of the pooled tables against hand algebra: with S = diag(1, 4),
    b^T S^-1 b = b1^2 + b2^2 / 4 and tr(S^-1 A) = A11 + A22 / 4."""
    from fitting._tables import choose_corrected

    covariance = np.diag([1.0, 4.0])
    added = np.diag([0.5, 2.0])  # tr(S^-1 A) = 1.0
    squared_bias, added_variance, use = choose_corrected(covariance, np.array([1.0, 2.0]), added, "auto")
    assert (squared_bias, added_variance, use) == pytest.approx((2.0, 1.0, True))
    squared_bias, _, use = choose_corrected(covariance, np.array([0.5, 1.0]), added, "auto")
    assert squared_bias == pytest.approx(0.5) and not use
    assert choose_corrected(covariance, np.zeros(2), added, "always")[2]
    # off-diagonal S: the metric is S^-1, not 1 / diag(S)
    covariance = np.array([[2.0, 1.0], [1.0, 2.0]])  # S^-1 = [[2, -1], [-1, 2]] / 3
    squared_bias, added_variance, _ = choose_corrected(covariance, np.array([1.0, 1.0]), np.eye(2), "auto")
    assert (squared_bias, added_variance) == pytest.approx((2.0 / 3.0, 4.0 / 3.0))


def test_model_discrepancy_absorbs_a_smooth_misfit_the_plain_fit_hides(cube):
    """A target 5%/-4%/+3% off in scale per channel (a calibration or model error the noise
    hides: the plain fit's chi^2 stays ~1) pulls the plain fit's coefficients many sigma; a
    degree-0 discrepancy (one unknown scale per channel, prior RMS 20%) leaves the truth inside
    3 sigma in every coefficient."""
    _, prepared, clean = cube
    clean = clean.astype(np.float64)
    mask = clean.sum(-1) > 0
    std = np.where(mask[..., None], 0.003 * clean.max() + 0.003 * clean, 0.0)
    image = clean * np.array([1.05, 0.96, 1.03]) + np.random.default_rng(0).normal(size=clean.shape) * std
    target = data_synth.Target(image.astype(np.float32), mask, std.astype(np.float32), {})
    truth = np.log(np.concatenate([TRUTH.sigma_a, TRUTH.sigma_s]))
    plain = _quiet(target, prepared, init=TRUTH)
    result = plain
    for _ in range(2):  # the discrepancy's model image at the current fit
        discrepancy = fitting.model_discrepancy(result, relative_std=0.2, degree=0)
        result = _quiet(
            target, prepared, init=result.material, render=fitting.Render(discrepancy=discrepancy)
        )
    z_plain = (plain.params - truth) / np.sqrt(np.diag(plain.covariance))
    z = (result.params - truth) / np.sqrt(np.diag(result.covariance))
    assert np.max(np.abs(z_plain)) > 5
    assert np.max(np.abs(z)) < 3, z
    assert discrepancy.n_basis == 1 and result.discrepancy is discrepancy


def test_a_free_image_scale_is_fitted_with_the_coefficients(cube):
    """An own-model image 1.7 times too bright: with the overall scale free the fit recovers the
    factor and the coefficients (the unlit faces' light tells the mean free path, the lit face
    the albedo)."""
    _, prepared, clean = cube
    result = _quiet(1.7 * clean, prepared, free=("sigma_a", "sigma_s", "overall_scale"), init=TRUTH)
    assert result.names[-1] == "log_scale"
    np.testing.assert_allclose(result.scale, 1.7, rtol=0.01)
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.02
    assert "scale" in result.intervals and result.intervals["scale"].contains(1.7)


def test_mcmc_outputs(cube, tmp_path):
    _, prepared, clean = cube
    result = _quiet(clean, prepared)
    with pytest.warns(fitting.ChainTooShortWarning):
        chain = fitting.mcmc(result, n_walkers=16, n_steps=40, max_steps=40, progress=False)
    assert chain.likelihood == "compressed"
    assert chain.chain.shape == (40, 16, 6)
    assert chain.samples["sigma_a"].shape[1] == 3
    path = chain.save(tmp_path / "chain.npz")
    assert np.load(path)["chain"].shape == (40, 16, 6)
    png = chain.corner_plot(tmp_path / "corner.png", truth=TRUTH)
    assert png.stat().st_size > 1000
    # g free: a model without a table (the default tabulated model fixes g, and says so)
    with pytest.raises(ValueError, match="fit g with model='pbd'"):
        fitting.fit(clean, prepared, free=("sigma_a", "sigma_s", "g"), model="tabulated")
    # auto picks pbd for a free g
    from fitting._fit import _plan

    assert _plan("auto", prepared, ("sigma_a", "sigma_s", "g"))[0][1].name == "pbd"


@pytest.mark.slow
def test_free_g_fits_and_its_chain_is_not_compressed(cube):
    """A closed-form model fits g (pbd's program is costlier to compile); its chain cannot use the
    compressed likelihood, and says so."""
    _, prepared, clean = cube
    with_g = _quiet(
        clean,
        prepared,
        free=("sigma_a", "sigma_s", "g"),
        model="better_dipole",
        solver=fitting.Solver(max_steps=3),
    )
    assert with_g.rung == "better_dipole" and with_g.names[-1] == "atanh_g"
    with pytest.raises(ValueError, match="compress=True needs"):
        fitting.mcmc(with_g, compress=True, progress=False)


def test_albedo_near_one_is_a_bound_and_low_albedo_an_interval():
    """sigma_a 1e-6 mm^-1 (albedo 1 - 5e-7): the image bounds it from above only, which the
    profile interval reports (an upper bound); a low albedo's sigma_a is an interval."""
    scene = data_synth.scenes.sphere(size=16)
    prepared = bj.prepare(scene, eta=1.3, n_samples=1024, n_single_nodes=8, progress=False)
    for truth, bounded in (
        (bj.Material(1e-6, 2.0, 0.0, 1.3), True),
        (bj.Material(5.0, 0.3, 0.0, 1.3), False),
    ):
        image = np.asarray(bj.render(prepared, truth))
        std = np.where(prepared.mask[..., None], 0.001 * image.max() + 0.001 * image, 0.0)
        target = data_synth.Target(image.astype(np.float32), prepared.mask, std.astype(np.float32), {})
        result = _quiet(target, prepared)
        assert np.all(np.isfinite(result.params)) and np.all(np.isfinite(np.asarray(result.material.sigma_a)))
        assert np.all(np.isfinite(result.stderr["sigma_s"]))
        kinds = {result.intervals[f"sigma_a[{c}]"].kind for c in "RGB"}
        assert kinds == ({"upper bound"} if bounded else {"interval"}), kinds
        if bounded:
            assert any("sigma_a[R] <" in note for note in result.identifiability)


@pytest.mark.slow
def test_uniform_lighting_warns_about_the_mean_free_path():
    """A thick sphere under a constant environment: the image fixes the albedo, hardly the scale,
    and the fit says so (a poorly constrained combination); its profile intervals hold the truth."""
    mesh = data_synth.scenes.sphere(size=12).mesh
    cam = bj.Camera((0, 0, 60), (0, 0, 0), (0, 1, 0), 30, 12, 12)
    scene = bj.Scene(mesh, cam, [bj.EnvironmentLight(1.0)])
    truth = bj.Material(0.5, 20.0, 0.0, 1.0)  # l_d = 0.18 mm << the 10 mm radius
    prepared = bj.prepare(scene, eta=1.0, n_samples=1024, n_single_nodes=8, progress=False)
    image = np.asarray(bj.render(prepared, truth))
    std = np.where(prepared.mask[..., None], 0.002 * image, 0.0)
    target = data_synth.Target(image.astype(np.float32), prepared.mask, std.astype(np.float32), {})
    start = bj.Material(0.55, 21.0, 0.0, 1.0)
    with pytest.warns(fitting.IdentifiabilityWarning, match="poorly constrained combination"):
        result = fitting.fit(target, prepared, init=start)
    assert result.condition_number > 50
    # the profile intervals (this noise is 0.2%: sigma_s is pinned to ~10% still) hold the truth
    for c in "RGB":
        assert result.intervals[f"sigma_s[{c}]"].contains(20.0) and result.intervals[
            f"sigma_a[{c}]"
        ].contains(0.5)


def test_independent_targets_fitted_over_an_executor(cube):
    """Four images of one scene, each its own material (a batch), fitted through a
    concurrent.futures executor (fit is pure: any executor, a dask cluster's included): each
    recovers its truth."""
    import concurrent.futures

    _, prepared, _ = cube
    truths = [bj.Material(TRUTH.sigma_a * k, TRUTH.sigma_s * (2 - k), 0.0, 1.3) for k in (0.7, 1.0, 1.3, 1.6)]
    images = [np.asarray(bj.render(prepared, m)) for m in truths]
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as executor:
        results = list(executor.map(lambda image: _quiet(image, prepared), images))
    for result, truth in zip(results, truths, strict=True):
        np.testing.assert_allclose(np.asarray(result.material.sigma_a), np.asarray(truth.sigma_a), rtol=0.005)
        np.testing.assert_allclose(np.asarray(result.material.sigma_s), np.asarray(truth.sigma_s), rtol=0.005)


@pytest.mark.slow
def test_direct_and_tabulated_single_scattering_fit_alike(cube):
    _, prepared, clean = cube
    tabulated = _quiet(clean, prepared)
    direct = _quiet(clean, prepared, render=fitting.Render(single_intervals=None))
    # the table's error (~1e-4 of the single-scattered light, test_single_table.py) moves the
    # optimum far less than the fit's 0.5% tolerance
    np.testing.assert_allclose(_rel(tabulated.material, TRUTH), _rel(direct.material, TRUTH), atol=1e-3)
    with pytest.raises(ValueError, match="single_intervals"):
        fitting.Render(single_intervals=1)


@pytest.mark.slow
def test_the_natural_jit_code_works_with_every_model(cube):
    """``jax.jit(lambda p: render(prepared, Material(exp p, exp p, 0.0, 1.3)))``: g and eta
    given as constants stay constants under jit, so the tabulated model (the default) binds to
    them; the jitted render equals the eager one for every model."""
    _, prepared, _ = cube
    for name in bj.models.MODELS:
        model = bj.models.resolve_model(name)

        @jax.jit
        def render(p, model=model):
            return bj.render(prepared, bj.Material(jnp.exp(p[:3]), jnp.exp(p[3:]), 0.0, 1.3), model=model)

        image = np.asarray(render(jnp.log(jnp.concatenate([TRUTH.sigma_a, TRUTH.sigma_s]))))
        np.testing.assert_allclose(
            image, np.asarray(bj.render(prepared, TRUTH, model=model)), rtol=1e-5, atol=1e-7
        )


def test_bad_inputs(cube):
    _, prepared, clean = cube
    with pytest.raises(ValueError, match="its scene renders"):
        fitting.fit(clean[:10], prepared)
    empty = data_synth.Target(
        clean.astype(np.float32), np.zeros(clean.shape[:2], bool), np.ones_like(clean), {}
    )
    with pytest.raises(ValueError, match="no pixel"):
        fitting.fit(empty, prepared)
    bad = clean.copy()
    bad[prepared.mask] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fitting.fit(bad, prepared)
    negative = data_synth.Target(clean.astype(np.float32), prepared.mask, -np.ones_like(clean), {})
    with pytest.raises(ValueError, match="noise_std must be finite and >= 0"):
        fitting.fit(negative, prepared)
    with pytest.raises(ValueError, match="solver must be one of"):
        fitting.Solver(name="adam")
    with pytest.raises(ValueError, match="2 targets but 3"):
        fitting.fit([clean, clean], [prepared] * 3)
    with pytest.raises(ValueError, match="free must be drawn from"):
        fitting.fit(clean, prepared, free=("sigma_a", "albedo"))
    with pytest.raises(ValueError, match="traces the object's own shape"):
        fitting.fit(clean, prepared, model="own-shape")
    with pytest.raises(ValueError, match="eta is unknown"):
        fitting.fit(clean, data_synth.scenes.cube(size=20))


def test_a_point_inside_found_along_another_profile_reaches_the_limit_beyond_it():
    """Every profile point bounds every coefficient's profile from above at its own value, so a
    point that another coefficient's profile found inside the 95% level, beyond this coefficient's
    own crossing, moves the limit out: linear between it and the next own point beyond it (none:
    no limit).  A rise counts less twice its noise's std at 95%."""
    from fitting._intervals import DELTA_95, _crossing

    own = [(0.0, 0.0, 0.0), (0.1, 2.0, 0.0), (0.2, 10.0, 0.0)]
    assert _crossing(own, [], DELTA_95, 0.0, 1.0) == pytest.approx(
        0.1 + 0.1 * (DELTA_95 - 2.0) / 8.0, rel=1e-12
    )
    foreign = [(0.5, 1.0, 0.0), (0.7, 50.0, 0.0)]  # the second is outside: it proves nothing
    assert _crossing(own, foreign, DELTA_95, 0.0, 1.0) is None
    walked_on = [*own, (0.8, 9.0, 0.0)]
    assert _crossing(walked_on, foreign, DELTA_95, 2.0, -1.0) == pytest.approx(
        2.0 - (0.5 + 0.3 * (DELTA_95 - 1.0) / 8.0), rel=1e-12
    )
    # a rise of 5 whose std is 1 is inside at 95% (5 - 2 < 3.84)
    assert _crossing(walked_on, [(0.9, 5.0, 1.0)], DELTA_95, 0.0, 1.0) is None
    # a point of another profile is not on this one: inside but above its line, it moves no limit in
    assert _crossing(own, [(0.11, 3.5, 0.0)], DELTA_95, 0.0, 1.0) == pytest.approx(
        0.1 + 0.1 * (DELTA_95 - 2.0) / 8.0, rel=1e-12
    )


def test_the_union_of_two_tables_profiles_keeps_what_either_finds_inside():
    from fitting._fit import _union
    from fitting._intervals import Interval

    first = Interval("sigma_a[G]", 1.0, "interval", 0.9, 1.1, 0.8, 1.2, 0.05, (0.7, 1.3))
    second = Interval(
        "sigma_a[G]", 1.0, "lower bound", 0.95, None, 0.85, None, 0.05, (0.6, 3.0), edge=("high",)
    )
    both = _union(first, second)
    assert (both.kind, both.low95, both.high95, both.low68, both.high68) == (
        "lower bound",
        0.8,
        None,
        0.9,
        None,
    )
    assert both.reach == (0.6, 3.0) and both.edge == ("high",)
    assert _union(first, first) == first


def test_tables_whose_lit_pixels_all_fail_the_screen_report_every_coefficient_unconstrained():
    """Through a dielectric a lamp is reached only by paths that refract out toward it, so at few
    paths every lit pixel is noisier than the screen; a fit on such tables would see only the unlit
    pixels (no signal) or, past the screen, heavy-tailed ones (confidently wrong on issue 45's
    softbox cube).  Expectation: the lit pixels' relative stds computed here from the table's own
    estimate and variance, and the paths that would bring their median under the screen."""
    base = data_synth.scenes.cube(size=10)
    scene = data_synth.scenes.relit(base, [data_synth.scenes.softbox(base.mesh)])
    truth = bj.Material([0.03, 0.17, 0.48], [0.74, 0.88, 1.01], 0.0, 1.4)
    table = bj.trace_paths(scene, truth, spp=8, seed=3, progress=False)
    value = np.asarray(table.render_pixels(truth), np.float64)
    std = np.sqrt(np.asarray(table.pixel_variance(truth), np.float64))
    lit = np.all(value > 0, axis=1)
    assert lit.sum() > 10 and not np.any(lit & np.all(std <= 0.1 * value, axis=1))
    relative = np.median(np.max(std[lit] / value[lit], axis=1))
    needed = 8 * 2 ** int(np.ceil(np.log2((relative / 0.1) ** 2)))
    clean = np.asarray(table.render(truth), np.float64)
    target = data_synth.Target(
        clean.astype(np.float32), table.mask, np.full_like(clean, 1e-3, np.float32), {}
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(target, table, init=truth)
    assert len(result.intervals) == 6
    for interval in result.intervals.values():
        assert interval.kind == "unconstrained" and interval.low95 is None and interval.high95 is None
        assert "too noisy" in interval.reason
    (note,) = [w for w in result.warnings if "no lit pixel" in w]
    assert f"over its {lit.sum()} lit pixels the median is {relative:.0%} at 8 paths" in note
    assert f"Tables(max_spp={needed})" in note


def test_answers_put_the_chain_beside_the_profile_and_flag_disagreement():
    """fitting.answers against hand-made intervals and chains: a N(1, 0.1^2) chain's 95% band
    (0.804 .. 1.196) agrees with the interval 0.8 .. 1.2, not with 0.95 .. 1.05 (a quarter as
    wide); an upper bound profiled down to 1e-4 needs the chain to reach below 10^-2 (half way in
    log from the estimate 1), and a band stopping at 0.5 does not."""
    import types

    from fitting import Interval

    def interval(name, kind, low, high, reach=(0.5, 2.0)):
        return Interval(name, 1.0, kind, None, None, low, high, 0.1, reach)

    rng = np.random.default_rng(0)
    normal = 1.0 + 0.1 * rng.standard_normal((200_000, 3))
    spread = np.exp(rng.uniform(np.log(1e-4), 0.0, (200_000, 3)))  # reaches the bound's far side
    narrow = rng.uniform(0.5, 1.0, (200_000, 3))
    result = types.SimpleNamespace(
        intervals={
            "sigma_a[R]": interval("sigma_a[R]", "interval", 0.8, 1.2),
            "sigma_a[G]": interval("sigma_a[G]", "interval", 0.95, 1.05),
            "sigma_s[R]": interval("sigma_s[R]", "upper bound", None, 1.0, reach=(1e-4, 1.0)),
            "sigma_s[G]": interval("sigma_s[G]", "upper bound", None, 1.0, reach=(1e-4, 1.0)),
        }
    )
    chain = types.SimpleNamespace(
        samples={"sigma_a": normal, "sigma_s": np.stack([spread[:, 0], narrow[:, 1], narrow[:, 2]], 1)}
    )
    answers = {a.name: a for a in fitting.answers(result, chain)}
    assert answers["sigma_a[R]"].agree and answers["sigma_a[R]"].chain_low95 == pytest.approx(
        1 - 0.196, abs=2e-3
    )
    assert not answers["sigma_a[G]"].agree and "as wide" in answers["sigma_a[G]"].why
    assert answers["sigma_s[R]"].agree and answers["sigma_s[R]"].chain_low95 < 1e-2
    assert not answers["sigma_s[G]"].agree and "open low side" in answers["sigma_s[G]"].why
    assert answers["sigma_a[R]"].contains(1.1) and not answers["sigma_a[R]"].contains(1.3)
    assert [a.agree for a in fitting.answers(result)] == [None] * 4  # without a chain
