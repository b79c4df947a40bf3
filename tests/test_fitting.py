"""fitting: recovery, calibration of the uncertainties, stability, diagnostics, bad inputs."""

import textwrap
import warnings

import numpy as np
import pytest
from conftest import run_with_host_devices

import bssrdf_jax as bj
import data_synth
import fitting

TRUTH = bj.Material(sigma_a=(0.02, 0.08, 0.3), sigma_s=(1.2, 1.5, 2.0), g=0.0, eta=1.3)


@pytest.fixture(scope="module")
def cube():
    scene = data_synth.scenes.cube(size=40)
    prepared = bj.prepare(scene, eta=1.3, n_samples=4096, n_single_nodes=8, progress=False)
    clean = np.asarray(bj.render(prepared, TRUTH))
    return scene, prepared, clean


def _rel(material, truth):
    return np.concatenate(
        [
            np.asarray(material.sigma_a) / np.asarray(truth.sigma_a) - 1,
            np.asarray(material.sigma_s) / np.asarray(truth.sigma_s) - 1,
        ]
    )


def test_noiseless_recovery_default_init(cube):
    _, prepared, clean = cube
    result = fitting.fit(clean, prepared)
    assert result.converged
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.005


@pytest.mark.parametrize("factor", [0.1, 10.0])
def test_recovery_from_far_away(cube, factor):
    _, prepared, clean = cube
    init = bj.Material(np.asarray(TRUTH.sigma_a) * factor, np.asarray(TRUTH.sigma_s) * factor, 0.0, 1.3)
    result = fitting.fit(clean, prepared, init=init)
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.005


@pytest.mark.parametrize("solver", ["gauss_newton", "bfgs"])
def test_other_solvers(cube, solver):
    _, prepared, clean = cube
    # Gauss-Newton is undamped: a refinement solver, started within a factor 2 of the answer
    # (from the brightness guess it can step sigma_a to underflow; fit then raises, tested below)
    init = None
    if solver == "gauss_newton":
        init = bj.Material(np.asarray(TRUTH.sigma_a) * 2, np.asarray(TRUTH.sigma_s) / 2, 0.0, 1.3)
    result = fitting.fit(clean, prepared, solver=solver, max_steps=500, init=init)
    assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.01


def test_diverging_solver_raises_clearly(cube):
    _, prepared, clean = cube
    init = bj.Material(np.asarray(TRUTH.sigma_a) * 20, np.asarray(TRUTH.sigma_s) / 4, 0.0, 1.3)
    try:
        result = fitting.fit(clean, prepared, solver="gauss_newton", max_steps=500, init=init)
    except FloatingPointError as error:
        assert "solver='lm'" in str(error)
    else:  # or it converged: then to the truth
        assert np.max(np.abs(_rel(result.material, TRUTH))) < 0.01


def test_several_views_share_one_material():
    mat = TRUTH
    preps = [
        bj.prepare(
            data_synth.scenes.sphere(size=24, light_direction=d),
            eta=1.3,
            n_samples=2048,
            n_single_nodes=8,
            progress=False,
        )
        for d in ((0.5, -1.0, -0.4), (-1.0, 0.2, -0.3))
    ]
    images = [np.asarray(bj.render(p, mat)) for p in preps]
    result = fitting.fit(images, preps)
    assert np.max(np.abs(_rel(result.material, mat))) < 0.005


def test_calibration_over_noise_seeds(cube):
    """Own-model targets with shot noise: Laplace 68% intervals cover the truth 50-85% of the time,
    and the Laplace standard errors agree with the MCMC standard deviations within 30%."""
    _, prepared, clean = cube
    mask = prepared.mask
    model = data_synth.NoiseModel("shot", photons=3e3)
    covered, total = 0, 0
    first = None
    for seed in range(20):
        rng = np.random.default_rng(seed)
        target = data_synth.Target(
            np.where(mask[..., None], model.sample(clean, rng), 0.0).astype(np.float32),
            mask,
            model.std(clean).astype(np.float32),
            {},
        )
        result = fitting.fit(target, prepared)
        first = first or (target, result)
        for key in ("sigma_a", "sigma_s"):
            error = np.abs(np.asarray(getattr(result.material, key)) - np.asarray(getattr(TRUTH, key)))
            covered += int(np.sum(error <= result.stderr[key]))
            total += 3
    coverage = covered / total
    assert 0.5 <= coverage <= 0.85, coverage
    target, result = first
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.ChainTooShortWarning)
        chain = fitting.mcmc(target, prepared, result, n_walkers=24, n_steps=800, seed=0, progress=False)
    assert 0.2 < chain.acceptance_fraction < 0.7
    for key in ("sigma_a", "sigma_s"):
        ratio = np.asarray(chain.summary[key]["std"]) / result.stderr[key]
        np.testing.assert_array_less(np.abs(ratio - 1), 0.3)
    assert np.all(np.isfinite(chain.autocorr_time)) and chain.burn_in > 0 and chain.thin >= 1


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
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results[model] = fitting.fit(target, prepared, g=float(np.mean(truth.g))).adequacy
            if model == "pbd":
                unmasked = fitting.fit(
                    dataclasses.replace(target, noise_floored=None), prepared, g=float(np.mean(truth.g))
                ).adequacy
    own, other = results["pbd"], results["jensen2001"]
    assert own.verdict == "consistent" and abs(own.chi2_z) < 5, own.message
    assert "noise floor left out" in own.message
    assert unmasked.chi2_z < -3  # the floor's deficit, when counted
    assert other.verdict == "inadequate" and other.reduced_chi2 > 1.3, other.message


def _two_sphere_views(size):
    """Two views of TRUTH (a sphere under two light directions): targets and their preparations."""
    targets, preps = [], []
    for k, direction in enumerate(((0.5, -1.0, -0.4), (-1.0, 0.2, -0.3))):
        scene = data_synth.scenes.sphere(size=size, light_direction=direction)
        preps.append(bj.prepare(scene, eta=1.3, n_samples=1024, n_single_nodes=6, progress=False))
        targets.append(
            data_synth.make_target(scene, TRUTH, noise="shot:1e3", seed=k + 1, n_samples=2048, progress=False)
        )
    return targets, preps


def test_compressed_likelihood_equals_direct_chi_square(x64):
    """The QR-reduced chi^2 of MCMC against the sum over every pixel, two views (float64)."""
    import jax.numpy as jnp

    from fitting._compressed import CompressedChiSquare
    from fitting._problem import build_problem

    targets, preps = _two_sphere_views(20)
    problem = build_problem(targets, preps, ("sigma_a", "sigma_s"), TRUTH, "binned", None, "pbd", 64)
    rng = np.random.default_rng(0)
    thetas = problem.theta_of(TRUTH) + 0.05 * rng.standard_normal((5, 6))
    compressed = CompressedChiSquare(problem)(thetas)
    direct = [float(np.sum(np.asarray(problem.residuals(jnp.asarray(t))) ** 2)) for t in thetas]
    np.testing.assert_allclose(compressed, direct, rtol=1e-9)
    assert np.ptp(direct) > 10  # the points differ: the test compares a varying function


def test_low_rank_covariance_whitening_and_compression_equal_the_dense_algebra(x64):
    """A renderer error U (two views, rank 3, random) in the likelihood: the whitened chi^2 of the
    fit and the QR-compressed chi^2 of MCMC both equal r^T (I + V V^T)^-1 r solved densely, with
    V = W U at the fitted pixels (float64)."""
    import jax.numpy as jnp

    from fitting._compressed import CompressedChiSquare
    from fitting._problem import build_problem

    rng = np.random.default_rng(3)
    targets, preps = _two_sphere_views(16)
    factors = [0.02 * rng.standard_normal((16, 16, 3, 3)) for _ in preps]
    error = fitting.RendererError(tuple(factors), np.eye(3), np.ones(3), ["a", "b", "c"], 3, 0.0)
    args = (targets, preps, ("sigma_a", "sigma_s"), TRUTH, "binned", None, "pbd", 64)
    plain = build_problem(*args)
    whitened = build_problem(*args, low_rank=(error,))
    v = np.concatenate(
        [
            (
                f.reshape(-1, 3, 3)[np.asarray(p.pixel_index)[np.asarray(sel)]] * np.asarray(w)[..., None]
            ).reshape(-1, 3)
            for f, p, sel, w in zip(factors, preps, plain.select, plain.weight, strict=True)
        ]
    )
    thetas = plain.theta_of(TRUTH) + 0.05 * rng.standard_normal((4, 6))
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


def test_renderer_error_adds_its_covariance_and_keeps_the_optimum(x64):
    """With V = J L in the span of the Jacobian the optimum stays and the Laplace covariance is
    (J^T J)^-1 + C exactly (Woodbury); C from 4 re-preparations."""
    scene = data_synth.scenes.cube(size=20)
    prepared = bj.prepare(scene, eta=1.3, n_samples=2048, n_single_nodes=6, progress=False)
    target = data_synth.make_target(scene, TRUTH, noise="shot:1e3", seed=4, n_samples=8192, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = fitting.fit(target, prepared, init=TRUTH)
        error = fitting.renderer_error(target, scene, prepared, plain, n_preparations=4)
        widened = fitting.fit(target, prepared, init=plain.material, renderer_error=error)
    assert error.parameter_covariance.shape == (6, 6) and np.all(error.spread_sigma > 0.05)
    np.testing.assert_allclose(
        widened.params, plain.params, atol=1e-3 * np.sqrt(np.diag(plain.covariance)).min()
    )
    np.testing.assert_allclose(
        widened.covariance, plain.covariance + error.parameter_covariance, rtol=1e-4, atol=1e-12
    )
    posterior = fitting.log_posterior(target, prepared, widened)
    assert posterior.likelihood == "compressed" and posterior.problem.whiten is not None


def test_noise_correction_rule_compares_squared_bias_with_added_variance():
    """The "auto" rule of pool_table_error and fit_layers against hand algebra: with
    S = diag(1, 4), b^T S^-1 b = b1^2 + b2^2 / 4 and tr(S^-1 A) = A11 + A22 / 4."""
    from fitting._renderer_error import choose_corrected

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
    hides: the plain fit's chi^2 stays ~1) pulls the plain fit's sigma_a[R] ~16% (z ~ -8); a
    degree-0 discrepancy (one unknown scale per channel, prior RMS 20%) leaves the truth inside
    3 sigma in every coefficient."""
    _, prepared, clean = cube
    clean = clean.astype(np.float64)
    mask = clean.sum(-1) > 0
    std = np.where(mask[..., None], 0.003 * clean.max() + 0.003 * clean, 0.0)
    image = clean * np.array([1.05, 0.96, 1.03]) + np.random.default_rng(0).normal(size=clean.shape) * std
    target = data_synth.Target(image.astype(np.float32), mask, std.astype(np.float32), {})
    truth = np.log(np.concatenate([TRUTH.sigma_a, TRUTH.sigma_s]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = fitting.fit(target, prepared, init=TRUTH)
        result = plain
        for _ in range(2):  # the discrepancy's model image at the current fit
            discrepancy = fitting.model_discrepancy(target, prepared, result, relative_std=0.2, degree=0)
            result = fitting.fit(target, prepared, init=result.material, discrepancy=discrepancy)
    z_plain = (plain.params - truth) / np.sqrt(np.diag(plain.covariance))
    z = (result.params - truth) / np.sqrt(np.diag(result.covariance))
    assert np.max(np.abs(z_plain)) > 5
    assert np.max(np.abs(z)) < 3, z
    assert discrepancy.n_basis == 1 and result.discrepancy is discrepancy


def test_mcmc_outputs(cube, tmp_path):
    _, prepared, clean = cube
    with pytest.warns(fitting.ChainTooShortWarning):
        chain = fitting.mcmc(
            clean, prepared, fitting.fit(clean, prepared), n_walkers=16, n_steps=40, progress=False
        )
    assert chain.likelihood == "compressed"
    # g free: a model without a table (the default tabulated model fixes g, and says so)
    with pytest.raises(ValueError, match="fit g with model='pbd'"):
        fitting.fit(clean, prepared, free=("sigma_a", "sigma_s", "g"), max_steps=3)
    with_g = fitting.fit(clean, prepared, free=("sigma_a", "sigma_s", "g"), max_steps=3, model="pbd")
    with pytest.raises(ValueError, match="compress=True needs"):
        fitting.mcmc(clean, prepared, with_g, compress=True, progress=False)
    assert chain.chain.shape == (40, 16, 6)
    assert chain.samples["sigma_a"].shape[1] == 3
    path = chain.save(tmp_path / "chain.npz")
    assert np.load(path)["chain"].shape == (40, 16, 6)
    png = chain.corner_plot(tmp_path / "corner.png", truth=TRUTH)
    assert png.stat().st_size > 1000


def test_albedo_near_one_and_low_albedo_are_finite():
    scene = data_synth.scenes.sphere(size=24)
    for truth, expect_warning in (
        (bj.Material(1e-6, 2.0, 0.0, 1.3), True),
        (bj.Material(5.0, 0.3, 0.0, 1.3), False),
    ):
        prepared = bj.prepare(scene, eta=1.3, n_samples=2048, n_single_nodes=8, progress=False)
        image = np.asarray(bj.render(prepared, truth))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = fitting.fit(image, prepared)
        assert np.all(np.isfinite(result.params)) and np.all(np.isfinite(np.asarray(result.material.sigma_a)))
        assert np.all(np.isfinite(result.stderr["sigma_s"]))
        messages = " ".join(str(w.message) for w in caught)
        assert ("albedo near 1" in messages) == expect_warning, messages


def test_uniform_lighting_warns_about_mean_free_path():
    # a thick sphere under a constant environment: the image fixes the albedo, hardly the scale
    mesh = data_synth.scenes.sphere(size=24).mesh
    cam = bj.Camera((0, 0, 60), (0, 0, 0), (0, 1, 0), 30, 24, 24)
    scene = bj.Scene(mesh, cam, [bj.EnvironmentLight(1.0)])
    truth = bj.Material(0.5, 20.0, 0.0, 1.0)  # l_d = 0.18 mm << the 10 mm radius
    prepared = bj.prepare(scene, eta=1.0, n_samples=2048, n_single_nodes=8, progress=False)
    image = np.asarray(bj.render(prepared, truth))
    start = bj.Material(0.55, 21.0, 0.0, 1.0)
    with pytest.warns(fitting.IdentifiabilityWarning, match="poorly constrained combination"):
        result = fitting.fit(image, prepared, init=start)
    assert result.condition_number > 50


def test_batch_fit(cube):
    _, prepared, _ = cube
    truths = [bj.Material(TRUTH.sigma_a * k, TRUTH.sigma_s * (2 - k), 0.0, 1.3) for k in (0.7, 1.0, 1.3, 1.6)]
    images = np.stack([np.asarray(bj.render(prepared, m)) for m in truths])
    result = fitting.fit_batch(images, prepared)
    assert result.sigma_a.shape == (4, 3) and np.all(result.converged)
    for k, truth in enumerate(truths):
        np.testing.assert_allclose(result.sigma_a[k], np.asarray(truth.sigma_a), rtol=0.005)
        np.testing.assert_allclose(result.sigma_s[k], np.asarray(truth.sigma_s), rtol=0.005)


@pytest.mark.slow
def test_batch_fit_sharded_over_two_devices(tmp_path):
    script = textwrap.dedent(
        """
        import numpy as np, bssrdf_jax as bj, data_synth, fitting
        prep = bj.prepare(data_synth.scenes.cube(size=24), eta=1.3, n_samples=1024, n_single_nodes=4,
                          progress=False)
        base = bj.Material((0.02, 0.08, 0.3), (1.2, 1.5, 2.0), 0.0, 1.3)
        truths = [bj.Material(np.asarray(base.sigma_a) * k, np.asarray(base.sigma_s) * (2 - k), 0.0, 1.3)
                  for k in (0.7, 1.0, 1.3, 1.6)]
        images = np.stack([np.asarray(bj.render(prep, m)) for m in truths])
        r = fitting.fit_batch(images, prep)
        truth = np.stack([np.concatenate([m.sigma_a, m.sigma_s]) for m in truths])
        np.savez(OUT, fitted=np.concatenate([r.sigma_a, r.sigma_s], 1), truth=truth, converged=r.converged)
        print(r.devices)
        """
    )
    results = {}
    for devices in (1, 2):
        out = tmp_path / f"{devices}.npz"
        stdout = run_with_host_devices(script.replace("OUT", repr(str(out))), devices)
        assert stdout.split()[-1] == str(devices)  # the batch was sharded over both devices
        results[devices] = np.load(out)
    for run in results.values():
        assert np.all(run["converged"])
        np.testing.assert_allclose(run["fitted"], run["truth"], rtol=0.005)
    np.testing.assert_allclose(results[2]["fitted"], results[1]["fitted"], rtol=1e-4)


def test_direct_and_tabulated_single_scattering_fit_alike(cube):
    _, prepared, clean = cube
    tabulated = fitting.fit(clean, prepared)
    direct = fitting.fit(clean, prepared, single_intervals=None)
    # the table's error (~1e-4 of the single-scattered light, test_single_table.py) moves the
    # optimum far less than the fit's 0.5% tolerance
    np.testing.assert_allclose(_rel(tabulated.material, TRUTH), _rel(direct.material, TRUTH), atol=1e-3)
    with pytest.raises(ValueError, match="single_intervals"):
        fitting.fit(clean, prepared, single_intervals=1)


def test_bad_inputs(cube):
    _, prepared, clean = cube
    with pytest.raises(ValueError, match="prepared scene renders"):
        fitting.fit(clean[:20], prepared)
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
        fitting.fit(clean, prepared, solver="adam")
    with pytest.raises(ValueError, match="2 targets but 3"):
        fitting.fit([clean, clean], [prepared] * 3)


def test_fits_of_nearby_seeds_retrace_disjoint_tables():
    """A fit of seed s re-traces its table error's tables at retrace_seed(s) + j, j = 1..N-1:
    fits of consecutive seeds (a calibration's targets) share none of them (they shared N - 2
    when the re-traces were offset from s), and none is another fit's own seed."""
    from fitting._renderer_error import retrace_seed

    n_tables, seeds = 16, range(200)
    used = [set(retrace_seed(s) + j for j in range(1, n_tables)) for s in seeds]
    everything = set().union(*used)
    assert len(everything) == sum(len(u) for u in used)  # pairwise disjoint
    assert everything.isdisjoint(seeds)
    assert all(0 <= retrace_seed(s) < 2**31 - n_tables for s in seeds)
