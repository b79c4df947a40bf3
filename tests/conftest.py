"""Shared fixtures and the two tiers.

``python -m pytest`` runs the default tier (every public capability at small sizes, minutes);
``python -m pytest -m slow`` the validation tier (the heavy checks: grids, calibrations, high-spp
comparisons with Mitsuba).  Both reuse compiled programs across runs through JAX's persistent
compilation cache (``.pytest_cache/jax-compilation``; ``BSSRDF_JAX_COMPILATION_CACHE`` moves it,
``=off`` disables it).
"""

import gc
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

# a default-tier test slower than this is listed at the end of the run (no assertion)
SLOW_REPORT_SECONDS = 20.0


_NUMBA_KERNELS = {  # warm-up group -> (package folder, a kernel whose cache index says it is compiled)
    "walk": ("transport", "_walk.walk_pixels-*.nbi"),
    "layered": ("transport", "_layered_walk.walk_layered_pixels-*.nbi"),
    "prepare": ("scene", "_histogram._walk-*.nbi"),
}


def _warm_numba_kernels(config):
    """On the xdist controller, before the workers start: compile the numba kernels not yet in
    their on-disk cache, the groups side by side (tests/_warm_numba.py), so that each compiles
    once rather than in both workers at once (a cold run's walk compiled for 26 s per worker)."""
    workers = getattr(config.option, "numprocesses", None)
    if hasattr(config, "workerinput") or not workers or workers in (0, 1, "0", "1"):
        return
    package = Path(config.rootpath) / "bssrdf_jax"
    cold = [
        group
        for group, (folder, pattern) in _NUMBA_KERNELS.items()
        if not any((package / folder / "__pycache__").glob(pattern))
    ]
    script = Path(__file__).with_name("_warm_numba.py")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(config.rootpath), os.environ.get("PYTHONPATH", "")]),
    }
    # two processes for two cores: the walk (the longest compile) beside the others
    batches = [[g for g in cold if g == "walk"], [g for g in cold if g != "walk"]]
    running = [
        subprocess.Popen([sys.executable, str(script), *batch], cwd=config.rootpath, env=env)
        for batch in batches
        if batch
    ]
    for process in running:
        process.wait()  # a failure here shows again, with its traceback, in the tests that walk


# the files with the longest cold runs first, the rest in their order: xdist hands out files in
# collection order, so the workers finish together (longest first) instead of one running the
# longest file last (measured: a 24 s tail on a 290 s cold run)
_LONGEST_FIRST = (
    "test_fitting.py", "test_transport.py", "test_extremes.py", "test_profiles.py", "test_render.py",
    "test_mitsuba.py", "test_physics.py", "test_io_cli.py",
)  # fmt: skip


def pytest_collection_modifyitems(session, config, items):
    rank = {name: k for k, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


def pytest_configure(config):
    _warm_numba_kernels(config)
    setting = os.environ.get("BSSRDF_JAX_COMPILATION_CACHE")
    if setting is None or setting.lower() not in ("0", "off", "false", "no", ""):
        folder = Path(setting) if setting else Path(config.rootpath) / ".pytest_cache" / "jax-compilation"
        from bssrdf_jax import enable_compilation_cache

        enable_compilation_cache(folder)


_SLOW_DEFAULTS = []  # (test id, seconds) of default-tier tests over SLOW_REPORT_SECONDS


def pytest_runtest_logreport(report):
    if report.when == "call" and report.duration > SLOW_REPORT_SECONDS and "slow" not in report.keywords:
        _SLOW_DEFAULTS.append((report.nodeid, report.duration))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if _SLOW_DEFAULTS:
        terminalreporter.section(f"default-tier tests over {SLOW_REPORT_SECONDS:.0f} s")
        for nodeid, seconds in sorted(_SLOW_DEFAULTS, key=lambda item: -item[1]):
            terminalreporter.write_line(f"{seconds:7.1f} s  {nodeid}")


def _mapped_regions() -> tuple[int, int] | None:
    """(memory mappings of this process, the kernel's limit), where Linux says; else None."""
    try:
        with open("/proc/self/maps") as maps, open("/proc/sys/vm/max_map_count") as limit:
            return sum(1 for _ in maps), int(limit.read())
    except (OSError, ValueError):
        return None


def _release_compiled_code():
    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True)
def _release_compiled_code_near_the_limit():
    """Free the compiled XLA executables once the process's memory mappings pass half the kernel's
    limit.  Each executable holds a few mappings for its machine code, and jit caches keep them
    all: the whole suite in one process once reached Linux's vm.max_map_count (65,530 mappings)
    and the next compile segfaulted.  (Freed only then: programs that later tests share stay
    compiled.)"""
    yield
    regions = _mapped_regions()
    if regions is not None and regions[0] > regions[1] // 2:
        _release_compiled_code()


@pytest.fixture
def x64():
    """Run a test with float64 enabled (gradient checks), restoring the default afterwards."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


def finite_difference(f, x, rel_step=1e-5):
    """Second-order finite difference of a scalar function of a scalar x >= 0.

    Central where x - h >= 0, otherwise the one-sided second-order stencil, so that the domain
    edge x = 0 (albedo 1, no scattering) can be checked without leaving the domain.
    """
    h = rel_step * max(abs(x), 1e-3)
    if x - h >= 0:
        return (f(x + h) - f(x - h)) / (2 * h)
    return (-3 * f(x) + 4 * f(x + h) - f(x + 2 * h)) / (2 * h)


def well_conditioned_fd(f, x, rel_step=1e-5):
    """(estimate, ok): a finite difference and whether two step sizes agree (conditioning)."""
    coarse = finite_difference(f, x, rel_step)
    fine = finite_difference(f, x, rel_step / 2)
    scale = max(abs(fine), 1e-300)
    h = rel_step / 2 * max(abs(x), 1e-3)
    # the change of f over the step must stand well above float64 rounding of f itself
    resolved = abs(fine) * h >= 1e-8 * abs(f(x))
    return fine, bool(np.isfinite(fine) and resolved and abs(coarse - fine) <= 1e-7 * scale)


def assert_coefficient_gradients(f, sigma_a, sigma_s, rtol=1e-6):
    """``jax.grad`` of a scalar ``f(sigma_a, sigma_s)`` (each (3,)) against central differences
    of relative step 1e-6, per coefficient and channel (run under ``x64``)."""
    grads = jax.jit(jax.grad(f, argnums=(0, 1)))(sigma_a, sigma_s)  # jitted: eager op-by-op is slow
    f = jax.jit(f)
    for which, grad in enumerate(grads):
        for c in range(3):
            x = [np.array(sigma_a, np.float64), np.array(sigma_s, np.float64)]
            h = 1e-6 * x[which][c]
            x[which][c] += h
            up = float(f(*x))
            x[which][c] -= 2 * h
            fd = (up - float(f(*x))) / (2 * h)
            np.testing.assert_allclose(float(grad[c]), fd, rtol=rtol)


def run_with_host_devices(script: str, devices: int, timeout: int = 600) -> str:
    """Run ``python -c script`` in a fresh process with ``devices`` forced CPU devices; its stdout."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout
