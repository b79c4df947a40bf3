"""JAX's persistent compilation cache: compiled programs reused across processes.

A CPU executable is only written to the cache when both of JAX's thresholds are zeroed
(``jax_persistent_cache_min_compile_time_secs = 0`` and ``..._min_entry_size_bytes = -1``): with
the directory alone next to nothing is stored (measured: a toy program's first call 5.4 s cold,
1.05 s warm with both set, 2.7 s with the directory alone).  The command line and the long entry
points (:func:`fitting.fit`, :func:`bssrdf_jax.trace_paths`) call :func:`enable_compilation_cache`;
a user who configured JAX's cache already keeps theirs, and ``BSSRDF_JAX_COMPILATION_CACHE=off``
turns it off.

Compiled programs also cost memory maps: on Linux each CPU executable maps its code separately, and
a process that compiles more than ``vm.max_map_count`` (65,530 by default) maps fails with "LLVM
compilation error: Cannot allocate memory" (measured: an own-shape fit of a new image size adds
about 1,300 maps; the sixth scene of a benchmark failed so).  :func:`relieve_memory_maps` clears
JAX's in-memory caches when a process nears that limit; :func:`fitting.fit` calls it first.
"""

from __future__ import annotations

import gc
import os
from pathlib import Path

import jax

__all__ = ["compilation_cache_dir", "enable_compilation_cache", "relieve_memory_maps"]

_OFF = ("0", "off", "false", "no", "")


def compilation_cache_dir() -> Path:
    """Where the cache lives: ``$BSSRDF_JAX_COMPILATION_CACHE`` (a folder), else
    ``$BSSRDF_JAX_CACHE/xla`` or ``~/.cache/bssrdf-jax/xla``."""
    chosen = os.environ.get("BSSRDF_JAX_COMPILATION_CACHE")
    if chosen and chosen.lower() not in _OFF:
        return Path(chosen).expanduser()
    root = os.environ.get("BSSRDF_JAX_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "bssrdf-jax") / "xla"


def enable_compilation_cache(path=None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default
    :func:`compilation_cache_dir`) with both thresholds zeroed, so that every compiled program is
    stored and a later process loads it instead of compiling.

    Does nothing (returns the folder in use, or None) when JAX already has a cache folder, or
    when ``BSSRDF_JAX_COMPILATION_CACHE`` is ``off`` (or ``0``).  Returns the folder."""
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    setting = os.environ.get("BSSRDF_JAX_COMPILATION_CACHE")
    if path is None and setting is not None and setting.lower() in _OFF:
        return None
    folder = Path(path).expanduser() if path is not None else compilation_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: compile as usual
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return folder


MAP_SHARE = 0.5  # clear once this share of the kernel's map limit is in use


def relieve_memory_maps(share: float = MAP_SHARE) -> bool:
    """Clear JAX's in-memory caches of compiled programs (``jax.clear_caches``) when this process
    uses at least ``share`` of the kernel's memory-map limit (module docstring); the programs a
    later call needs are compiled again, or loaded from the persistent cache.  Returns whether it
    cleared.  Where the counts cannot be read (not Linux), does nothing."""
    try:
        limit = int(Path("/proc/sys/vm/max_map_count").read_text())
        with open("/proc/self/maps", "rb") as maps:
            count = sum(1 for _ in maps)
    except (OSError, ValueError):
        return False
    if count < share * limit:
        return False
    jax.clear_caches()
    gc.collect()
    return True
