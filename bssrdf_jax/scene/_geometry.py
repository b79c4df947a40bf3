"""Ray casting helpers (numpy + trimesh/embree).  Nothing here depends on the material."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import trimesh

_THREADS = max(1, os.cpu_count() or 1)
_MIN_RAYS_PER_THREAD = 32768
_pool: ThreadPoolExecutor | None = None


def _cast(query, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """``query`` (a trimesh ray method) over the rays, split across the cores: Embree releases
    the GIL (1M rays on 2 cores: 0.42 s serial, 0.17 s on two threads)."""
    global _pool
    n = len(origins)
    parts = min(_THREADS, n // _MIN_RAYS_PER_THREAD)
    if parts < 2:
        return query(origins, directions)
    if _pool is None:
        _pool = ThreadPoolExecutor(_THREADS, thread_name_prefix="bssrdf-rays")
    query(origins[:1], directions[:1])  # the mesh's acceleration structure is built lazily: once, here
    bounds = np.linspace(0, n, parts + 1).astype(int)
    chunks = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    return np.concatenate(list(_pool.map(lambda c: query(origins[c], directions[c]), chunks)))


def first_hit(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray):
    """First intersection of each ray: (hit mask, distance t, face index).  Rays are unit length."""
    faces = _cast(mesh.ray.intersects_first, origins, directions)
    hit = faces >= 0
    t = np.full(len(origins), np.inf)
    if np.any(hit):
        f = faces[hit]
        normals = mesh.face_normals[f]
        v0 = mesh.vertices[mesh.faces[f, 0]]
        denom = np.einsum("ij,ij->i", directions[hit], normals)
        denom = np.where(np.abs(denom) < 1e-12, 1e-12, denom)
        t[hit] = np.einsum("ij,ij->i", v0 - origins[hit], normals) / denom
    return hit, t, faces


def occluded(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray, max_distance=None):
    """Whether each ray hits the mesh (before ``max_distance`` when given)."""
    if max_distance is None:
        return _cast(mesh.ray.intersects_any, origins, directions)
    hit, t, _ = first_hit(mesh, origins, directions)
    return hit & (t < max_distance)


def refract(directions: np.ndarray, normals: np.ndarray, eta: float):
    """Refract unit ``directions`` arriving at a surface with outward unit ``normals`` into a medium
    of relative index ``eta`` (Snell).  Returns (refracted unit directions, cos_i, cos_t)."""
    cos_i = -np.einsum("ij,ij->i", directions, normals)
    cos_i = np.clip(cos_i, 0.0, 1.0)
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - (1.0 - cos_i**2) / eta**2))
    refracted = directions / eta + (cos_i / eta - cos_t)[:, None] * normals
    refracted /= np.linalg.norm(refracted, axis=1, keepdims=True)
    return refracted, cos_i, cos_t


# Roberts' R2 sequence: the low-discrepancy lattice of the plastic number (good in 2-D).
_R2 = (0.7548776662466927, 0.5698402909980532)


def stratified_surface_samples(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator):
    """``n`` stratified area samples of the surface.

    Samples are allotted to faces systematically over the cumulative area (so each face gets its
    share to within one sample), and placed within each face on a randomly shifted R2 lattice
    folded into the triangle: unbiased (Cranley-Patterson rotation) with far less clumping than
    independent uniform points, which is what the dipole sum's variance depends on.

    Returns positions (n, 3), outward face normals (n, 3) and the area each sample stands for
    (total area / n, mm^2)."""
    areas = mesh.area_faces
    cumulative = np.cumsum(areas)
    total = cumulative[-1]
    u = (np.arange(n) + rng.random(n)) / n * total
    faces = np.minimum(np.searchsorted(cumulative, u, side="right"), len(areas) - 1)
    first = np.searchsorted(faces, faces, side="left")  # faces is sorted: rank within the face
    rank = np.arange(n) - first
    shift = rng.random((len(areas), 2))
    a = np.mod(shift[faces, 0] + rank * _R2[0], 1.0)
    b = np.mod(shift[faces, 1] + rank * _R2[1], 1.0)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    tri = mesh.triangles[faces]
    positions = tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])
    return positions, mesh.face_normals[faces], total / n


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit directions (spherical Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0**0.5) * k
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def cosine_directions(normals: np.ndarray, n_per: int, rng: np.random.Generator) -> np.ndarray:
    """Stratified cosine-weighted directions about each normal: (len(normals), n_per, 3)."""
    m = len(normals)
    side = int(np.ceil(np.sqrt(n_per)))
    cells = np.arange(n_per)
    u1 = ((cells % side)[None, :] + rng.random((m, n_per))) / side
    u2 = ((cells // side)[None, :] + rng.random((m, n_per))) / np.ceil(n_per / side)
    r = np.sqrt(u1)
    phi = 2 * np.pi * u2
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1 - u1))], axis=-1)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    tangent = np.cross(normals, helper)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    bitangent = np.cross(normals, tangent)
    return (
        local[..., 0:1] * tangent[:, None]
        + local[..., 1:2] * bitangent[:, None]
        + local[..., 2:3] * normals[:, None]
    )
