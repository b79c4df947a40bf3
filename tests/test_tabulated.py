"""The tabulated exact half-space model: its walk, its albedo reweighting, its accuracy against the
two independent references (adding-doubling totals, the test photon tracer's profiles), its
derivatives, and its refusal of bad table files."""

import csv
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import photon_tracer  # tests/ is on sys.path (rootdir conftest)

import bssrdf_jax as bj
from bssrdf_jax.models import _tabulated as tab
from bssrdf_jax.models._halfspace_mc import albedo_weights, trace_half_space

REFERENCE = Path(__file__).parent / "reference"
# the exact isotropic, index-matched half-space: R = 1 - H(1) sqrt(1 - albedo) (Chandrasekhar)
CHANDRASEKHAR = {0.9: 0.41495, 0.99: 0.75272, 0.999: 0.91285}


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("BSSRDF_JAX_CACHE", str(tmp_path_factory.getbasetemp() / "bssrdf-cache"))


def medium(albedo, g=0.0, eta=1.0):
    return bj.Material(1.0 - albedo, albedo, g, eta)  # sigma_t = 1 mm^-1: lengths in mfp


@pytest.fixture(scope="module")
def matched():
    return bj.models.TabulatedHalfSpace.for_medium(0.0, 1.0, progress=False)


@pytest.mark.slow
def test_albedo_reweighting_equals_a_direct_walk():
    """One walk at albedo 0.9999 reweighted to 0.9 = a walk at 0.9, within Monte Carlo error."""
    n = 60_000
    top = trace_half_space(0.0, 1.3, n, albedo_top=0.9999, seed=1, progress=False)
    direct = trace_half_space(0.0, 1.3, n, albedo_top=0.9, seed=2, progress=False)
    weights = albedo_weights([0.9], 0.9999, top.max_order)[0]
    reweighted = weights @ top.radius_counts / n  # (J + 2,) per unit entering flux
    walked = direct.radius_counts.sum(0) / n
    # totals of orders >= 1 and a few coarse radius groups, each within 4 combined standard errors
    groups = [slice(0, 40), slice(40, 60), slice(60, 98)]
    for cut in [slice(None)] + groups:
        a, b = reweighted[cut].sum(), walked[cut].sum()
        spread = np.sqrt(a * (1 - a) / n + b * (1 - b) / n)
        assert abs(a - b) < 4 * spread, (cut, a, b, spread)


def test_total_reflectance_against_chandrasekhar(matched):
    for albedo, exact in CHANDRASEKHAR.items():
        total = float(bj.profiles.reflectance(medium(albedo), matched)[0])
        assert abs(total / exact - 1) < 2e-3, (albedo, total, exact)
    # a conservative half-space returns all the light: the value the tail is matched to at albedo 1
    np.testing.assert_allclose(float(bj.profiles.reflectance(medium(1.0), matched)[0]), 1.0, atol=2e-3)


def _adding_doubling():
    with open(REFERENCE / "adding_doubling.csv") as handle:
        return {
            (float(r["albedo"]), float(r["g"]), float(r["eta"])): float(r["total_reflectance"])
            for r in csv.DictReader(handle)
        }


@pytest.mark.parametrize(
    "eta", [1.0, pytest.param(1.3, marks=pytest.mark.slow), pytest.param(1.5, marks=pytest.mark.slow)]
)
def test_total_reflectance_against_adding_doubling(eta):
    model = bj.models.TabulatedHalfSpace.for_medium(0.0, eta, progress=False)
    for (albedo, g, e), exact in _adding_doubling().items():
        if g == 0.0 and e == eta and albedo >= 0.3:
            total = float(bj.profiles.reflectance(medium(albedo, 0.0, eta), model)[0])
            assert abs(total / exact - 1) < 0.01, (albedo, eta, total, exact)


@pytest.mark.parametrize(
    "eta", [pytest.param(1.0, marks=pytest.mark.slow), 1.3, pytest.param(1.5, marks=pytest.mark.slow)]
)
def test_radial_profile_against_the_photon_tracer(eta):
    model = bj.models.TabulatedHalfSpace.for_medium(0.0, eta, progress=False)
    mc = dict(np.load(REFERENCE / "mc_profiles.npz"))
    edges = mc["edges"]
    centres = np.sqrt(edges[1:] * edges[:-1])
    areas = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    checked = 0
    for i, (albedo, g, e) in enumerate(mc["configs"]):
        if g != 0.0 or e != eta or albedo < 0.3:
            continue
        m = medium(albedo, 0.0, eta)
        ours = np.asarray(model.bins(jnp.asarray(edges), m))[:, 0] / areas
        ref = mc["profile"][i][1]  # orders >= 2
        # the tracer's error from its counts (Poisson): its 8-batch estimate has only 7 degrees
        # of freedom, and selecting bins by it picks the ones whose error it underestimates
        err = np.sqrt(ref / (float(mc["n_photons"]) * areas))
        good = (err < 0.01 * ref) & (centres >= 0.05) & (centres <= 20)
        if good.any():
            # within 3%, or within four combined standard errors (the table's walk of 10^7
            # photons at the top albedo has about half the tracer's error)
            diff = np.abs(ours[good] - ref[good])
            combined = err[good] * np.sqrt(1 + 0.5**2)
            assert np.all((diff < 0.03 * ref[good]) | (diff < 4 * combined)), (albedo, eta)
            assert np.mean(diff < 0.03 * ref[good]) > 0.97, (albedo, eta)
            checked += int(good.sum())
    assert checked > 50


@pytest.mark.slow
def test_gradients_match_finite_differences(x64):
    """d/d(sigma_a, sigma_s) of disk, profile and total at albedo 0.3, 0.99, 0.9999 (the table's
    top node) and 0.99995 (beyond it: the continuation), float64."""
    model = bj.models.TabulatedHalfSpace.for_medium(0.0, 1.0, progress=False)  # float64 arrays
    radii = jnp.asarray([0.05, 0.5, 5.0])

    @jax.jit
    def f(x):
        m = bj.Material(x[0], x[1], 0.0, 1.0)
        return jnp.concatenate(
            [model.disk(radii, m)[:, 0], model.profile(radii, m)[:, 0], model.total(m)[:1]]
        )

    jacobian = jax.jit(jax.jacfwd(f))
    for albedo, rtol in ((0.3, 1e-5), (0.99, 1e-5), (0.9999, 1e-5), (0.99995, 1e-5)):
        x0 = np.array([1.0 - albedo, albedo]) * 2.0
        jac = np.asarray(jacobian(jnp.asarray(x0)))
        for k in range(2):
            # relative 1e-6 (the profile is the derivative of a C^2 spline: C^1, so a difference
            # at a knot errs by O(h)), but not below 1e-8 absolute (sigma_a is down to 1e-4)
            h = 1e-6 * max(x0[k], 0.01)
            step = np.zeros(2)
            step[k] = h
            fd = (np.asarray(f(jnp.asarray(x0 + step))) - np.asarray(f(jnp.asarray(x0 - step)))) / (2 * h)
            np.testing.assert_allclose(
                jac[:, k], fd, rtol=rtol, atol=1e-9, err_msg=f"albedo {albedo} d/dx{k}"
            )


@pytest.mark.slow
def test_forward_scattering_table_and_gradients(x64):
    """g = 0.9 (a small walk: its derivatives, not its accuracy)."""
    settings = dataclasses.replace(tab.TableSettings(), n_photons=20_000)
    model = bj.models.TabulatedHalfSpace.for_medium(0.9, 1.3, settings, progress=False)
    x0 = np.array([0.02, 2.0])

    @jax.jit
    def f(x):
        m = bj.Material(x[0], x[1], 0.9, 1.3)
        return jnp.concatenate([model.disk(jnp.asarray([0.3, 3.0]), m)[:, 0], model.total(m)[:1]])

    jac = np.asarray(jax.jit(jax.jacfwd(f))(jnp.asarray(x0)))
    for k in range(2):
        step = np.zeros(2)
        step[k] = 1e-6 * x0[k]
        fd = (np.asarray(f(jnp.asarray(x0 + step))) - np.asarray(f(jnp.asarray(x0 - step)))) / (2 * step[k])
        np.testing.assert_allclose(jac[:, k], fd, rtol=1e-5, atol=1e-10)
    with pytest.raises(ValueError, match="table is for g = 0.9"):
        model.disk(1.0, bj.Material(0.02, 2.0, 0.0, 1.3))


@pytest.mark.slow
def test_bad_table_files_are_refused_and_regenerated(tmp_path, monkeypatch):
    monkeypatch.setenv("BSSRDF_JAX_CACHE", str(tmp_path))
    settings = dataclasses.replace(tab.TableSettings(), n_photons=5_000, n_albedos=8, n_radius=24)
    first = tab.half_space_table(0.3, 1.2, settings, progress=False)
    path = tab.table_path(0.3, 1.2, settings)
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(ValueError, match="cannot be read"):
        tab.load_table(path, settings.key(0.3, 1.2))
    with pytest.warns(UserWarning, match="regenerating"):
        again = tab.half_space_table(0.3, 1.2, settings, progress=False)
    np.testing.assert_array_equal(again["u_nodes"], first["u_nodes"])
    with pytest.raises(ValueError, match="was made for"):
        tab.load_table(path, settings.key(0.3, 1.25))  # another key


@pytest.mark.slow
def test_renderer_bins_in_one_evaluation_and_exit_interpolation(matched):
    """The renderer's disk-and-bins call (one evaluation of C, its continuations as branches)
    equals the separate disk and bins, inside the grid, above its top albedo (sigma_a = 0) and
    beyond its last radius; the reduced exit-shape basis keeps the shapes within its tolerance;
    the exit-shape gather equals numpy's linear interpolation."""
    edges = jnp.asarray(np.concatenate([[0.3], np.geomspace(0.5, 3e3, 40)]))  # mm: past 1e3 mfp
    for sigma_a in ((0.02, 0.2, 0.6), (0.0, 1e-6, 0.3), (0.0, 0.0, 0.0)):
        material = bj.Material(sigma_a, (1.0, 1.0, 1.0), 0.0, 1.0)
        fused = np.asarray(matched.disk_and_bins(0.3, edges, material))
        separate = np.concatenate(
            [np.asarray(matched.disk(0.3, material))[None], np.asarray(matched.bins(edges, material))]
        )
        np.testing.assert_allclose(fused, separate, rtol=1e-6, atol=1e-12)
        # at albedo 1 the continuation's C dips by ~3e-5 of the total near 800 mfp (found here)
        assert np.all(np.isfinite(fused)) and np.all(fused >= -1e-4 * fused.sum(0))
    # the exit shape in its reduced basis against all M hat coefficients (exit_tolerance = 0)
    full = bj.models.TabulatedHalfSpace.for_medium(0.0, 1.0, progress=False, exit_tolerance=0.0)
    basis = np.asarray(matched.exit_shape_basis())
    assert basis.shape[0] < len(bj.models.EXIT_NODES) and full.exit_shape_error < 1e-9
    np.testing.assert_allclose(basis @ basis.T, np.eye(basis.shape[0]), atol=1e-5)
    assert matched.exit_shape_error <= tab.EXIT_TOLERANCE
    for albedo in (0.3, 0.9, 0.99, 0.9999):
        reduced, exact = (np.asarray(m.exit_shape(medium(albedo))) for m in (matched, full))
        assert np.max(np.abs(reduced / exact - 1)) < 2 * tab.EXIT_TOLERANCE, albedo
    with pytest.raises(ValueError, match="exit_tolerance"):
        bj.models.TabulatedHalfSpace.for_medium(0.0, 1.0, progress=False, exit_tolerance=1.0)
    shape = jnp.asarray(np.random.default_rng(3).uniform(0.5, 1.5, (3, len(bj.models.EXIT_NODES))))
    cosines = np.concatenate([[0.0, 1.0], bj.models.EXIT_NODES, np.random.default_rng(4).uniform(0, 1, 50)])
    got = np.asarray(bj.models._base.exit_interpolate(jnp.asarray(cosines), shape))
    for c in range(3):
        expected = np.interp(cosines, bj.models.EXIT_NODES, np.asarray(shape[c]))
        np.testing.assert_allclose(got[c], expected, rtol=1e-6)


@pytest.mark.slow
def test_renders_linearises_and_fits_like_the_other_models():
    """The model through the renderer (binned = exact), its linear form (exit-shape blocks
    included) and a fit of an own-model target of the index-matched cube."""
    import data_synth
    import fitting

    scene = data_synth.scenes.cube(size=32)
    # 65,536 samples: the bins' reference layout, where the binned-vs-exact bounds are stated
    prepared = bj.prepare(scene, eta=1.0, n_samples=65536, n_single_nodes=8, progress=False)
    truth = bj.Material((0.02, 0.08, 0.3), (1.2, 1.5, 2.0), 0.0, 1.0)
    model = bj.models.resolve_model("tabulated").for_material(truth)
    assert model.exit_shape(truth).shape == (3, len(bj.models.EXIT_NODES))
    binned = np.asarray(bj.render(prepared, truth, model=model))
    exact = np.asarray(bj.render(prepared, truth, model=model, mode="exact"))
    b, e = binned[prepared.mask], exact[prepared.mask]
    rel = np.abs(b - e) / np.maximum(e, 1e-3 * e.max())  # the renderer's stated binned-vs-exact bounds
    assert np.mean(rel) < 0.005 and np.percentile(rel, 99) < 0.03
    table = bj.tabulate_single_scattering(prepared, 0.0, 32)
    form = bj.linear_form(prepared, model, single_table=table)
    np.testing.assert_allclose(
        np.asarray(bj.evaluate_linear(form, truth)),
        np.asarray(bj.render_pixels(prepared, truth, model=model, single_table=table)),
        rtol=2e-5,
        atol=1e-6 * binned.max(),
    )
    init = bj.Material(np.asarray(truth.sigma_a) * 1.5, np.asarray(truth.sigma_s) / 1.5, 0.0, 1.0)
    result = fitting.fit(binned, prepared, init=init, model="tabulated")
    assert result.model.name == "tabulated"
    np.testing.assert_allclose(np.asarray(result.material.sigma_a), np.asarray(truth.sigma_a), rtol=5e-3)
    np.testing.assert_allclose(np.asarray(result.material.sigma_s), np.asarray(truth.sigma_s), rtol=5e-3)


@pytest.mark.slow
def test_albedo_ladder_averages_cheaper_walks_in(tmp_path, monkeypatch):
    """The ladder's walks at top albedos 0.99 and 0.9 cut the table's error below them, and the
    averaged totals still agree with adding-doubling (the independent reference) within it."""
    monkeypatch.setenv("BSSRDF_JAX_CACHE", str(tmp_path))
    # 40 albedo nodes: not the shipped table's key
    settings = dataclasses.replace(tab.TableSettings(), n_photons=20_000, n_albedos=40)
    table = tab.half_space_table(0.0, 1.3, settings, progress=False)
    deep = tab.load_table(tab.table_path(0.0, 1.3, settings), settings.key(0.0, 1.3))
    albedos = 1.0 - table["u_nodes"] ** 2
    np.testing.assert_allclose(table["ladder_tops"], [0.99, 0.9])
    np.testing.assert_array_equal(table["ladder_photons"], [80_000, 400_000])
    # above 0.99 only the deep walk covers a node; below 0.9, every walk
    above = albedos > 0.99
    np.testing.assert_array_equal(table["ladder_weights"][0, above], 1.0)
    np.testing.assert_array_equal(table["total"][above], deep["total"][above])
    below = albedos < 0.9
    assert np.all(table["ladder_weights"][:, below] > 0)
    gain = deep["total_stderr"][below] / table["total_stderr"][below]
    assert np.all(gain > 3.0), gain.min()  # 21x the photons, most of them cheap ones
    model = bj.models.TabulatedHalfSpace.for_medium(0.0, 1.3, settings, progress=False)
    single = bj.profiles.reflectance
    for (albedo, g, eta), exact in _adding_doubling().items():
        if g == 0.0 and eta == 1.3 and 0.3 <= albedo <= 0.9:
            m = medium(albedo, 0.0, 1.3)
            k = int(np.argmin(np.abs(albedos - albedo)))
            err = table["total_stderr"][k]
            total = float(single(m, model)[0])
            assert abs(total - exact) < 4 * err + 1e-4 * exact, (albedo, total, exact, err)
    with pytest.raises(ValueError, match="albedo_ladder"):
        tab.TableSettings(albedo_ladder=((0.99999, 2.0),))


@pytest.mark.slow
def test_oblique_walk_against_the_photon_tracer():
    """A beam entering at outside cosine 0.5 (60 degrees): the walk's single and multiple totals
    against the independent test tracer's (their difference within 4 combined standard errors)."""
    n = 200_000
    for eta, albedo in ((1.0, 0.9), (1.3, 0.5)):
        walk = trace_half_space(
            0.0, eta, n, albedo_top=albedo, max_order=4096, progress=False, incidence_cosine=0.5
        )
        mine = np.array([walk.radius_counts[1].sum(), walk.radius_counts[2:].sum()]) / n
        _, theirs = photon_tracer.trace(albedo, 0.0, eta, n, np.random.default_rng(5), cos_incidence=0.5)
        theirs = theirs / n
        error = np.sqrt(mine / n + theirs / n)
        assert np.all(np.abs(mine - theirs) < 4 * error), (eta, albedo, mine, theirs, error)
    normal = trace_half_space(0.0, 1.0, n, albedo_top=0.5, max_order=4096, progress=False)
    oblique = trace_half_space(
        0.0, 1.0, n, albedo_top=0.5, max_order=4096, progress=False, incidence_cosine=0.5
    )
    # the effect itself: 60 degrees leaves ~20% more multiply scattered light at albedo 0.5
    assert oblique.radius_counts[2:].sum() > 1.15 * normal.radius_counts[2:].sum()
    with pytest.raises(ValueError, match="incidence_cosine"):
        trace_half_space(0.0, 1.0, 10, incidence_cosine=0.0, progress=False)
    with pytest.raises(ValueError, match="incidence_cosine"):
        tab.TableSettings(incidence_cosine=1.5)


@pytest.mark.slow
def test_incidence_tables_render_light_at_its_entry_angle():
    """The model tabulated over the entry angle, through the renderer: a wide flat box lit at
    outside cosine 0.7 (a node), seen at its centre, where the diffusion term is the half-space
    total.  Its ratio to the normal-incidence table's render equals the independent photon
    tracer's ratio of the multiply scattered totals at 0.7 and at normal incidence (three albedos
    as the channels); exact = binned, the linear form = binned, and bad preparation refused."""
    import trimesh

    mu = 0.7
    mesh = trimesh.creation.box(extents=(60.0, 60.0, 20.0))
    camera = bj.Camera(
        origin=(0, 0, 60.0), target=(0, 0, 10.0), up=(0, 1.0, 0), fov_deg=4.0, width=8, height=8
    )
    light = bj.DirectionalLight(direction=(-np.sqrt(1 - mu**2), 0.0, -mu), irradiance=(1.0, 1.0, 1.0))
    scene = bj.Scene(mesh, camera, (light,))
    settings = dataclasses.replace(tab.TableSettings(), n_photons=50_000)
    model = bj.models.IncidenceTabulatedHalfSpace.for_medium(
        0.0, 1.0, settings, cosines=(1.0, mu), progress=False
    )
    assert model.incidence_nodes == (1.0, mu)
    from bssrdf_jax.scene._prepare import incidence_hats

    hats = incidence_hats(np.array([1.0, 0.85, 0.55, 0.4, 0.05]), (1.0, 0.7, 0.4, 0.1))
    expected = [[1, 0, 0, 0], [0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    np.testing.assert_allclose(hats, expected, atol=1e-12)  # linear between nodes, constant beyond
    with pytest.raises(ValueError, match="prepare the scene with incidence_nodes"):
        bj.render_pixels(
            bj.prepare(scene, eta=1.0, n_samples=1024, progress=False), bj.Material(1, 1, 0, 1), model=model
        )
    with pytest.raises(ValueError, match="incidence_nodes"):
        bj.prepare(scene, eta=1.0, n_samples=1024, progress=False, incidence_nodes=(0.7, 1.0))
    prepared = bj.prepare(scene, eta=1.0, n_samples=16384, progress=False, incidence_nodes=(1.0, mu))
    np.testing.assert_allclose(
        np.asarray(prepared.incidence_histogram.sum(0)), np.asarray(prepared.histogram), rtol=1e-5, atol=1e-6
    )
    albedos = np.array([0.5, 0.9, 0.99])
    material = bj.Material(2.0 * (1 - albedos), 2.0 * albedos, 0.0, 1.0)  # sigma_t = 2 mm^-1
    n = prepared.n_pixels
    oblique = np.asarray(bj.render_pixels(prepared, material, model=model, terms=("diffusion",)))[:n]
    normal = np.asarray(
        bj.render_pixels(prepared, material, model=model.at_incidence(0), terms=("diffusion",))
    )[:n]
    rendered = (oblique / normal).mean(0)
    tables = [
        tab.half_space_table(0.0, 1.0, dataclasses.replace(settings, incidence_cosine=c), progress=False)
        for c in (1.0, mu)
    ]
    photons = 200_000
    for channel, albedo in enumerate(albedos):
        _, at_normal = photon_tracer.trace(
            albedo, 0.0, 1.0, photons, np.random.default_rng(1), cos_incidence=1.0
        )
        _, at_mu = photon_tracer.trace(albedo, 0.0, 1.0, photons, np.random.default_rng(2), cos_incidence=mu)
        expected = at_mu[1] / at_normal[1]
        k = int(np.argmin(np.abs(1 - tables[0]["u_nodes"] ** 2 - albedo)))
        table_rel = [t["total_stderr"][k] / t["total"][k] for t in tables]
        error = expected * np.sqrt(1 / at_mu[1] + 1 / at_normal[1] + sum(r**2 for r in table_rel))
        assert abs(rendered[channel] - expected) < 4 * error, (albedo, rendered[channel], expected, error)
    assert rendered[0] > 1.1  # the effect at albedo 0.5: ~14% more light than normal incidence gives
    exact = np.asarray(bj.render_pixels(prepared, material, model=model, terms=("diffusion",), mode="exact"))[
        :n
    ]
    rel = np.abs(oblique - exact) / exact  # the renderer's stated binned-vs-exact bounds
    assert np.mean(rel) < 0.005 and np.percentile(rel, 99) < 0.03, (np.mean(rel), rel.max())
    form = bj.linear_form(prepared, model, terms=("diffusion",))
    np.testing.assert_allclose(np.asarray(bj.evaluate_linear(form, material))[:n], oblique, rtol=2e-5)
