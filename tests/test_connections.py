"""Refracted next-event connections through a smooth dielectric boundary (transport/_connect.py).

Independent expectations:
- the walk by escaping paths alone (no connection code at all: a path reaches a lamp or the map
  only by refracting out and hitting it) estimates the same image as the connections;
- a point light is the limit of sphere lamps of shrinking radius at fixed intensity L pi r^2
  (a lamp is reached by area samples and escaping paths under MIS, a point by connections alone);
- single scattering of a point light through one face of a cube against a quadrature written
  here: the camera's refracted ray is marched, at each step the exit point toward the light is
  found by Fermat's principle (a 2-D root of the optical path's gradient) and the irradiance is
  the transmitted intensity times the Jacobian of the light's ray directions over the cross
  section at the vertex, by central differences; Fresnel from its textbook form;
- the white furnace: a constant environment stays exact, a one-colour map holds it within noise.
"""

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

import bssrdf_jax as bj
import data_synth

CUBE = data_synth.scenes.mesh("cube")  # 20 mm, centred on the origin
SPHERE = data_synth.scenes.mesh("sphere")


def _scene(mesh, lights, size):
    return bj.Scene(mesh, data_synth.scenes.framing_camera(mesh, size), lights)


def _sum_and_std(values, variance):
    return values.sum(0), np.sqrt(variance.sum(0))


@pytest.mark.parametrize(
    ("mesh", "eta", "light"),
    [
        (CUBE, 1.3, "softbox"),
        (SPHERE, 1.5, "softbox"),
        (CUBE, 1.5, "window"),
    ],
    ids=["cube-1.3-softbox", "sphere-1.5-softbox", "cube-1.5-window"],
)
def test_connections_and_escapes_estimate_the_same_image(mesh, eta, light):
    """Over the pixels of the object, the sum of each channel by connections (MIS with escapes)
    and by escaping paths alone agree within 4 of their joint Monte Carlo std."""
    lights = (
        [data_synth.scenes.softbox(mesh)] if light == "softbox" else [data_synth.scenes.window_environment()]
    )
    scene = _scene(mesh, lights, 8)
    material = bj.Material([0.02, 0.05, 0.2], [1.0, 1.2, 1.5], 0.0, eta)
    connected = _sum_and_std(*bj.transport.walk_direct(scene, material, spp=96, seed=1))
    escaped = _sum_and_std(*bj.transport.walk_direct(scene, material, spp=768, seed=2, connections=False))
    spread = np.hypot(connected[1], escaped[1])
    assert np.all(np.abs(connected[0] - escaped[0]) < 4 * spread), (connected, escaped)
    assert np.all(connected[0] > 0)


def test_a_point_light_is_the_limit_of_small_sphere_lamps():
    """Behind eta 1.4: a sphere lamp of radius r and radiance I / (pi r^2), 40 mm away, renders
    the point light of intensity I (r = 2 mm: the finite size moves it by O(r^2 / d^2) ~ 0.3%)."""
    center = np.array([8.0, 38.0, 14.0])
    material = bj.Material(0.05, 1.0, 0.0, 1.4)
    point = _sum_and_std(
        *bj.transport.walk_direct(_scene(CUBE, [bj.PointLight(center, 500.0)], 8), material, spp=64, seed=1)
    )
    radius = 2.0
    lamp = bj.SphereLight(center, radius, 500.0 / (np.pi * radius**2))
    sphere = _sum_and_std(*bj.transport.walk_direct(_scene(CUBE, [lamp], 8), material, spp=64, seed=2))
    spread = np.hypot(point[1], sphere[1])
    assert np.all(np.abs(point[0] - sphere[0]) < 4 * spread + 0.006 * point[0]), (point, sphere)


def _fresnel_transmittance(cos_i, n1, n2):
    """1 - R of unpolarised light (Born & Wolf), from medium n1 into n2."""
    sin_t = n1 / n2 * np.sqrt(max(0.0, 1.0 - cos_i**2))
    cos_t = np.sqrt(1.0 - sin_t**2)
    rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t)
    rp = (n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i)
    return 1.0 - 0.5 * (rs**2 + rp**2)


def _exit_point(x, q, eta, top):
    """The point p on the plane y = top where eta |x - p| + |p - q| is stationary (Fermat)."""

    def gradient(pxz):
        p = np.array([pxz[0], top, pxz[1]])
        g = eta * (p - x) / np.linalg.norm(p - x) + (p - q) / np.linalg.norm(p - q)
        return [g[0], g[2]]

    start = 0.5 * (x[[0, 2]] + q[[0, 2]])
    root = scipy.optimize.fsolve(gradient, start, xtol=1e-10)
    return np.array([root[0], top, root[1]])


def test_single_scattering_of_a_point_light_through_one_face_matches_a_quadrature():
    eta, sigma_t, albedo, top = 1.4, 1.0, 1e-3, 10.0
    q = np.array([1.0, 30.0, -2.0])  # above the top face: only that face sees it
    camera = bj.Camera((0.0, 40.0, 30.0), (0.0, 10.0, 0.0), (0, 1, 0), 2.0, 33, 33)
    scene = bj.Scene(CUBE, camera, [bj.PointLight(q, 1.0)])
    material = bj.Material(sigma_t * (1 - albedo), sigma_t * albedo, 0.0, eta)
    centre_row = 16 * 33 + 16  # its centre ray is the camera's axis, onto the top face's centre
    values, variance = bj.transport.walk_direct(scene, material, spp=20000, seed=3, pixels=[centre_row])

    origin = np.array([0.0, 40.0, 30.0])
    d = np.array([0.0, 10.0, 0.0]) - origin
    d /= np.linalg.norm(d)
    normal = np.array([0.0, 1.0, 0.0])
    cos_cam = -d @ normal
    t_cam = _fresnel_transmittance(cos_cam, 1.0, eta)
    # the refracted camera ray (Snell: tangential part / eta)
    tangential = d + cos_cam * normal
    inside = tangential / eta - np.sqrt(1 - (tangential @ tangential) / eta**2) * normal
    entry = np.array([0.0, 10.0, 0.0])

    def ray_from_light(x):
        p = _exit_point(x, q, eta, top)
        return (p - q) / np.linalg.norm(p - q), p

    def integrand(s):
        x = entry + s * inside
        o, p = ray_from_light(x)
        w = (p - x) / np.linalg.norm(p - x)  # toward the exit
        cos_t = w @ normal
        # the light's ray directions over the cross-section normal to w at x
        a = np.cross(w, [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(w, a)
        h = 1e-4
        da = (ray_from_light(x + h * a)[0] - ray_from_light(x - h * a)[0]) / (2 * h)
        db = (ray_from_light(x + h * b)[0] - ray_from_light(x - h * b)[0]) / (2 * h)
        irradiance = _fresnel_transmittance(cos_t, eta, 1.0) * np.linalg.norm(np.cross(da, db))
        phase = 1.0 / (4 * np.pi)
        d_in = np.linalg.norm(p - x)
        return sigma_t * albedo * np.exp(-sigma_t * (s + d_in)) * phase * irradiance

    inner, _ = scipy.integrate.quad(integrand, 0.0, 18.0, epsabs=0, epsrel=1e-8, limit=200)
    expected = t_cam * inner / eta**2  # radiance / n^2 is conserved across the boundary
    value, std = values[0, 0], np.sqrt(variance[0, 0])
    assert abs(value - expected) < 4 * std + 2e-3 * expected, (value, expected, std)
    assert std < 0.01 * expected


def test_the_white_furnace_behind_a_dielectric_with_connections():
    """A non-absorbing cube behind eta 1.5: under a constant environment every path escapes with
    its radiance (exact: a constant is not connected); under a one-colour map the connections
    and the escapes, weighted by MIS, hold it within their noise; escapes alone are exact."""
    image = np.full((8, 16, 3), 0.7)
    white = bj.Material(0.0, 1.0, 0.0, 1.5)
    constant, _ = bj.transport.walk_direct(_scene(CUBE, [bj.EnvironmentLight(0.7)], 6), white, spp=16, seed=1)
    np.testing.assert_allclose(constant, 0.7, rtol=1e-12)
    mapped = _scene(CUBE, [bj.EnvironmentLight(image)], 6)
    escaped, _ = bj.transport.walk_direct(mapped, white, spp=16, seed=2, connections=False)
    np.testing.assert_allclose(escaped, 0.7, rtol=1e-12)
    connected, variance = bj.transport.walk_direct(mapped, white, spp=64, seed=3)
    assert abs(connected.mean() - 0.7) < 4 * np.sqrt(variance.sum()) / connected.size


def test_delta_lights_behind_a_dielectric_need_the_connections():
    scene = _scene(CUBE, [bj.DirectionalLight((0, -1, 0.3), 1.0)], 6)
    with pytest.raises(ValueError, match="connections=False"):
        bj.transport.walk_direct(scene, bj.Material(0.05, 1.0, 0.0, 1.4), spp=4, connections=False)
