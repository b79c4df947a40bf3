"""Cross-check against Mitsuba 3 volumetric path tracing (the independent reference renderer)."""

import numpy as np
import pytest
import trimesh
from scipy import ndimage

import bssrdf_jax as bj

mi = pytest.importorskip("mitsuba", reason="needs the reference extra: pip install '.[reference]'")
from data_synth._mitsuba import render_mitsuba  # noqa: E402

pytestmark = pytest.mark.mitsuba
VARIANT = None  # llvm_ad_rgb when a recent libLLVM is found, else scalar_rgb


def test_single_scattering_matches_mitsuba_volpath():
    # volpath with max_depth=2 and an index-matched null boundary: exactly single scattering
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    cam = bj.Camera(origin=(0, 0, 25), target=(0, 0, 0), up=(0, 1, 0), fov_deg=30, width=32, height=32)
    scene = bj.Scene(mesh, cam, [bj.DirectionalLight((0.5, -1, -0.3), (1, 1, 1))])
    m = bj.Material(sigma_a=(0.1, 0.2, 0.4), sigma_s=(0.6, 0.8, 1.0), g=0.3, eta=1.0)
    reference, stderr = render_mitsuba(scene, m, spp=128, max_depth=2, passes=8, seed=3, variant=VARIANT)
    prep = bj.prepare(scene, eta=1.0, n_samples=1024, n_single_nodes=64, progress=False)
    ours = np.asarray(bj.render(prep, m, terms=("single",)))
    # Mitsuba averages each pixel's area (box filter); compare away from the silhouette
    inner = ndimage.binary_erosion(prep.mask, iterations=2)
    assert inner.sum() > 300
    mean_ours, mean_ref = ours[inner].mean(0), reference[inner].mean(0)
    mc_error = np.sqrt((stderr[inner] ** 2).sum(0)) / inner.sum()
    np.testing.assert_array_less(np.abs(mean_ours - mean_ref), 0.005 * mean_ref + 3 * mc_error)
    # pixel by pixel within the Monte Carlo error (median |t| of 7 dof is 0.71)
    z = np.abs(ours - reference)[inner] / np.maximum(stderr[inner], 1e-12)
    assert np.median(z) < 1.0
    assert np.percentile(z, 90) < 2.6


def test_optically_thin_single_scattering_matches_mitsuba():
    """Ketchup's red channel in every channel (sigma_t = 0.24 mm^-1, albedo 0.75) in the 20 mm
    cube: the single-scattered light comes from all along the view chord (optical depth ~5).

    A grey medium on purpose: with ketchup's own RGB (sigma_t 0.24 / 1.04 / 1.48 mm^-1) Mitsuba's
    RGB volpath samples distances for all channels at once, and the thin red channel's estimate
    is heavy-tailed (its pass-to-pass error, ~4% at 4 x 32,768 spp on 32^2 pixels, is what an
    earlier +2.9% disagreement was)."""
    import data_synth

    ketchup = bj.materials.get("ketchup")
    m = bj.Material(float(ketchup.sigma_a[0]), float(ketchup.sigma_s[0]), 0.0, 1.0)
    scene = data_synth.scenes.cube(size=32)
    reference, stderr = render_mitsuba(scene, m, spp=4096, max_depth=2, passes=4, seed=5, variant=VARIANT)
    prep = bj.prepare(scene, eta=1.0, n_samples=512, n_single_nodes=16, progress=False)
    ours = np.asarray(bj.render(prep, m, terms=("single",)))
    inner = ndimage.binary_erosion(prep.mask, iterations=2)
    mean_ours, mean_ref = ours[inner].mean(0), reference[inner].mean(0)
    mc_error = np.sqrt((stderr[inner] ** 2).sum(0)) / inner.sum()
    # measured +0.16% +- 0.04% at 16 nodes (+1.07% with all nodes geometric near the entry)
    np.testing.assert_array_less(np.abs(mean_ours - mean_ref), 0.004 * mean_ref + 3 * mc_error)


def test_path_table_behind_a_dielectric_matches_mitsuba():
    """Own-shape transport through a smooth eta = 1.5 boundary (refraction, Fresnel, total
    internal reflection) in a uniform environment against Mitsuba volpath with a dielectric."""
    mesh = trimesh.creation.box(extents=(8.0, 8.0, 8.0))
    cam = bj.Camera(origin=(14, 12, 18), target=(0, 0, 0), up=(0, 1, 0), fov_deg=30, width=16, height=16)
    scene = bj.Scene(mesh, cam, [bj.EnvironmentLight(1.0)])
    m = bj.Material(sigma_a=0.1, sigma_s=0.9, g=0.0, eta=1.5)
    reference, stderr = render_mitsuba(scene, m, spp=256, passes=8, seed=5, variant=VARIANT)
    values, variance = bj.transport.walk_direct(scene, m, spp=512, seed=3)
    from bssrdf_jax.transport._path_table import _Walker

    rows = _Walker(scene, 1.5).rows
    ref = reference.reshape(-1, 3)[rows, 0].astype(np.float64)
    ref_var = stderr.reshape(-1, 3)[rows, 0].astype(np.float64) ** 2
    inside = ref > 0
    total = np.sqrt(variance[inside, 0].sum() + ref_var[inside].sum())
    assert abs(values[inside, 0].sum() - ref[inside].sum()) < 4 * total + 0.002 * ref[inside].sum()
    noisy = inside & (variance[:, 0] + ref_var > 0)  # (a pixel that misses the cube is exact)
    z = (values[noisy, 0] - ref[noisy]) / np.sqrt(variance[noisy, 0] + ref_var[noisy])
    assert noisy.sum() > 100
    assert abs(z.mean()) < 0.25 and 0.6 < z.std() < 1.5, (z.mean(), z.std())


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) for n in ("glass_of_milk", "two_layer_sphere")]
)
def test_layered_objects_match_mitsuba(name):
    """Nested media against Mitsuba's own (a dielectric per interface with interior and exterior
    media) under a uniform environment: the glass of milk (clear eta 1.5 glass around eta 1.33
    milk) and the two-layer sphere (skin1 over skin2, eta 1.3): mean radiance within 2%, and the
    per-pixel z-scores of the difference centred and of unit spread."""
    import data_synth
    from bssrdf_jax.transport._path_table import _pixels_of_object

    scene = data_synth.scenes.get(name, size=20)
    reference, stderr = render_mitsuba(scene, None, spp=128, passes=8, seed=5, variant=VARIANT)
    values, variance = bj.transport.walk_direct(scene, spp=512, seed=3)
    rows = _pixels_of_object(scene.outer_mesh, scene.camera)
    ref = reference.reshape(-1, 3)[rows].astype(np.float64)
    ref_var = stderr.reshape(-1, 3)[rows].astype(np.float64) ** 2
    assert np.all(np.abs(values.mean(0) / ref.mean(0) - 1) < 0.02)
    # a pixel whose paths all miss the media is exact in both (value 1): no z-score
    noisy = np.all(variance + ref_var > 1e-6 * ref**2, axis=1)
    z = (values - ref)[noisy] / np.sqrt(variance + ref_var)[noisy]
    assert noisy.sum() >= 80
    assert np.all(np.abs(z.mean(0)) < 0.3) and np.all((z.std(0) > 0.6) & (z.std(0) < 1.5)), (
        z.mean(0),
        z.std(0),
    )


def test_neighbouring_seeds_give_independent_renders():
    # the passes of seeds 0 and 1 must share nothing: the difference of their means is then
    # spread as their combined pass-spread error says (std ~1; sharing 7 of 8 passes gave ~0.35)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    cam = bj.Camera(origin=(0, 0, 25), target=(0, 0, 0), up=(0, 1, 0), fov_deg=30, width=16, height=16)
    scene = bj.Scene(mesh, cam, [bj.DirectionalLight((0.5, -1, -0.3), (1, 1, 1))])
    m = bj.Material(sigma_a=0.2, sigma_s=0.8, g=0.0, eta=1.0)
    a, sa = render_mitsuba(scene, m, spp=16, passes=8, seed=0, variant=VARIANT)
    b, sb = render_mitsuba(scene, m, spp=16, passes=8, seed=1, variant=VARIANT)
    combined = np.sqrt(sa.astype(np.float64) ** 2 + sb.astype(np.float64) ** 2)[..., 0]
    keep = combined > 1e-6
    assert keep.sum() > 100
    z = (a - b)[..., 0][keep] / combined[keep]
    assert 0.75 < np.std(z) < 1.4


# the default tier keeps one lamp, index-matched (a dielectric against Mitsuba: the path table test
# above); the others in the slow tier
@pytest.mark.parametrize(
    "case",
    [
        pytest.param("softbox_dielectric", marks=pytest.mark.slow),
        "sphere_lamp_matched",
        pytest.param("window_map_dielectric", marks=pytest.mark.slow),
        pytest.param("window_map_matched", marks=pytest.mark.slow),
    ],
)
def test_area_lights_and_maps_match_mitsuba(case):
    """The walk under a rectangle lamp and a sphere lamp (Mitsuba: area emitters on rectangle and
    sphere shapes, black), and under an environment map with a bright window (envmap), through a
    smooth eta = 1.5 boundary (only the paths that leave find the light) and index-matched (next-
    event connections with MIS): mean radiance within 3% and per-pixel z-scores centred with unit
    spread, on a sphere of one grey material."""
    import data_synth
    from bssrdf_jax.transport._path_table import _pixels_of_object

    base = data_synth.scenes.sphere(size=24)
    if case.startswith("softbox"):
        lights = [data_synth.scenes.softbox(base.mesh)]
    elif case.startswith("sphere_lamp"):
        lights = [bj.SphereLight((18.0, 14.0, 12.0), 5.0, 2.0), bj.EnvironmentLight(0.05)]
    else:
        lights = [data_synth.scenes.window_environment(height=16, width=32)]
    scene = data_synth.scenes.relit(base, lights)
    eta = 1.5 if case.endswith("dielectric") else 1.0
    m = bj.Material(sigma_a=0.02, sigma_s=1.0, g=0.0, eta=eta)
    reference, stderr = render_mitsuba(scene, m, spp=128, passes=8, seed=5, variant=VARIANT)
    values, variance = bj.transport.walk_direct(scene, m, spp=512, seed=3)
    rows = _pixels_of_object(scene.mesh, scene.camera)
    ref = reference.reshape(-1, 3)[rows, 0].astype(np.float64)
    ref_var = stderr.reshape(-1, 3)[rows, 0].astype(np.float64) ** 2
    ratio = values[:, 0].sum() / ref.sum()
    assert abs(ratio - 1) < 0.03, ratio
    noisy = variance[:, 0] + ref_var > 1e-12
    z = (values[noisy, 0] - ref[noisy]) / np.sqrt(variance[noisy, 0] + ref_var[noisy])
    assert noisy.sum() > 80
    assert abs(z.mean()) < 0.3 and 0.6 < z.std() < 1.5, (z.mean(), z.std())
