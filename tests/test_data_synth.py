"""data_synth: noise models, target files, conventions shared with the reference renderer."""

import json

import numpy as np
import pytest
import trimesh

import bssrdf_jax as bj
import data_synth
from data_synth import NoiseModel, load_target, make_target, parse_noise, save_target


def test_noise_statistics():
    rng = np.random.default_rng(0)
    clean = np.array([0.05, 0.5, 2.0])
    draws = 200_000
    for model in (NoiseModel("gaussian", read_std=0.01), NoiseModel("shot", photons=1e3, read_std=0.002)):
        samples = model.sample(np.broadcast_to(clean, (draws, 3)), rng)
        expected_std = model.std(clean)
        # mean within 4 standard errors, variance within 2%
        np.testing.assert_array_less(np.abs(samples.mean(0) - clean), 4 * expected_std / np.sqrt(draws))
        np.testing.assert_allclose(samples.var(0), expected_std**2, rtol=0.02)
    np.testing.assert_allclose(NoiseModel("shot", photons=1e3).std(clean), np.sqrt(clean / 1e3))
    assert np.all(NoiseModel().sample(clean, rng) == clean)


def test_shot_noise_std_is_floored_at_one_count():
    """Below one expected photon a pixel reads 0 or 1 counts: its error is one count, not
    sqrt(counts) (which would give a zero reading of a 1e-30 signal a weight of 1e15)."""
    model = NoiseModel("shot", photons=1e4)
    clean = np.array([0.0, 1e-30, 2e-5, 1e-4, 1e-2])
    np.testing.assert_allclose(model.std(clean), [1e-4, 1e-4, 1e-4, 1e-4, 1e-3])
    draws = model.sample(np.broadcast_to(clean[:4], (100_000, 4)), np.random.default_rng(1))
    # Poisson(0.2 counts): P(count >= 3) = 0.1%, so 99.9% of readings lie within 2 stds (2 counts)
    assert np.mean(np.abs(draws[:, 2] - clean[2]) <= 2 * model.std(clean)[2]) > 0.98
    assert np.all(draws[:, :2] == 0)


def test_floored_pixels_average_their_poisson_variance_not_one():
    """Where the std is the one-count floor, a squared weighted residual averages lambda (the
    Poisson variance, in counts) instead of 1: why a chi^2 test must leave those pixels out."""
    model = NoiseModel("shot", photons=1e4)
    clean = np.array([3e-5, 8e-5, 5e-4, 2e-3])  # 0.3, 0.8, 5 and 20 expected photons
    np.testing.assert_array_equal(model.floored(clean), [True, True, False, False])
    assert not np.any(NoiseModel("gaussian", read_std=0.1).floored(clean))
    draws = model.sample(np.broadcast_to(clean, (400_000, 4)), np.random.default_rng(2))
    mean_square = np.mean(((draws - clean) / model.std(clean)) ** 2, axis=0)
    np.testing.assert_allclose(mean_square, [0.3, 0.8, 1.0, 1.0], rtol=0.02)


def test_parse_noise():
    assert parse_noise("shot:1e4") == NoiseModel("shot", photons=1e4)
    assert parse_noise("shot:1e4:0.01") == NoiseModel("shot", photons=1e4, read_std=0.01)
    assert parse_noise("gaussian:0.1") == NoiseModel("gaussian", read_std=0.1)
    with pytest.raises(ValueError, match="noise must be"):
        parse_noise("poisson")
    with pytest.raises(ValueError, match="photons must be > 0"):
        NoiseModel("shot", photons=-1)


@pytest.fixture(scope="module")
def small_target():
    scene = data_synth.scenes.sphere(size=24)
    return make_target(
        scene,
        bj.materials.get("skin1"),
        noise="shot:1e4",
        seed=5,
        n_samples=4096,
        progress=False,
        scene_spec={"name": "sphere", "kwargs": {"size": 24}},
    )


def test_make_target_is_reproducible(small_target):
    scene = data_synth.scenes.sphere(size=24)
    again = make_target(
        scene, bj.materials.get("skin1"), noise="shot:1e4", seed=5, n_samples=4096, progress=False
    )
    np.testing.assert_array_equal(again.image, small_target.image)
    other = make_target(
        scene, bj.materials.get("skin1"), noise="shot:1e4", seed=6, n_samples=4096, progress=False
    )
    assert not np.array_equal(other.image, small_target.image)
    assert small_target.metadata["settings"]["sample_seed"] != 0  # never the fit's default samples
    assert small_target.mask.sum() > 100 and np.all(small_target.noise_std[small_target.mask] > 0)


def test_save_load_round_trip(small_target, tmp_path):
    save_target(small_target, tmp_path / "t")
    loaded = load_target(tmp_path / "t")
    np.testing.assert_array_equal(loaded.image, small_target.image)
    np.testing.assert_array_equal(loaded.mask, small_target.mask)
    np.testing.assert_array_equal(loaded.noise_std, small_target.noise_std)
    # skin1's blue light dies within the sphere's far side: some pixels expect < 1 photon
    assert 0 < small_target.noise_floored.sum() < small_target.mask.sum()
    np.testing.assert_array_equal(loaded.noise_floored, small_target.noise_floored)
    assert loaded.metadata["material"] == small_target.metadata["material"]
    assert loaded.metadata["scene_spec"] == {"name": "sphere", "kwargs": {"size": 24}}


def test_target_written_before_the_floor_mask_still_loads(small_target, tmp_path):
    """Format bssrdf-target/1 (7 channels, no floor mask) reads with noise_floored None."""
    from bssrdf_jax import io

    stack = np.concatenate(
        [small_target.image, small_target.mask[..., None].astype(np.float32), small_target.noise_std], axis=-1
    )
    io.write_image(tmp_path / "old.exr", stack)
    sidecar = {
        "format": "bssrdf-target/1",
        "shape": list(small_target.image.shape),
        "checksum": float(np.sum(stack, dtype=np.float64)),
        "metadata": {},
    }
    (tmp_path / "old.json").write_text(json.dumps(sidecar))
    loaded = load_target(tmp_path / "old")
    assert loaded.noise_floored is None
    np.testing.assert_array_equal(loaded.noise_std, small_target.noise_std)


def test_mismatched_or_corrupted_sidecar_refused(small_target, tmp_path):
    save_target(small_target, tmp_path / "a")
    other = data_synth.Target(small_target.image * 2, small_target.mask, small_target.noise_std, {})
    save_target(other, tmp_path / "b")
    (tmp_path / "a.json").replace(tmp_path / "c.json")
    (tmp_path / "b.exr").replace(tmp_path / "c.exr")
    with pytest.raises(ValueError, match="does not match its sidecar"):
        load_target(tmp_path / "c")
    (tmp_path / "b.json").write_text("{not json")
    (tmp_path / "a.exr").replace(tmp_path / "b.exr")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_target(tmp_path / "b")
    sidecar = json.loads((tmp_path / "c.json").read_text())
    sidecar["shape"] = [10, 10, 3]
    (tmp_path / "c.json").write_text(json.dumps(sidecar))
    with pytest.raises(ValueError, match="sidecar says"):
        load_target(tmp_path / "c")


def test_scenes_build():
    for name in data_synth.scenes.SCENES:
        scene = data_synth.scenes.get(name, size=16)
        assert isinstance(scene, bj.Scene) and scene.camera.width == 16
    with pytest.raises(KeyError, match="unknown scene"):
        data_synth.scenes.get("teapot")


def _plane_scene(size=32):
    mesh = trimesh.creation.box(extents=(40.0, 40.0, 2.0))
    cam = bj.Camera(origin=(3, -8, 30), target=(0, 0, 1), up=(0, 1, 0), fov_deg=50, width=size, height=size)
    theta = np.radians(35.0)
    return bj.Scene(
        mesh, cam, [bj.DirectionalLight((np.sin(theta), 0.0, -np.cos(theta)), (2.0, 1.0, 0.5))]
    ), theta


def test_lambertian_plane_convention_bssrdf():
    scene, theta = _plane_scene()
    prep = bj.prepare(scene, eta=1.3, n_samples=1024, single=False, progress=False)
    albedo = np.array([0.8, 0.5, 0.2])
    image = np.asarray(bj.render_lambertian(prep, albedo))[prep.mask]
    expected = np.array([2.0, 1.0, 0.5]) * albedo * np.cos(theta) / np.pi
    np.testing.assert_allclose(image, np.broadcast_to(expected, image.shape), rtol=1e-5)


@pytest.mark.mitsuba
def test_lambertian_plane_and_framing_match_mitsuba():
    pytest.importorskip("mitsuba")
    from scipy import ndimage

    scene, theta = _plane_scene()
    albedo = np.array([0.8, 0.5, 0.2])
    reference, _ = data_synth.render_mitsuba(scene, albedo, spp=64, max_depth=2, passes=1)
    prep = bj.prepare(scene, eta=1.3, n_samples=1024, single=False, progress=False)
    ours = np.asarray(bj.render_lambertian(prep, albedo))
    inner = ndimage.binary_erosion(prep.mask, iterations=1)
    expected = np.array([2.0, 1.0, 0.5]) * albedo * np.cos(theta) / np.pi
    # the lit top face: E rho / pi in both (Mitsuba's diffuse BSDF is deterministic here: no noise)
    top = inner & (np.abs(ours[..., 0] - expected[0]) < 1e-6)
    assert top.sum() > 100
    np.testing.assert_allclose(reference[top], np.broadcast_to(expected, reference[top].shape), rtol=1e-3)
    # framing: pixel for pixel, the covered pixels agree except partially covered silhouette pixels
    mitsuba_mask = reference.sum(-1) > 0
    lit = ours.sum(-1) > 0
    disagree = mitsuba_mask != lit
    boundary = (
        prep.mask & ~ndimage.binary_erosion(prep.mask) | ndimage.binary_dilation(prep.mask) & ~prep.mask
    )
    assert np.all(~disagree | boundary)
