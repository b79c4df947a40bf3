"""The fit's option groups: how the profile rungs render, and how the exact rungs trace their tables.

Each is a frozen dataclass of keyword-only settings with defaults; pass one to
:func:`fitting.fit` as ``render=`` or ``tables=`` (``dataclasses.replace`` derives variants).
"""

from __future__ import annotations

import dataclasses

__all__ = ["NOISE_CORRECTIONS", "Render", "TABLE_RELATIVE_STD", "Tables"]

NOISE_CORRECTIONS = ("auto", "always", "never")

# A path table's pixel whose relative Monte Carlo std exceeds this is left out of a one-object fit.
# Such a pixel (an unlit face far from the light: a camera path rarely reaches the lit region) has
# a heavy-tailed estimate: its typical value lies below its mean and its variance estimate is too
# small, so a Gaussian likelihood pulls the fit.  Measured on the 64 px marble cube against
# Mitsuba (256 spp table, fit from the truth): all pixels sigma_a +60/+18/+4% (z = 8.0/4.5/1.4);
# pixels under 10%: sigma_a -6/+6/+1% (|z| <= 0.5).  A layered object is fitted whole (on the
# two-layer sphere the screen dropped the dim band where light crossed the core and biased its
# blue coefficients 26-28% low; docs/validation.md).
TABLE_RELATIVE_STD = 0.1


@dataclasses.dataclass(frozen=True, kw_only=True)
class Render:
    """How the profile rungs render (a :func:`bssrdf_jax.prepare`-d scene and a model).

    Args:
        n_samples: surface samples of a preparation (made by the fit from a Scene).
        seed: their seed.
        mode: ``"binned"`` (default) or ``"exact"``.
        terms: None (every term of the model), or some of ``"diffusion"``, ``"single"``.
        single_intervals: with g fixed and binned mode, single scattering tabulated over this
            many path-length intervals (one matrix product per evaluation); None: direct.
        renderer_error: the binned renderer's own sampling error in the likelihood: ``"auto"``
            (estimated from ``error_preparations`` re-preparations and kept where it matters:
            the default), None (the targets' noise only), or a :class:`fitting.RendererError`.
        error_preparations: re-preparations behind ``"auto"`` (>= 3).
        discrepancy: None or a :class:`fitting.ModelDiscrepancy` (a smooth multiplicative model
            error, marginalised).
    """

    n_samples: int = 65536
    seed: int = 0
    mode: str = "binned"
    terms: tuple | None = None
    single_intervals: int | None = 64
    renderer_error: object = "auto"
    error_preparations: int = 4
    discrepancy: object = None

    def __post_init__(self):
        if int(self.n_samples) != self.n_samples or self.n_samples < 16:
            raise ValueError(f"Render.n_samples must be an integer >= 16, got {self.n_samples}")
        if self.mode not in ("binned", "exact"):
            raise ValueError(f"Render.mode must be 'binned' or 'exact', got {self.mode!r}")
        if self.single_intervals is not None and (
            int(self.single_intervals) != self.single_intervals or self.single_intervals < 2
        ):
            raise ValueError(f"single_intervals must be None or an integer >= 2, got {self.single_intervals}")
        if int(self.error_preparations) != self.error_preparations or self.error_preparations < 3:
            raise ValueError(
                f"Render.error_preparations must be an integer >= 3, got {self.error_preparations}"
            )
        if isinstance(self.renderer_error, str) and self.renderer_error != "auto":
            raise ValueError(
                f"Render.renderer_error must be 'auto', None or a RendererError, got {self.renderer_error!r}"
            )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tables:
    """How the exact rungs trace their path tables (:func:`bssrdf_jax.trace_paths`).

    Args:
        spp: camera paths per pixel and extinction node.
        max_spp: pixels noisier than 5% get more paths, up to this (None: every pixel ``spp``).
        spread: a table's ladder covers the guess's extinctions / spread .. x spread.
        max_rounds: tables traced at most while the optimum lies outside a table or near a
            ladder's end.
        seed: the tables' seed.
        table_error: ``"auto"`` (the default: each table is traced as 4 splits of its paths, pooled,
            and where the tables' noise matters against the image's their correlated error is
            estimated from fits on the splits), 0 (each table's per-pixel variance only) or N >= 3
            (N splits, the error always estimated).  The splits cost nothing: ``spp`` is rounded
            up to a multiple of N (>= 2 paths each), and no path is traced twice.
        noise_correction: with pooled tables, ``"auto"`` (the estimate of smaller estimated mean
            square error), ``"always"`` (noise-corrected) or ``"never"`` (pooled least squares).
        screen: leave out pixels whose table estimate has a larger relative std (one object;
            default :data:`TABLE_RELATIVE_STD`); None keeps every pixel (a layered object's default).
        joint_albedos: albedo nodes per region of a two-region table.
        widen: trace a wider table where an interval runs off the ladder (the honest interval
            needs the likelihood beyond it).
        executor: a :class:`concurrent.futures.Executor` that runs the walks (None: a thread
            pool over this machine's cores; ``dask.distributed.Client(...).get_executor()``: a
            cluster).  The tables, hence the fit, do not depend on it.
    """

    spp: int = 256
    max_spp: int | None = None
    spread: float = 2.0
    max_rounds: int = 3
    seed: int = 0
    table_error: object = "auto"
    noise_correction: str = "auto"
    screen: float | None | str = "default"
    joint_albedos: int = 12
    widen: bool = True
    executor: object = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        if int(self.spp) != self.spp or self.spp < 2:
            raise ValueError(f"Tables.spp must be an integer >= 2, got {self.spp}")
        if self.max_spp is not None and (int(self.max_spp) != self.max_spp or self.max_spp < self.spp):
            raise ValueError(
                f"Tables.max_spp must be None or an integer >= spp ({self.spp}), got {self.max_spp}"
            )
        if not self.spread > 1:
            raise ValueError(f"Tables.spread must be > 1, got {self.spread}")
        if int(self.max_rounds) != self.max_rounds or self.max_rounds < 1:
            raise ValueError(f"Tables.max_rounds must be an integer >= 1, got {self.max_rounds}")
        error = self.table_error
        if not (error == "auto" or (isinstance(error, int) and (error == 0 or error >= 3))):
            raise ValueError(f"Tables.table_error must be 0, 'auto' or an integer >= 3, got {error!r}")
        if self.noise_correction not in NOISE_CORRECTIONS:
            raise ValueError(
                f"Tables.noise_correction must be one of {NOISE_CORRECTIONS}, got {self.noise_correction!r}"
            )
        if self.screen not in (None, "default") and not (
            isinstance(self.screen, float | int) and self.screen > 0
        ):
            raise ValueError(f"Tables.screen must be > 0 or None, got {self.screen!r}")

    def screen_for(self, layered: bool) -> float | None:
        if self.screen == "default":
            return None if layered else TABLE_RELATIVE_STD
        return self.screen
