"""Exact transport in the object's own shape: camera paths through the mesh, stored per pixel on a
(sigma_t, albedo) grid, evaluated in JAX (:class:`PathTable`, made by :func:`trace_paths`); for a
layered object (:class:`bssrdf_jax.LayeredScene`) the same per free region, or for two regions at
once (:class:`JointPathTable`, made by :func:`trace_joint_paths`).

Every walk runs as independent tasks on a :class:`concurrent.futures.Executor` (``executor=``:
default a thread pool over :func:`default_workers` cores; a ``dask.distributed`` client's
``get_executor()`` for a cluster); a table does not depend on where it ran.

Units: mm, mm^-1.
"""

from ._dispatch import default_workers
from ._joint_table import JointPathTable, pool_joint_tables, trace_joint_paths
from ._path_table import (
    DEFAULT_SIGMA_T_RATIO,
    PathTable,
    ladder_nodes,
    pool_tables,
    render_direct,
    retrace_paths,
    sigma_t_smoothing,
    trace_paths,
    walk_direct,
)

__all__ = [
    "DEFAULT_SIGMA_T_RATIO",
    "JointPathTable",
    "PathTable",
    "default_workers",
    "ladder_nodes",
    "pool_joint_tables",
    "pool_tables",
    "render_direct",
    "retrace_paths",
    "sigma_t_smoothing",
    "trace_joint_paths",
    "trace_paths",
    "walk_direct",
]
