"""Renderer: gradients, convergence, accelerated vs exact, planar closed form, edges, bad scenes."""

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import assert_coefficient_gradients, run_with_host_devices

import bssrdf_jax as bj
from bssrdf_jax import optics


def cube_scene(size=64, light=(0.0, -1.0, 0.0), extent=20.0):
    mesh = trimesh.creation.box(extents=(extent, extent, extent))
    camera = bj.Camera(
        origin=(45, 35, 55), target=(0, 0, 0), up=(0, 1, 0), fov_deg=38, width=size, height=size
    )
    return bj.Scene(mesh, camera, [bj.DirectionalLight(direction=light, irradiance=(1.0, 1.0, 1.0))])


@pytest.fixture(scope="module")
def marble_cube():
    m = bj.materials.get("marble")
    return m, bj.prepare(cube_scene(32), eta=float(m.eta), n_samples=4096, progress=False)


def test_render_shape_dtype_and_mask(marble_cube):
    m, prep = marble_cube
    img = bj.render(prep, m)
    assert img.shape == (32, 32, 3) and img.dtype == jnp.float32
    img = np.asarray(img)
    assert np.all(np.isfinite(img)) and np.all(img >= 0)
    assert np.all(img[~prep.mask] == 0) and np.all(img[prep.mask].sum(-1) > 0)


@pytest.mark.slow
def test_binned_matches_exact():
    m = bj.materials.get("marble")
    # 65,536 samples: the bins' reference layout (64 bins from the near field to the diameter)
    prep = bj.prepare(cube_scene(48), eta=float(m.eta), n_samples=65536, single=False, progress=False)
    binned = np.asarray(bj.render(prep, m, terms=("diffusion",)))[prep.mask]
    exact = np.asarray(bj.render(prep, m, terms=("diffusion",), mode="exact"))[prep.mask]
    rel = np.abs(binned - exact) / np.maximum(exact, 1e-3 * exact.max())
    # stated tolerance of the accelerated mode with the default 64 bins
    assert np.mean(rel) < 0.005
    assert np.percentile(rel, 99) < 0.03


def test_bin_layout_does_not_depend_on_the_sample_count():
    """The bins are fixed by the geometry: two sample counts share every edge above the larger
    near-field radius (so they share the binning error), and the finer one has more bins."""
    scene = cube_scene(16)
    coarse, fine = (
        bj.prepare(scene, eta=1.3, n_samples=n, single=False, progress=False) for n in (16384, 262144)
    )
    assert fine.near_radius == pytest.approx(coarse.near_radius / 4)
    a, b = np.asarray(coarse.bin_edges, np.float64), np.asarray(fine.bin_edges, np.float64)
    shared = a[a > 1.5 * coarse.near_radius]
    assert len(shared) > 40 and len(b) > len(a)
    np.testing.assert_allclose(b[-len(shared) :], shared, rtol=1e-6)
    ratios = b[3:] / b[2:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-5)  # one log step throughout


def test_terms_add_up(marble_cube):
    m, prep = marble_cube
    full = bj.render(prep, m)
    parts = bj.render(prep, m, terms=("diffusion",)) + bj.render(prep, m, terms=("single",))
    np.testing.assert_allclose(np.asarray(full), np.asarray(parts), rtol=1e-5, atol=1e-7)


def test_edges_no_brighter_than_faces():
    # light from above: the top face is lit, the sides are not.  Walk down the image column
    # through the cube's front edge: the top-face pixels next to the edge must not outshine the
    # top face's interior (the seed's "extremely white" edge artefact).
    m = bj.materials.get("marble")
    mesh = trimesh.creation.box(extents=(20, 20, 20))
    cam = bj.Camera(origin=(0, 40, 45), target=(0, 0, 0), up=(0, 1, 0), fov_deg=40, width=64, height=64)
    scene = bj.Scene(mesh, cam, [bj.DirectionalLight((0, -1, 0), (1, 1, 1))])
    prep = bj.prepare(scene, eta=1.5, n_samples=16384, progress=False)
    img = np.asarray(bj.render(prep, m)).sum(-1)
    column = img[:, 32]
    covered = np.flatnonzero(prep.mask[:, 32])
    # the top face is above the edge; find the edge as the largest drop between neighbours
    drop = np.argmax(column[covered[:-1]] - column[covered[1:]])
    top = column[covered[: drop + 1]]
    side = column[covered[drop + 1 :]]
    assert top.size > 8 and side.size > 8
    interior = np.median(top[: top.size // 2])
    assert np.max(top[-3:]) <= 1.02 * interior
    assert np.max(side[:3]) <= interior


def slab_scene(theta_deg, size=24):
    mesh = trimesh.creation.box(extents=(40.0, 40.0, 10.0))
    direction = np.array([np.sin(np.radians(theta_deg)), 0.0, -np.cos(np.radians(theta_deg))])
    cam = bj.Camera(origin=(0, -12, 40), target=(0, 0, 5), up=(0, 1, 0), fov_deg=8, width=size, height=size)
    return bj.Scene(mesh, cam, [bj.DirectionalLight(direction, (2.0, 2.0, 2.0))])


@pytest.fixture(scope="module")
def slab_prepared():
    return bj.prepare(slab_scene(30.0), eta=1.3, n_samples=65536, progress=False)


def _outside_diffuse_transmittance(eta):
    """1 - F_dr,out = int_0^1 2 mu T(mu) d mu over the outside cosine (numpy trapezoid)."""
    mu = np.linspace(0.0, 1.0, 200001)
    return np.trapezoid(2 * mu * (1 - np.asarray(optics.fresnel_reflectance(mu, eta), np.float64)), mu)


@pytest.mark.parametrize("model", ["jensen2001", "better_dipole", "pbd"])
def test_flat_slab_diffusion_matches_planar_total(slab_prepared, model):
    """Away from its edges a slab renders to the model's total reflectance (all models)."""
    theta, eta, e_perp = 30.0, 1.3, 2.0
    m = bj.Material(sigma_a=(0.3, 0.6, 1.2), sigma_s=(3.0, 4.0, 5.0), g=0.3, eta=eta)
    prep = slab_prepared
    diffusion = np.asarray(bj.render(prep, m, terms=("diffusion",), model=model))[prep.mask].mean(0)
    cos_i = np.cos(np.radians(theta))
    origin, target = np.array([0, -12, 40.0]), np.array([0, 0, 5.0])
    cos_o = ((origin - target) / np.linalg.norm(origin - target))[2]
    t_i = 1 - float(optics.fresnel_reflectance(cos_i, eta))
    t_o = 1 - float(optics.fresnel_reflectance(cos_o, eta))
    if model == "jensen2001":
        total, exit_norm = np.asarray(bj.profiles.total_reflectance(m)), 1.0
    else:
        orders = "multiple" if model == "pbd" else "all"
        total = np.asarray(bj.profiles.reflectance(m, model, orders))
        exit_norm = 1.0 / _outside_diffuse_transmittance(eta)
    expected = t_o / np.pi * exit_norm * total * t_i * e_perp * cos_i
    np.testing.assert_allclose(diffusion, expected, rtol=0.02)


def test_flat_slab_matches_planar_closed_form(slab_prepared):
    theta = 30.0
    m = bj.Material(sigma_a=(0.3, 0.6, 1.2), sigma_s=(3.0, 4.0, 5.0), g=0.3, eta=1.3)
    prep = slab_prepared
    diffusion = np.asarray(bj.render(prep, m, terms=("diffusion",), model="jensen2001"))[prep.mask].mean(0)
    single_img = np.asarray(bj.render(prep, m, terms=("single",)))[prep.mask].mean(0)

    # independent planar expectation (numpy): top face z = 5, normal +z
    eta, e_perp = 1.3, 2.0
    cos_i = np.cos(np.radians(theta))
    origin, target = np.array([0, -12, 40.0]), np.array([0, 0, 5.0])
    view = (origin - target) / np.linalg.norm(origin - target)
    cos_o = view[2]
    t_i = 1 - float(optics.fresnel_reflectance(cos_i, eta))
    t_o = 1 - float(optics.fresnel_reflectance(cos_o, eta))
    expected_diffusion = t_o / np.pi * np.asarray(bj.profiles.total_reflectance(m)) * t_i * e_perp * cos_i
    np.testing.assert_allclose(diffusion, expected_diffusion, rtol=0.02)

    cos_i_in = np.sqrt(1 - (1 - cos_i**2) / eta**2)
    cos_o_in = np.sqrt(1 - (1 - cos_o**2) / eta**2)
    light_in = np.array([np.sqrt(1 - cos_i_in**2), 0.0, -cos_i_in])
    view_in = np.array([view[0] / eta, view[1] / eta, cos_o_in])  # towards the camera, inside
    mu = light_in @ view_in
    g = 0.3
    phase = (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * mu) ** 1.5)
    albedo = np.asarray(m.albedo)
    expected_single = albedo * t_i * t_o * phase * e_perp * cos_i / (eta**2 * (cos_i_in + cos_o_in))
    np.testing.assert_allclose(single_img, expected_single, rtol=0.01)


@pytest.mark.slow
def test_convergence_with_samples():
    m = bj.materials.get("skin1")
    scene = cube_scene(24)
    ref = bj.prepare(scene, eta=1.3, n_samples=65536, seed=99, progress=False)
    mask = ref.mask
    reference = np.asarray(bj.render(ref, m, terms=("diffusion",)))[mask]
    errors = []
    for n in (1024, 4096, 16384):
        prep = bj.prepare(scene, eta=1.3, n_samples=n, seed=1, progress=False)
        img = np.asarray(bj.render(prep, m, terms=("diffusion",)))[mask]
        errors.append(np.sqrt(np.mean((img - reference) ** 2)) / np.sqrt(np.mean(reference**2)))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.5 * errors[0]


def _small_sphere_prepared():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    cam = bj.Camera(origin=(0, 0, 20), target=(0, 0, 0), up=(0, 1, 0), fov_deg=35, width=12, height=12)
    scene = bj.Scene(
        mesh,
        cam,
        [bj.DirectionalLight((0.3, -1, -0.5), (1, 1, 1)), bj.PointLight((10, 10, 10), (50, 50, 50))],
    )
    return bj.prepare(scene, eta=1.3, n_samples=1024, n_bins=24, n_single_nodes=6, chunk=16, progress=False)


@pytest.mark.parametrize("mode", ["binned", pytest.param("exact", marks=pytest.mark.slow)])
def test_pixel_gradients_match_finite_differences(mode, x64):
    prep = _small_sphere_prepared()
    sigma_a = np.array([0.05, 0.2, 0.6])
    sigma_s = np.array([2.0, 1.5, 1.0])

    def pixel_sum(sa, ss):
        m = bj.Material(sa, ss, g=0.2, eta=1.3)  # a g without a shipped table: pbd
        img = bj.render(prep, m, mode=mode, chunk=16, model="pbd")
        weights = jnp.linspace(0.5, 1.5, img.size).reshape(img.shape)
        return jnp.sum(weights * img)

    assert_coefficient_gradients(pixel_sum, sigma_a, sigma_s)


@pytest.mark.slow
def test_jacfwd_and_vmap_over_materials(marble_cube):
    m, prep = marble_cube

    def mean_pixel(sa):
        return jnp.mean(bj.render_pixels(prep, bj.Material(sa, m.sigma_s, m.g, m.eta)), axis=0)

    jac = jax.jit(jax.jacfwd(mean_pixel))(m.sigma_a)
    assert jac.shape == (3, 3) and np.all(np.isfinite(np.asarray(jac)))
    assert np.all(np.diag(np.asarray(jac)) < 0)  # more absorption, darker
    batch = jnp.stack([m.sigma_a, 2 * m.sigma_a])
    out = jax.jit(jax.vmap(mean_pixel))(batch)
    assert out.shape == (2, 3) and np.all(np.asarray(out[1]) < np.asarray(out[0]))


def test_eta_mismatch_rejected(marble_cube):
    _, prep = marble_cube
    with pytest.raises(ValueError, match="prepared with"):
        bj.render(prep, bj.materials.get("skin1"))
    with pytest.raises(ValueError, match="terms must be drawn"):
        bj.render(prep, bj.materials.get("marble"), terms=("diffuse",))


def test_bad_scenes():
    box = trimesh.creation.box(extents=(10, 10, 10))
    cam = bj.Camera(origin=(0, 0, 30), target=(0, 0, 0), up=(0, 1, 0), fov_deg=40, width=8, height=8)
    light = bj.DirectionalLight((0, 0, -1), (1, 1, 1))
    open_box = box.copy()
    open_box.update_faces(np.arange(len(box.faces)) != 0)
    with pytest.raises(ValueError, match="1 open edges|3 open edges"):
        bj.Scene(open_box, cam, [light])
    inside = bj.Camera(origin=(0, 0, 0), target=(0, 0, -1), up=(0, 1, 0), fov_deg=40, width=8, height=8)
    with pytest.raises(ValueError, match="inside the mesh"):
        bj.Scene(box, inside, [light])
    with pytest.raises(ValueError, match="at least one light"):
        bj.Scene(box, cam, [])
    away = bj.Camera(origin=(0, 0, 30), target=(0, 0, 60), up=(0, 1, 0), fov_deg=40, width=8, height=8)
    with pytest.raises(ValueError, match="sees nothing"):
        bj.prepare(bj.Scene(box, away, [light]), eta=1.3, progress=False)
    with pytest.raises(ValueError, match="fov_deg"):
        bj.Camera(origin=(0, 0, 30), target=(0, 0, 0), up=(0, 1, 0), fov_deg=190, width=8, height=8)
    with pytest.raises(ValueError, match="irradiance"):
        bj.DirectionalLight((0, 0, -1), (-1, 1, 1))


@pytest.mark.slow
def test_two_devices_match_one(tmp_path):
    script = textwrap.dedent(
        """
        import numpy as np, trimesh, jax, bssrdf_jax as bj
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
        cam = bj.Camera(origin=(0, 0, 20), target=(0, 0, 0), up=(0, 1, 0), fov_deg=35, width=16, height=16)
        scene = bj.Scene(mesh, cam, [bj.DirectionalLight((0.3, -1, -0.5), (1, 1, 1))])
        prep = bj.prepare(scene, eta=1.3, n_samples=2048, chunk=16, progress=False)
        m = bj.materials.get("skin1")
        out = [np.asarray(bj.render(prep, m, mode=mode, chunk=16)) for mode in ("binned", "exact")]
        np.save(OUT, np.stack(out))
        print(len(jax.devices()), prep.position.sharding)
        """
    )
    results = {}
    for devices in (1, 2):
        out = tmp_path / f"{devices}.npy"
        stdout = run_with_host_devices(script.replace("OUT", repr(str(out))), devices, timeout=300)
        assert stdout.split()[0] == str(devices)
        results[devices] = np.load(out)
    np.testing.assert_allclose(results[2], results[1], rtol=1e-5, atol=1e-8)


def _histogram_brute_force(pixels, samples, power, edges):
    """Every pixel-sample distance binned by searchsorted (float64 numpy): the reference."""
    out = np.zeros((len(pixels), len(edges) - 1, 3))
    for p, x in enumerate(pixels):
        d = np.linalg.norm(samples - x, axis=1)
        b = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, len(edges) - 2)
        for c in range(3):
            out[p, :, c] = np.bincount(b, weights=power[:, c], minlength=len(edges) - 1)
    return out


@pytest.mark.parametrize("layout", ["log", "irregular", "narrow"])
def test_radial_histogram_bins_every_pair_exactly(layout):
    """radial_histogram (octree, table lookup of bins, branch-free leaves) against numpy's
    searchsorted over every pair, on a clumped 3-D point cloud: bins log-spaced, irregular, and so
    narrow that one lookup slot holds several edges; a pixel on a sample (distance 0) and samples
    beyond the last edge (the open bin) included."""
    from bssrdf_jax.scene._histogram import RadialBins, radial_histogram

    rng = np.random.default_rng(7)
    centre = np.array([0.3, -0.2, 0.1])
    directions = rng.normal(size=(400, 3))
    shell = centre + directions / np.linalg.norm(directions, axis=1, keepdims=True) * rng.uniform(
        1.0, 1.0003, (400, 1)
    )
    samples = np.concatenate([rng.normal(size=(3000, 3)) * 4.0, rng.normal(size=(2000, 3)) * 0.05, shell])
    power = rng.random((len(samples), 3))
    pixels = np.concatenate([samples[:3], [centre], rng.normal(size=(60, 3)) * 3.0])
    if layout == "log":
        bins = RadialBins(0.02, 12.0, 40)
    elif layout == "irregular":
        bins = RadialBins.from_edges(np.concatenate([[0.0], np.sort(rng.uniform(0.01, 15.0, 30))]))
    else:
        bins = RadialBins.from_edges(np.concatenate([[0.0], 1.0 + np.cumsum(np.full(300, 1e-6)), [2.0, 9.0]]))
    ours, disk = radial_histogram(pixels, samples, power, bins, chunk=17, return_disk_count=True)
    # the histogram is exact for the samples and powers as stored (float32)
    samples, power = (a.astype(np.float32).astype(np.float64) for a in (samples, power))
    reference = _histogram_brute_force(pixels, samples, power, bins.edges)
    np.testing.assert_allclose(ours, reference, rtol=1e-12, atol=1e-12)
    inside = np.linalg.norm(samples[None] - pixels[:, None], axis=-1) < bins.edges[1]
    np.testing.assert_array_equal(disk, inside.sum(1))


@pytest.mark.parametrize("scene_name", ["cube", "torus"])
def test_tree_histogram_equals_brute_force(scene_name):
    """The octree histogram of prepare against every distance binned (exact up to float rounding
    at the bin edges: a sample within 1e-9 of an edge may land on either side)."""
    import data_synth

    scene = data_synth.scenes.get(scene_name, size=24)
    prep = bj.prepare(scene, eta=1.3, n_samples=8192, single=False, progress=False)
    n = prep.n_pixels
    pixels = np.asarray(prep.position, np.float64)[:n]
    samples = np.asarray(prep.sample_position, np.float64)
    power = np.asarray(prep.sample_power, np.float64)
    edges = np.asarray(prep.bin_edges, np.float64)
    ours = np.moveaxis(np.asarray(prep.histogram, np.float64), 0, -1)[:n]
    reference = _histogram_brute_force(pixels, samples, power, edges)
    # bin 0 is the near field's control variate: E_o pi r^2 + sum over the disk of (E_i - E_o) dA
    area = scene.mesh.area / len(samples)
    count = _histogram_brute_force(pixels, samples, np.ones_like(power), edges)[:, 0, :]
    pixel_e = np.asarray(prep.pixel_irradiance, np.float64)[:n]
    reference[:, 0, :] += pixel_e * (np.pi * prep.near_radius**2 - area * count)
    np.testing.assert_allclose(ours[:, 1:].sum(1), reference[:, 1:].sum(1), rtol=1e-5)  # each sample once
    np.testing.assert_allclose(ours[:, 0], reference[:, 0], rtol=1e-5, atol=1e-6 * np.abs(reference).max())
    moved = np.abs(ours - reference) > 1e-6 * np.abs(reference).max()
    # float32 storage and edges: only boundary samples may move, one sample's power at a time
    assert moved.mean() < 1e-3
    assert np.abs(ours - reference).max() <= 1.01 * power.max(0).max()


def test_preparations_differing_in_seed_share_compiled_functions():
    """The sample seed is data: a second preparation of one scene with other samples reuses the
    traced render (as a static setting every seed compiled anew: 7 s per fit measured)."""
    scene = cube_scene(12)
    m = bj.materials.get("marble")
    first, second = (
        bj.prepare(scene, eta=1.5, n_samples=1024, seed=s, n_single_nodes=2, progress=False) for s in (1, 2)
    )
    assert first.settings_dict()["seed"] == 1 and second.settings_dict()["seed"] == 2
    traces = []

    def render(prepared):
        traces.append(1)
        return bj.render_pixels(prepared, m)

    jitted = jax.jit(render)
    a, b = np.asarray(jitted(first)), np.asarray(jitted(second))
    assert len(traces) == 1
    assert not np.allclose(a, b)  # other samples, other image


def test_ray_casting_split_across_threads_equals_one_call():
    """first_hit / occluded split large batches across threads: the same answers as one call."""
    import data_synth
    from bssrdf_jax.scene import _geometry

    mesh = data_synth.scenes.mesh("torus")
    rng = np.random.default_rng(3)
    n = 4 * _geometry._MIN_RAYS_PER_THREAD + 17
    origins = rng.uniform(-15, 15, (n, 3))
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    hit, t, faces = _geometry.first_hit(mesh, origins, directions)
    np.testing.assert_array_equal(faces, mesh.ray.intersects_first(origins, directions))
    assert 0.05 < hit.mean() < 0.95  # both outcomes are exercised
    np.testing.assert_array_equal(
        _geometry.occluded(mesh, origins, directions), mesh.ray.intersects_any(origins, directions)
    )


def test_relieve_memory_maps_clears_compiled_programs_and_their_maps():
    """Under the limit it does nothing; at it (share 0), JAX's own cache of a jitted function
    empties and the process's memory maps (counted in /proc) fall by what those programs mapped."""
    import gc
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("memory maps are counted in /proc")

    def maps():
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)

    add = jax.jit(lambda x: x * 2.0 + 1.0)
    assert not bj.relieve_memory_maps(share=1e9)
    gc.collect()
    before = maps()
    for n in range(1, 41):  # 40 programs, one per shape
        add(jnp.ones(n))
    assert add._cache_size() == 40
    grown = maps()
    assert bj.relieve_memory_maps(share=0.0)
    assert add._cache_size() == 0
    assert maps() < grown - 0.5 * (grown - before)  # at least half of what the programs mapped is gone
