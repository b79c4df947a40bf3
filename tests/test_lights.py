"""Area lights (SphereLight, RectLight) and environment maps, in every renderer.

Independent expectations: a lamp far away and small is a point light of intensity L pi r^2 (a
sphere) or L A cos (a rectangle's front); a map that is one colour is the constant environment of
that colour (the white furnace: a non-absorbing medium under it shows exactly that radiance);
Mitsuba 3's envmap convention, written out here from its documentation (latitude-longitude, +y up,
u = atan2(d_x, -d_z) / 2 pi with texel centres at (i + 1/2) / W).
"""

import numpy as np
import pytest

import bssrdf_jax as bj
import data_synth
from bssrdf_cli.main import main

SPHERE = data_synth.scenes.mesh("sphere")
FAR = np.array([0.0, 200.0, 60.0])


def _scene(lights, size=12, mesh=SPHERE):
    return bj.Scene(mesh, data_synth.scenes.framing_camera(mesh, size), lights)


@pytest.mark.parametrize(
    "light",
    [
        bj.DirectionalLight((0, -1, 0.5), (1, 2, 3)),
        bj.PointLight((1, 50, 2), 7.5),
        bj.EnvironmentLight(0.25),
        bj.SphereLight((0, 40, 0), 3.0, (1, 0.5, 0.25)),
        bj.RectLight((0, 40, 0), (5, 0, 0), (0, 0, -4), 2.0),
    ],
)
def test_a_light_survives_its_text_form(light):
    again = bj.parse_light(light.spec)
    assert type(again) is type(light)
    for field in (
        "direction",
        "irradiance",
        "position",
        "intensity",
        "radiance",
        "center",
        "u",
        "v",
        "radius",
    ):
        if hasattr(light, field):
            np.testing.assert_allclose(getattr(again, field), getattr(light, field), rtol=1e-8)


@pytest.mark.parametrize(
    "spec, words",
    [
        ("area:sphere:0,40,0:-1", "radius must be a finite number > 0"),
        ("area:sphere:0,40,0:x", "radius must be a number"),
        ("area:rect:0,40,0:1,0,0:1,1,0", "must be perpendicular"),
        ("area:rect:0,40,0:0,0,0:0,0,1", "non-zero half edges"),
        ("area:disk:0,0,0", "expected dir:"),
        ("envmap:/no/such/map.exr", "no such file"),
    ],
)
def test_bad_lights_are_refused_in_one_line(spec, words):
    with pytest.raises(ValueError, match=words):
        bj.parse_light(spec)


def test_a_lamp_inside_or_across_the_object_is_refused():
    with pytest.raises(ValueError, match="inside or across the object"):
        _scene([bj.SphereLight((0, 0, 0), 1.0, 1.0)])  # in the sphere's middle
    with pytest.raises(ValueError, match="inside or across the object"):
        _scene([bj.SphereLight((0, 11, 0), 2.0, 1.0)])  # cuts its surface, centre outside
    with pytest.raises(ValueError, match="inside or across the object"):
        _scene([bj.RectLight((0, 0, 0), (30, 0, 0), (0, 0, 30), 1.0)])  # a plane through it
    with pytest.raises(ValueError, match="at most one EnvironmentLight"):
        _scene([bj.EnvironmentLight(1.0), bj.EnvironmentLight(2.0)])


def test_an_unreadable_map_is_refused(tmp_path):
    broken = tmp_path / "broken.exr"
    broken.write_bytes(b"not an image at all")
    with pytest.raises(ValueError, match="cannot read it"):
        bj.EnvironmentLight.from_file(broken)
    code = main(["render", "--size", "8", "--light", f"envmap:{broken}", "--out", str(tmp_path / "r.exr")])
    assert code == 2 and not (tmp_path / "r.exr").exists()


def test_map_lookup_follows_mitsubas_convention():
    """Texel (row j, column i) holds the radiance from theta = pi j / (H - 1) (row 0: +y) and
    phi = 2 pi (i + 1/2) / W, direction (sin phi sin theta, cos theta, -cos phi sin theta); the
    lookup is bilinear between texel centres."""
    height, width = 9, 16
    theta = np.pi * np.arange(height) / (height - 1)
    phi = 2 * np.pi * (np.arange(width) + 0.5) / width
    t, p = np.meshgrid(theta, phi, indexing="ij")
    centres = np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], axis=-1)
    image = np.stack([2 + centres[..., 0], 2 + centres[..., 1], 2 + centres[..., 2]], axis=-1)
    env = bj.EnvironmentLight(image, scale=1.5)
    np.testing.assert_allclose(env.eval(centres), 1.5 * image, atol=1e-12)
    # halfway between two texel centres of one row: their mean (linear in u there)
    theta_mid, phi_mid = np.pi * 3 / (height - 1), 2 * np.pi * 3.0 / width  # between columns 2 and 3
    mid = np.array(
        [np.sin(phi_mid) * np.sin(theta_mid), np.cos(theta_mid), -np.cos(phi_mid) * np.sin(theta_mid)]
    )
    np.testing.assert_allclose(env.eval(mid), 1.5 * (image[3, 2] + image[3, 3]) / 2, atol=1e-12)
    np.testing.assert_allclose(env.eval(np.array([0.0, 1.0, 0.0])), 1.5 * image[0, 0], atol=1e-12)


def _walk(scene, material, spp, seed):
    values, variance = bj.transport.walk_direct(scene, material, spp=spp, seed=seed)
    return values[:, 0], variance[:, 0]


def test_walk_small_far_lamps_equal_point_lights():
    """Index-matched, a lamp is reached by next-event connections and by the paths that hit it,
    combined by MIS; far away and small it is a point light of intensity L pi r^2 (a sphere) or
    L A cos(theta) (a rectangle's front, theta from its normal to the object)."""
    material = bj.Material(0.05, 1.0, 0.0, 1.0)
    point, point_var = _walk(_scene([bj.PointLight(FAR, 1000.0)]), material, 256, 1)
    radius = 2.0
    sphere, sphere_var = _walk(
        _scene([bj.SphereLight(FAR, radius, 1000.0 / (np.pi * radius**2))]), material, 256, 2
    )
    rect = bj.RectLight(FAR, (1.5, 0, 0), (0, 0, 1.5), 1.0)
    facing = rect.normal @ (-FAR / np.linalg.norm(FAR))
    rect = bj.RectLight(FAR, rect.u, rect.v, 1000.0 / (rect.area * facing))
    flat, flat_var = _walk(_scene([rect]), material, 256, 3)
    for other, other_var in ((sphere, sphere_var), (flat, flat_var)):
        spread = np.sqrt(point_var.sum() + other_var.sum())
        assert abs(other.sum() - point.sum()) < 4 * spread + 0.01 * point.sum(), (
            other.sum(),
            point.sum(),
            spread,
        )


def test_walk_one_colour_map_is_the_constant_environment():
    """A map of one colour is the constant environment: index-matched (next-event connections
    from the map, MIS) and behind a dielectric (refracted connections, MIS); and the white
    furnace holds (exactly where every path escapes with the map's radiance)."""
    cube = data_synth.scenes.mesh("cube")
    image = np.full((8, 16, 3), 0.7)
    for eta in (1.0, 1.5):
        material = bj.Material([0.02, 0.05, 0.3], 1.0, 0.0, eta)
        constant, c_var = bj.transport.walk_direct(
            _scene([bj.EnvironmentLight(0.7)], 10, cube), material, spp=128, seed=1
        )
        mapped, m_var = bj.transport.walk_direct(
            _scene([bj.EnvironmentLight(image)], 10, cube), material, spp=128, seed=2
        )
        spread = np.sqrt(c_var.sum(0) + m_var.sum(0))
        assert np.all(np.abs(mapped.sum(0) - constant.sum(0)) < 4 * spread), (
            eta,
            mapped.sum(0),
            constant.sum(0),
        )
    white = bj.Material(0.0, 1.0, 0.0, 1.5)
    furnace, _ = bj.transport.walk_direct(
        _scene([bj.EnvironmentLight(image)], 8, cube), white, spp=16, seed=3, connections=False
    )
    np.testing.assert_allclose(furnace, 0.7, rtol=1e-12)  # behind a dielectric, escapes alone
    white = bj.Material(0.0, 1.0, 0.0, 1.0)
    furnace, variance = bj.transport.walk_direct(
        _scene([bj.EnvironmentLight(image)], 8, cube), white, spp=256, seed=4
    )
    assert abs(furnace.mean() - 0.7) < 4 * np.sqrt(variance[:, 0].sum()) / len(furnace)


def test_prepare_small_far_lamps_equal_point_lights():
    """The profile models' irradiance: a far small sphere lamp is the point light of intensity
    L pi r^2, a rectangle's front L A cos(theta)."""
    material = bj.Material(0.01, 1.0, 0.0, 1.0)
    rect = bj.RectLight(FAR, (1.5, 0, 0), (0, 0, 1.5), 1.0)
    facing = rect.normal @ (-FAR / np.linalg.norm(FAR))
    scenes = [
        _scene([bj.PointLight(FAR, 1000.0)], 16),
        _scene([bj.SphereLight(FAR, 2.0, 1000.0 / (np.pi * 4.0))], 16),
        _scene([bj.RectLight(FAR, rect.u, rect.v, 1000.0 / (rect.area * facing))], 16),
    ]
    totals = []
    for scene in scenes:
        prepared = bj.prepare(scene, eta=1.0, n_samples=2048, progress=False)
        totals.append(float(np.asarray(bj.render_pixels(prepared, material, model="better_dipole")).sum()))
    np.testing.assert_allclose(totals[1:], totals[0], rtol=0.01)
    back = bj.RectLight(FAR, (1.5, 0, 0), (0, 0, -1.5), 5.0)  # facing away: no light at all
    prepared = bj.prepare(_scene([back], 16), eta=1.0, n_samples=512, progress=False, single=False)
    assert float(np.abs(np.asarray(bj.render_pixels(prepared, material, model="better_dipole"))).max()) == 0.0


def test_a_lamp_between_the_camera_and_the_object_hides_its_pixels():
    """Where a lamp lies before the mesh along a camera ray, the camera sees the lamp (Mitsuba's
    and the walk's visibility), so the profile models leave that pixel out.  Expectation: the
    slab test for the 20 mm cube and the ray-plane test for the rectangle, written out here."""
    cube = data_synth.scenes.mesh("cube")  # [-10, 10]^3 mm
    camera = data_synth.scenes.framing_camera(cube, 16)
    origins, directions = camera.rays()
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.max(np.minimum((-10 - origins) / directions, (10 - origins) / directions), axis=1)
        far = np.min(np.maximum((-10 - origins) / directions, (10 - origins) / directions), axis=1)
    sees_cube = (near <= far) & (far > 0)
    # a rectangle halfway to the camera, across the left half of the view
    centre = 0.5 * camera.origin
    axis = -np.asarray(camera.origin, float) / np.linalg.norm(camera.origin)
    right = np.cross(axis, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, axis)
    u, v = 6.0 * right, 20.0 * up
    lamp = bj.RectLight(centre - 6.0 * right, u, v, 1.0)
    t = ((lamp.center - origins) @ lamp.normal) / (directions @ lamp.normal)
    local = origins + t[:, None] * directions - lamp.center
    crosses = (t > 0) & (np.abs(local @ u) <= u @ u) & (np.abs(local @ v) <= v @ v) & (t < near)
    expected = sees_cube & ~crosses
    assert 0 < crosses[sees_cube].sum() < sees_cube.sum()  # the case hides some of the cube, not all
    prepared = bj.prepare(
        bj.Scene(cube, camera, [lamp]), eta=1.4, n_samples=512, single=False, progress=False
    )
    np.testing.assert_array_equal(prepared.mask.reshape(-1), expected)
    unlit = bj.Scene(cube, camera, [bj.RectLight(camera.origin * 0.6, 40 * right, 40 * up, 1.0)])
    with pytest.raises(ValueError, match="a lamp hides all"):
        bj.prepare(unlit, eta=1.4, n_samples=512, single=False, progress=False)


def test_the_default_softbox_hides_none_of_the_cube_and_lights_two_of_its_visible_faces():
    """data_synth's default softbox sits beside the camera, not between it and the object (the
    earlier default hid most of a cube).  Expectation: the slab test for the 20 mm cube, and the
    lamp's centre against the three face planes the camera sees, written out here."""
    base = data_synth.scenes.cube(size=16)
    lamp = data_synth.scenes.softbox(base.mesh)
    origins, directions = base.camera.rays()
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.max(np.minimum((-10 - origins) / directions, (10 - origins) / directions), axis=1)
        far = np.min(np.maximum((-10 - origins) / directions, (10 - origins) / directions), axis=1)
    sees_cube = (near <= far) & (far > 0)
    prepared = bj.prepare(
        data_synth.scenes.relit(base, [lamp]), eta=1.4, n_samples=512, single=False, progress=False
    )
    np.testing.assert_array_equal(prepared.mask.reshape(-1), sees_cube)
    # the camera sees the +x, +y, +z faces; the lamp's centre lies beyond the +x and +y planes only
    assert np.all(np.asarray(base.camera.origin) > 10)
    centre = np.asarray(lamp.center)
    assert centre[0] > 10 and centre[1] > 10 and abs(centre[2]) < 10
