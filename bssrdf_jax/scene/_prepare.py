"""Geometry preparation: everything that does not depend on sigma_a, sigma_s or g, done once.

Primary hits, stratified area samples with their irradiance (shadow rays, Fresnel transmission),
the per-pixel radial histogram of sample distances (the accelerated diffusion evaluation), and
the geometry of single scattering along each refracted view ray.  Numpy + trimesh ray casting,
with the O(pixels x samples) histogram in jitted JAX chunks.
"""

from __future__ import annotations

import numbers
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..physics import optics
from ..physics._material import ETA_MAX
from ._geometry import (
    cosine_directions,
    fibonacci_sphere,
    first_hit,
    occluded,
    refract,
    stratified_surface_samples,
)
from ._histogram import RadialBins, radial_histogram
from ._lights import DirectionalLight, EnvironmentLight, PointLight, RectLight, SphereLight
from ._scene import Scene

__all__ = ["Prepared", "prepare"]


def pixel_mask(pixel_index, height: int, width: int) -> np.ndarray:
    """(height, width) bool: the pixels listed in ``pixel_index`` (rows of the flattened image;
    the padding row height * width is ignored)."""
    mask = np.zeros(height * width + 1, bool)
    mask[np.asarray(pixel_index)] = True
    return mask[:-1].reshape(height, width)


class Prepared(eqx.Module):
    """Fixed arrays of a prepared scene (a pytree; P = padded count of covered pixels).

    Per pixel: ``pixel_index`` (P,) into the flattened image (``height * width`` for padding),
    ``position`` (P, 3) mm, ``diffuse_exit`` (P,) = F_t(cos_o)/pi, ``exit_cosine`` (P,) = cos_o
    (the outside cosine of the view ray at the surface).
    Diffusion: ``bin_edges`` (B + 1,) mm, ``histogram`` (3, P, B) = per channel, the sum over
    samples in each radial bin of E_i dA_i (irradiance x area, mm^2 x radiance units;
    channel-first: one matrix product per channel); ``sample_position`` (N, 3), ``sample_power``
    (N, 3) for the exact sum.  Bin 0 is the near-field disk of radius ``near_radius`` (mm),
    estimated with a control variate: ``E_o pi r^2 + sum_(i in disk) (E_i - E_o) dA_i``, where
    ``E_o`` is ``pixel_irradiance`` (P, 3), the Fresnel-transmitted irradiance ray cast at the
    pixel's own surface point.  Where the neighbourhood is flat and evenly lit the sum vanishes
    and the disk is integrated without sample noise; across an edge or a shadow boundary the
    samples correct it, so the near field adds no bias there (a plain ``E_o pi r^2`` darkened
    the unlit side of an edge by an amount proportional to ``near_radius``).
    ``pixel_irradiance_direct`` (P, 3) is ``E_o`` without Fresnel weighting (for opaque
    Lambertian comparison renders).
    Single scattering: ``ss_nodes`` (P, K + 1) distances along the refracted view ray (mm),
    ``ss_path`` (P, L, K + 1) = node distance + refracted light path s_i' (mm), ``ss_cos`` (P, L,
    K + 1) scattering-angle cosine, ``ss_weight`` (P, L, K + 1, 3) in-medium beam flux density,
    ``ss_exit`` (P,) = T_o/eta^2.  ``constant`` (P, 3): the Fresnel mirror reflection of the
    environment (material-independent once eta is fixed).
    Prepared with ``incidence_nodes`` (K outside cosines, for a model tabulated over the light's
    entry angle): ``incidence_histogram`` (K, 3, P, B) and ``incidence_sample_power`` (K, N, 3),
    the histogram and sample power split by the cosine the light arrives at (their sums over K are
    ``histogram`` and ``sample_power``); None otherwise.
    """

    pixel_index: jax.Array
    position: jax.Array
    diffuse_exit: jax.Array
    exit_cosine: jax.Array
    bin_edges: jax.Array
    histogram: jax.Array
    sample_position: jax.Array
    sample_power: jax.Array
    pixel_irradiance: jax.Array
    pixel_irradiance_direct: jax.Array
    ss_nodes: jax.Array | None
    ss_path: jax.Array | None
    ss_cos: jax.Array | None
    ss_weight: jax.Array | None
    ss_exit: jax.Array | None
    constant: jax.Array
    # the sample seed is data, not a static setting: preparations that differ only in their
    # samples share every compiled function (as a static field each seed compiled anew)
    seed: jax.Array
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    eta: float = eqx.field(static=True)
    near_radius: float = eqx.field(static=True)
    n_pixels: int = eqx.field(static=True)
    settings: tuple = eqx.field(static=True)
    incidence_histogram: jax.Array | None = None
    incidence_sample_power: jax.Array | None = None
    incidence_nodes: tuple | None = eqx.field(static=True, default=None)

    @property
    def has_single(self) -> bool:
        return self.ss_weight is not None

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see the object."""
        return pixel_mask(self.pixel_index, self.height, self.width)

    def settings_dict(self) -> dict:
        return {**dict(self.settings), "seed": int(self.seed)}


_FRESNEL_CHUNK = 1 << 16


@eqx.filter_jit
def _fresnel_chunk(function, cosine, eta):
    return function(cosine, eta)


def _fresnel(function, cosine, eta: float) -> np.ndarray:
    """``function`` (an optics Fresnel factor) over a numpy array, in fixed-size jitted chunks:
    evaluated eagerly, each new array shape compiled its ~20 primitives again (2.2 s of a 4.5 s
    prepare after a change of camera); one chunk shape compiles once per process."""
    flat = np.asarray(cosine, np.float64).reshape(-1)
    padded = np.pad(flat, (0, -flat.size % _FRESNEL_CHUNK))
    parts = [
        np.asarray(_fresnel_chunk(function, padded[lo : lo + _FRESNEL_CHUNK], np.asarray(eta, np.float64)))
        for lo in range(0, padded.size, _FRESNEL_CHUNK)
    ]
    out = np.concatenate(parts) if parts else np.zeros(0)
    return out[: flat.size].reshape(np.shape(cosine)).astype(np.float64)


def _log(progress, message):
    if progress:
        tqdm.write(f"[prepare] {message}")


def incidence_hats(cosine, nodes) -> np.ndarray:
    """(..., K): the linear hat functions of the decreasing outside cosines ``nodes`` at ``cosine``
    (...), constant beyond the end nodes (rows sum to one)."""
    ascending = np.asarray(nodes, np.float64)[::-1]
    eye = np.eye(len(nodes))[::-1]  # column k: node k's hat, on the ascending grid
    cosine = np.asarray(cosine, np.float64)
    return np.stack([np.interp(cosine, ascending, eye[:, k]) for k in range(len(nodes))], axis=-1)


def _sample_irradiance(scene, positions, normals, eta, eps, rng, n_env_directions, nodes=None):
    """E_i (n, 3): Fresnel-transmitted irradiance at each surface sample, shadow rays included.

    With ``nodes`` (outside cosines, decreasing), (n, K, 3): the same irradiance split among them
    by the cosine each light arrives at (:func:`incidence_hats`); its sum over K is E_i.  An
    environment or a lamp is sampled with ``n_env_directions`` directions (points) per sample."""
    split = (
        (lambda cos: np.ones(cos.shape + (1,))) if nodes is None else (lambda cos: incidence_hats(cos, nodes))
    )
    irradiance = np.zeros((len(positions), 1 if nodes is None else len(nodes), 3))
    offset = positions + eps * normals
    for light in scene.lights:
        if isinstance(light, DirectionalLight):
            to_light = np.broadcast_to(-light.direction, positions.shape)
            cos = normals @ -light.direction
            lit = cos > 0
            if np.any(lit):
                lit[lit] &= ~occluded(scene.mesh, offset[lit], to_light[lit])
            t = _fresnel(optics.fresnel_transmittance, np.clip(cos, 0, 1), eta)
            amount = np.where(lit, t * cos, 0.0)[:, None] * split(cos)
            irradiance += amount[:, :, None] * light.irradiance
        elif isinstance(light, PointLight):
            delta = light.position - positions
            dist = np.linalg.norm(delta, axis=1)
            to_light = delta / dist[:, None]
            cos = np.einsum("ij,ij->i", normals, to_light)
            lit = cos > 0
            if np.any(lit):
                lit[lit] &= ~occluded(scene.mesh, offset[lit], to_light[lit], dist[lit])
            t = _fresnel(optics.fresnel_transmittance, np.clip(cos, 0, 1), eta)
            amount = np.where(lit, t * cos / dist**2, 0.0)[:, None] * split(cos)
            irradiance += amount[:, :, None] * light.intensity
        elif isinstance(light, EnvironmentLight):
            dirs = cosine_directions(normals, n_env_directions, rng)  # (n, m, 3)
            cos = np.einsum("nmj,nj->nm", dirs, normals)
            blocked = occluded(
                scene.mesh, np.repeat(offset, n_env_directions, axis=0), dirs.reshape(-1, 3)
            ).reshape(cos.shape)
            t = _fresnel(optics.fresnel_transmittance, np.clip(cos, 0, 1), eta)
            # E = int L T cos dw = pi E_cos[L T V] for cosine-weighted directions
            visible = np.where(blocked, 0.0, t)[:, :, None] * split(cos)  # (n, m, K)
            if light.is_constant:
                irradiance += np.pi * np.mean(visible, axis=1)[:, :, None] * (light.radiance * light.scale)
            else:
                radiance = light.eval(dirs)  # (n, m, 3)
                irradiance += np.pi * np.einsum("nmk,nmc->nkc", visible, radiance) / n_env_directions
        else:  # a lamp: points on it (a sphere's visible cone), shadow rays to each
            dirs, dist, inv_pdf = _lamp_directions(light, positions, n_env_directions, rng)  # (n, m, ...)
            cos = np.einsum("nmj,nj->nm", dirs, normals)
            lit = cos > 0
            if np.any(lit):
                rows = np.nonzero(lit)
                lit[rows] &= ~occluded(scene.mesh, offset[rows[0]], dirs[rows], dist[rows])
            t = _fresnel(optics.fresnel_transmittance, np.clip(cos, 0, 1), eta)
            amount = np.where(lit, t * cos * inv_pdf, 0.0)[:, :, None] * split(cos)  # (n, m, K)
            irradiance += np.mean(amount, axis=1)[:, :, None] * light.radiance
    return irradiance[:, 0] if nodes is None else irradiance


def _mirror_reflection(scene, origins, mirror) -> np.ndarray:
    """(n, 3) the radiance the mirror rays see: the first lamp (its front) before the mesh, else
    the environment where the mesh does not block them."""
    radiance = np.zeros((len(origins), 3))
    blocked = occluded(scene.mesh, origins, mirror)
    nearest = np.where(blocked, 0.0, np.inf)  # a blocked ray: only a lamp in front of the mesh...
    if np.any(blocked):
        _, t_mesh, _ = first_hit(scene.mesh, origins[blocked], mirror[blocked])
        nearest[blocked] = t_mesh
    for light in scene.lights:
        if isinstance(light, EnvironmentLight):
            radiance[~blocked] += light.eval(mirror[~blocked])
    for light in scene.lights:
        if isinstance(light, SphereLight | RectLight):
            t = light.distance(origins, mirror)
            closer = t < nearest
            front = np.ones(len(t), bool) if isinstance(light, SphereLight) else (mirror @ light.normal) < 0
            radiance[closer] = np.where(front[closer, None], light.radiance, 0.0)
            nearest = np.minimum(nearest, t)
    return radiance


def _lamp_directions(light, positions, m: int, rng):
    """Directions (n, m, 3) from each position toward ``m`` points of the lamp, their distances
    (n, m) and 1 / density (sr) of each direction; 0 where the point faces away (a rectangle's
    back).  A sphere: uniform over the cone it subtends; a rectangle: uniform over its area."""
    n = len(positions)
    if isinstance(light, SphereLight):
        axis = light.center - positions
        d2 = np.einsum("ij,ij->i", axis, axis)
        axis = axis / np.sqrt(d2)[:, None]
        sin2 = np.minimum(light.radius**2 / d2, 1.0)
        one_minus_max = sin2 / (1 + np.sqrt(1 - sin2))
        cells = (np.arange(m)[None, :] + rng.random((n, m))) / m
        one_minus_cos = cells * one_minus_max[:, None]
        cos_t = 1 - one_minus_cos
        sin_t = np.sqrt(np.maximum(0.0, one_minus_cos * (2 - one_minus_cos)))
        phi = 2 * np.pi * rng.random((n, m))
        helper = np.where(np.abs(axis[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        tangent = np.cross(axis, helper)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        bitangent = np.cross(axis, tangent)
        dirs = (
            (sin_t * np.cos(phi))[..., None] * tangent[:, None]
            + (sin_t * np.sin(phi))[..., None] * bitangent[:, None]
            + cos_t[..., None] * axis[:, None]
        )
        proj = np.einsum("nmj,nj->nm", dirs, light.center - positions)
        dist = proj - np.sqrt(np.maximum(0.0, proj**2 - (d2[:, None] - light.radius**2)))
        inv_pdf = np.broadcast_to((2 * np.pi * one_minus_max)[:, None], (n, m))
        return dirs, dist, inv_pdf
    side = int(np.ceil(np.sqrt(m)))
    cells = np.arange(m)[None, :]
    s = ((cells % side) + rng.random((n, m))) / side * 2 - 1  # a jittered grid per position
    q = ((cells // side) + rng.random((n, m))) / np.ceil(m / side) * 2 - 1
    points = light.center + s[..., None] * light.u + q[..., None] * light.v
    delta = points - positions[:, None]
    dist = np.linalg.norm(delta, axis=-1)
    dirs = delta / dist[..., None]
    cos_l = -(dirs @ light.normal)
    return dirs, dist, np.where(cos_l > 0, light.area * np.maximum(cos_l, 0.0) / dist**2, 0.0)


def _single_scattering_lights(scene, n_env_directions):
    """Each light as (kind, vector, rgb, normal) for single scattering: a directional beam, a
    point, or a patch of a lamp (a point whose intensity is rgb times the cosine to ``normal``);
    the environment as directional beams."""
    out = []
    rng = np.random.default_rng(12345)
    for light in scene.lights:
        if isinstance(light, DirectionalLight):
            out.append(("directional", light.direction, light.irradiance, None))
        elif isinstance(light, PointLight):
            out.append(("point", light.position, light.intensity, None))
        elif isinstance(light, EnvironmentLight):
            directions = fibonacci_sphere(n_env_directions)
            # an environment as directional beams of irradiance L(-d) 4 pi / n (d: their travel)
            radiance = light.eval(-directions)
            for d, rgb in zip(directions, radiance, strict=True):
                out.append(("directional", d, rgb * 4 * np.pi / n_env_directions, None))
        elif isinstance(light, SphereLight):
            # a Lambertian sphere radiates L pi r^2 in every direction: points of its disk as the
            # object's centre sees it, each an isotropic point light of an n-th of that
            axis = scene.mesh.bounds.mean(axis=0) - light.center
            axis /= np.linalg.norm(axis)
            helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
            tangent = np.cross(axis, helper)
            tangent /= np.linalg.norm(tangent)
            bitangent = np.cross(axis, tangent)
            k = np.arange(n_env_directions) + 0.5
            radius = light.radius * np.sqrt(k / n_env_directions)  # a sunflower disk: even in area
            angle = np.pi * (1 + 5**0.5) * k
            for rho, phi in zip(radius, angle, strict=True):
                rim = np.sqrt(max(light.radius**2 - rho**2, 0.0))
                point = light.center + rho * (np.cos(phi) * tangent + np.sin(phi) * bitangent) + rim * axis
                out.append(
                    ("point", point, light.radiance * np.pi * light.radius**2 / n_env_directions, None)
                )
        else:
            points, normals = light.surface_points(n_env_directions, rng)
            for point, normal in zip(points, normals, strict=True):
                out.append(("patch", point, light.radiance * light.area / n_env_directions, normal))
    return out


def _view_fractions(n_nodes: int) -> np.ndarray:
    """Fractions (n + 1,) of the view chord where single scattering is sampled: 0, then half the
    nodes geometric from 1e-3 (optically thick media scatter near the entry point) and half
    uniform (optically thin ones all along the chord).  Against Mitsuba (tests/test_mitsuba.py),
    16 nodes: thin cube (sigma_t 0.24 mm^-1, 20 mm) +0.16% (+1.07% all geometric), marble +0.25%."""
    uniform = n_nodes // 2
    geometric = np.geomspace(1e-3, 1.0 - 1e-6, n_nodes - uniform)
    even = np.linspace(0.0, 1.0 - 1e-6, uniform + 1)[1:]
    merged = np.sort(np.concatenate([geometric, even]))
    return np.concatenate([[0.0], merged])


def _single_geometry(scene, hit_pos, normals, view_dirs, eta, eps, n_nodes, n_env_directions):
    """Single-scattering geometry per pixel (see ``Prepared``)."""
    mesh = scene.mesh
    n_pix = len(hit_pos)
    inward, cos_o, _ = refract(view_dirs, normals, eta)
    start = hit_pos - eps * normals
    inside, exit_t, _ = first_hit(mesh, start, inward)
    length = np.where(inside, exit_t, 0.0)
    fractions = _view_fractions(n_nodes)
    nodes = length[:, None] * fractions[None, :]  # (P, K+1)
    points = start[:, None, :] + nodes[..., None] * inward[:, None, :]
    lights = _single_scattering_lights(scene, n_env_directions)
    path = np.zeros((n_pix, len(lights), n_nodes + 1))
    cos_scatter = np.zeros_like(path)
    weight = np.zeros((n_pix, len(lights), n_nodes + 1, 3))
    flat = points.reshape(-1, 3)
    for li, (kind, vector, rgb, facing) in enumerate(lights):
        if kind == "directional":
            travel = np.broadcast_to(vector, flat.shape)
        else:
            travel = flat - vector
            travel = travel / np.linalg.norm(travel, axis=1, keepdims=True)
        hit, s_obs, faces = first_hit(mesh, flat, -travel)
        ok = hit & (s_obs > 0)
        n_i = mesh.face_normals[np.maximum(faces, 0)]
        cos_i = -np.einsum("ij,ij->i", travel, n_i)
        ok &= cos_i > 0
        entry = flat + np.where(ok, s_obs, 0.0)[:, None] * -travel
        if kind == "directional":
            power = np.broadcast_to(rgb, (len(flat), 3))
            visible = ok.copy()
            visible[ok] &= ~occluded(mesh, entry[ok] + eps * n_i[ok], -travel[ok])
        else:
            to_light = vector - entry
            dist = np.linalg.norm(to_light, axis=1)
            power = rgb[None, :] / np.maximum(dist, 1e-12)[:, None] ** 2
            if facing is not None:  # a lamp's patch: Lambertian emission, its front only
                cos_l = -np.einsum("ij,j->i", to_light, facing) / np.maximum(dist, 1e-12)
                power = power * np.maximum(cos_l, 0.0)[:, None]
            visible = ok.copy()
            visible[ok] &= ~occluded(mesh, entry[ok] + eps * n_i[ok], -travel[ok], dist[ok])
        refracted, cos_i_out, cos_i_in = refract(travel, n_i, eta)
        cos_i_in = np.maximum(cos_i_in, 1e-12)
        s_refracted = np.where(ok, s_obs, 0.0) * cos_i_out / cos_i_in  # seed eq. 9
        transmit = _fresnel(optics.fresnel_transmittance, np.clip(cos_i_out, 0, 1), eta)
        flux = transmit * cos_i_out / cos_i_in  # collimated flux density inside, per unit E
        w = np.where(visible, flux, 0.0)[:, None] * power
        toward_camera = -np.repeat(inward, n_nodes + 1, axis=0)
        mu = np.einsum("ij,ij->i", refracted, toward_camera)
        path[:, li] = (nodes.reshape(-1) + np.where(visible, s_refracted, 0.0)).reshape(n_pix, -1)
        cos_scatter[:, li] = np.clip(mu, -1, 1).reshape(n_pix, -1)
        weight[:, li] = w.reshape(n_pix, n_nodes + 1, 3)
    exit_factor = _fresnel(optics.fresnel_transmittance, cos_o, eta) / eta**2
    exit_factor = np.where(inside, exit_factor, 0.0)
    return nodes, path, cos_scatter, weight, exit_factor


def _is_integer(value) -> bool:
    """An integer, or a float with an integer value (not NaN, inf or bool)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return False
    return bool(np.isfinite(value)) and int(value) == value


# the radial bins' layout: n_bins log-spaced bins from the near-field radius this many samples
# would have (at near_field 2) to the object's diameter (see prepare's n_bins)
_REFERENCE_SAMPLES = 65536
_REFERENCE_NEAR_FIELD = 2.0


def prepare(
    scene: Scene,
    eta: float,
    n_samples: int = 65536,
    seed: int = 0,
    n_bins: int = 64,
    n_single_nodes: int = 32,
    single: bool = True,
    n_env_directions: int = 16,
    near_field: float = 2.0,
    chunk: int = 256,
    progress: bool = True,
    timings: dict | None = None,
    incidence_nodes=None,
) -> Prepared:
    """Do all material-independent work for ``scene`` once.

    Args:
        scene: mesh (mm), camera, lights.
        eta: relative index of refraction of the material to be rendered (fixed while fitting:
            it decides the refracted rays and Fresnel factors), in [1, 3].
        n_samples: surface area samples for the diffusion sum (accuracy/speed knob).
        seed: seed of the sample positions.
        n_bins: radial bins of the accelerated evaluation (accuracy/speed knob): log-spaced from
            the near-field radius of 65,536 samples to the object's diameter, a layout fixed by the
            geometry; more samples add bins below it (a smaller near field), fewer merge them.
        n_single_nodes: nodes along each refracted view ray for single scattering.
        single: whether to prepare the single-scattering term at all.
        n_env_directions: directions used for environment lighting (irradiance and single
            scattering).
        near_field: radius of the near-field disk, in units of the radius of one sample's share
            of the area, sqrt(area / (pi n_samples)).  Inside it the profile is integrated
            exactly against the pixel's own irradiance (no sample noise, and no bright edges
            from samples just across an edge); outside it the samples are summed.
        chunk: pixel arrays are padded to a multiple of this (times the devices): the exact
            mode's chunks.
        progress: show progress.
        timings: a dict to fill with the seconds of each stage (primary rays, surface samples
            and their irradiance, pixel irradiance, single scattering, histogram).
        incidence_nodes: None, or the outside cosines of a model tabulated over the light's entry
            angle (its ``incidence_nodes``, e.g. ``IncidenceTabulatedHalfSpace().incidence_nodes``):
            each sample's irradiance is also split among them by the cosine it arrives at, one
            histogram per node (K times the histogram's time and memory).
    Returns:
        a :class:`Prepared` pytree of fixed arrays; nothing in it depends on sigma_a, sigma_s, g.
    Raises:
        ValueError: bad settings, or a camera that sees nothing of the mesh.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a bssrdf_jax.Scene, got {type(scene).__name__}")
    try:
        eta = float(eta)
    except (TypeError, ValueError):
        raise ValueError(f"eta must be a number in [1, {ETA_MAX:g}], got {eta!r}") from None
    if not 1.0 <= eta <= ETA_MAX:  # (NaN fails too)
        raise ValueError(f"eta must lie in [1, {ETA_MAX:g}] (n_inside / n_outside), got {eta}")
    for name, value, low in (
        ("n_samples", n_samples, 16),
        ("n_bins", n_bins, 2),
        ("n_single_nodes", n_single_nodes, 1),
        ("n_env_directions", n_env_directions, 1),
        ("chunk", chunk, 1),
    ):
        if not _is_integer(value) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not isinstance(near_field, numbers.Real) or not np.isfinite(near_field) or near_field <= 0:
        raise ValueError(f"near_field must be a finite number > 0 (in sample radii), got {near_field!r}")
    if incidence_nodes is not None:
        from ..models._tabulated_incidence import check_incidence_nodes

        incidence_nodes = check_incidence_nodes(incidence_nodes)
    t_start = time.perf_counter()
    timings = {} if timings is None else timings
    clock = [t_start]

    def stage(name):
        now = time.perf_counter()
        timings[name] = now - clock[0]
        clock[0] = now

    rng = np.random.default_rng(seed)
    mesh = scene.mesh
    camera = scene.camera
    eps = 1e-5 * float(mesh.scale)

    origins, directions = camera.rays()
    hit, t, faces = first_hit(mesh, origins, directions)
    hit &= np.isfinite(t) & (t > 0)
    hidden = np.zeros_like(hit)
    for light in scene.lights:  # a lamp before the mesh: there the camera sees the lamp, as Mitsuba does
        if isinstance(light, SphereLight | RectLight):
            hidden |= hit & (light.distance(origins, directions) < t)
    hit &= ~hidden
    if not np.any(hit):
        raise ValueError(
            "the camera sees nothing of the mesh (no primary ray hits it"
            + (f"; a lamp hides all {int(hidden.sum())} pixels that would)" if np.any(hidden) else ")")
        )
    if np.any(hidden):
        _log(progress, f"{int(hidden.sum())} pixels of the object lie behind a lamp and are left out")
    pixel_index = np.flatnonzero(hit)
    normals = mesh.face_normals[faces[hit]]
    view = directions[hit]
    hit_pos = origins[hit] + t[hit, None] * view
    cos_o = np.clip(-np.einsum("ij,ij->i", view, normals), 0.0, 1.0)
    diffuse_exit = _fresnel(optics.fresnel_transmittance, cos_o, eta) / np.pi
    _log(progress, f"{len(pixel_index)} of {len(hit)} pixels see the object")
    stage("primary rays")

    sample_pos, sample_nrm, sample_area = stratified_surface_samples(mesh, int(n_samples), rng)
    sample_e_nodes = _sample_irradiance(
        scene, sample_pos, sample_nrm, eta, eps, rng, n_env_directions, incidence_nodes
    )
    sample_e = sample_e_nodes if incidence_nodes is None else sample_e_nodes.sum(1)
    sample_power = sample_e * sample_area
    near_radius = float(near_field * np.sqrt(sample_area / np.pi))
    stage("surface samples")
    pixel_e_nodes = _sample_irradiance(
        scene, hit_pos, normals, eta, eps, rng, n_env_directions, incidence_nodes
    )
    pixel_e = pixel_e_nodes if incidence_nodes is None else pixel_e_nodes.sum(1)
    pixel_direct = _sample_irradiance(scene, hit_pos, normals, 1.0, eps, rng, n_env_directions)

    constant = np.zeros((len(pixel_index), 3))
    if eta != 1.0:  # the smooth boundary's mirror image of the environment and of any lamp
        constant = _mirror_reflection(scene, hit_pos + eps * normals, view + 2.0 * cos_o[:, None] * normals)
        constant *= _fresnel(optics.fresnel_reflectance, cos_o, eta)[:, None]

    stage("pixel irradiance")
    ss = (None,) * 5
    if single:
        ss = _single_geometry(scene, hit_pos, normals, view, eta, eps, int(n_single_nodes), n_env_directions)
        if not np.any(ss[3]):
            _log(progress, "no light reaches the inside along view rays: single scattering skipped")
            ss = (None,) * 5

    # pad pixel arrays to a multiple of chunk x devices (padding writes to a dummy slot)
    n_dev = len(jax.devices())
    n_pix = len(pixel_index)
    block = int(chunk) * n_dev
    padded = -(-n_pix // block) * block
    pad = padded - n_pix

    def padp(a, value=0.0):
        if a is None:
            return None
        widths = [(0, pad)] + [(0, 0)] * (a.ndim - 1)
        return np.pad(a, widths, constant_values=value)

    pixel_index = padp(pixel_index, camera.height * camera.width)
    hit_pos_p = padp(hit_pos)
    diameter = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    # the bins' layout depends on the geometry only (RadialBins.anchored): with a layout tied to
    # n_samples, renders of one scene at two sample counts differed by their binning errors
    # (0.16% vs 0.2% of the unlit faces' light at 65,536 vs 262,144 samples), which biased fits
    # of one against the other
    reference_first = _REFERENCE_NEAR_FIELD * np.sqrt(sample_area * n_samples / (np.pi * _REFERENCE_SAMPLES))
    last = max(diameter, 2 * near_radius, 2 * reference_first) * 1.001
    bins = RadialBins.anchored(near_radius, last, reference_first, int(n_bins))
    edges = bins.edges

    dtype = jnp.result_type(float)
    sp = jnp.asarray(sample_pos, dtype)
    spow = jnp.asarray(sample_power, dtype)
    edges_j = jnp.asarray(edges, dtype)
    stage("single scattering")
    # one histogram per incidence node (the histogram is linear in the power: their sum is the total)
    powers = (
        [sample_power] if incidence_nodes is None else list(np.moveaxis(sample_e_nodes * sample_area, 1, 0))
    )
    pixel_parts = [pixel_e] if incidence_nodes is None else list(np.moveaxis(pixel_e_nodes, 1, 0))
    histograms = []
    with tqdm(total=n_pix * len(powers), desc="distance histogram", disable=not progress, leave=False) as bar:
        for power, pixel_part in zip(powers, pixel_parts, strict=True):
            hist, in_disk = radial_histogram(
                hit_pos, sample_pos, power, bins, progress=bar.update, return_disk_count=True
            )
            # the near-field control variate (class docstring): bin 0 (the disk) becomes
            # E_o pi r^2 + sum_(disk) (E_i - E_o) dA, which needs each pixel's count of samples in the disk
            hist[:, 0, :] += pixel_part * (np.pi * near_radius**2 - sample_area * in_disk[:, None])
            histograms.append(np.pad(hist, [(0, pad), (0, 0), (0, 0)]))
    hist = histograms[0] if incidence_nodes is None else np.sum(histograms, axis=0)
    stage("histogram")
    _log(progress, f"histogram of {n_pix} x {n_samples} distances in {timings['histogram']:.1f} s")
    _log(progress, f"prepared in {time.perf_counter() - t_start:.1f} s")
    timings["total"] = time.perf_counter() - t_start

    settings = (
        ("n_samples", int(n_samples)),
        ("n_bins", int(n_bins)),
        ("n_single_nodes", int(n_single_nodes)),
        ("single", bool(single)),
        ("n_env_directions", int(n_env_directions)),
        ("near_field", float(near_field)),
        ("chunk", int(chunk)),
        ("eta", eta),
    ) + (() if incidence_nodes is None else (("incidence_nodes", incidence_nodes),))
    as_j = lambda a: None if a is None else jnp.asarray(a, dtype)  # noqa: E731
    prepared = Prepared(
        pixel_index=jnp.asarray(pixel_index, jnp.int32),
        position=as_j(hit_pos_p),
        diffuse_exit=as_j(padp(diffuse_exit)),
        exit_cosine=as_j(padp(cos_o)),
        bin_edges=edges_j,
        histogram=jnp.asarray(np.moveaxis(hist, -1, 0), dtype),
        sample_position=sp,
        sample_power=spow,
        pixel_irradiance=as_j(padp(pixel_e)),
        pixel_irradiance_direct=as_j(padp(pixel_direct)),
        ss_nodes=as_j(padp(ss[0])),
        ss_path=as_j(padp(ss[1])),
        ss_cos=as_j(padp(ss[2])),
        ss_weight=as_j(padp(ss[3])),
        ss_exit=as_j(padp(ss[4])),
        constant=as_j(padp(constant)),
        height=camera.height,
        width=camera.width,
        eta=eta,
        near_radius=near_radius,
        n_pixels=n_pix,
        settings=settings,
        seed=jnp.asarray(int(seed), jnp.int32),
        incidence_histogram=None
        if incidence_nodes is None
        else jnp.asarray(np.stack([np.moveaxis(h, -1, 0) for h in histograms]), dtype),
        incidence_sample_power=None if incidence_nodes is None else jnp.asarray(np.stack(powers), dtype),
        incidence_nodes=incidence_nodes,
    )
    return shard_pixels(prepared)


_PIXEL_FIELDS = (
    "pixel_index",
    "position",
    "diffuse_exit",
    "exit_cosine",
    "histogram",
    "pixel_irradiance",
    "pixel_irradiance_direct",
    "ss_nodes",
    "ss_path",
    "ss_cos",
    "ss_weight",
    "ss_exit",
    "constant",
)


def pixel_mesh():
    """A 1-D device mesh over ``jax.devices()`` named "pixels" (None with one device)."""
    devices = jax.devices()
    if len(devices) == 1:
        return None
    return jax.sharding.Mesh(np.array(devices), ("pixels",))


def shard_pixels(prepared: Prepared) -> Prepared:
    """Place the per-pixel arrays sharded over all devices (sample arrays replicated)."""
    mesh = pixel_mesh()
    if mesh is None:
        return prepared
    spec = jax.sharding.PartitionSpec("pixels")
    sharded = jax.sharding.NamedSharding(mesh, spec)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    channel_first = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "pixels"))
    updates = {}
    for field in _PIXEL_FIELDS:
        value = getattr(prepared, field)
        if value is not None:
            updates[field] = jax.device_put(value, channel_first if field == "histogram" else sharded)
    if prepared.incidence_histogram is not None:
        node_channel_first = jax.sharding.NamedSharding(
            mesh, jax.sharding.PartitionSpec(None, None, "pixels")
        )
        updates["incidence_histogram"] = jax.device_put(prepared.incidence_histogram, node_channel_first)
        updates["incidence_sample_power"] = jax.device_put(prepared.incidence_sample_power, replicated)
    for field in ("bin_edges", "sample_position", "sample_power", "seed"):
        updates[field] = jax.device_put(getattr(prepared, field), replicated)
    return eqx.tree_at(lambda p: [getattr(p, f) for f in updates], prepared, list(updates.values()))
