"""fitting: recover sigma_a and sigma_s (mm^-1) from images, by least squares and by MCMC.

``fit(targets, scene)`` fits whichever rung of the ladder the scene needs (a profile model, exact
transport in the object's own shape, the regions of a layered object) and returns one
:class:`FitResult`: the coefficients, Laplace errors, intervals from the profile likelihood (a
bound, or "unconstrained", where the image does not tell), the adequacy verdict, the
identifiability report, and what each rung cost and scored.  ``mcmc(result)`` samples its posterior
with emcee (:class:`MCMCResult`, with diagnostics); ``answers(result, chain)`` puts the two side
by side per coefficient and says where they disagree.  Options travel in groups: :class:`Solver`,
:class:`Render` (the profile rungs), :class:`Tables` (the exact rungs).

Helpers: ``renderer_error(result, scenes)`` and ``model_discrepancy(result)`` (low-rank terms for
``Render(renderer_error=..., discrepancy=...)``), ``log_posterior`` and ``sample`` (emcee over any
log-probability).  Many independent targets: ``executor.map(lambda t: fit(t, scene), targets)``
with any ``concurrent.futures.Executor`` (a ``dask.distributed.Client``'s for a cluster).
"""

from ._adequacy import Adequacy
from ._answers import Answer, answers
from ._discrepancy import ModelDiscrepancy, model_discrepancy
from ._efficiency import Efficiency
from ._fit import EXACT, MODEL_CHOICES, fit
from ._intervals import Interval
from ._mcmc import (
    DEFAULT_PRIOR_BOUNDS,
    ChainTooShortWarning,
    LogPosterior,
    MCMCResult,
    log_posterior,
    mcmc,
    sample,
)
from ._options import TABLE_RELATIVE_STD, Render, Tables
from ._renderer_error import RendererError, renderer_error
from ._result import FitResult, IdentifiabilityWarning, InadequateModelWarning, OutsideTableError
from ._solve import SOLVERS, Solver

__all__ = [
    "DEFAULT_PRIOR_BOUNDS",
    "EXACT",
    "MODEL_CHOICES",
    "SOLVERS",
    "TABLE_RELATIVE_STD",
    "Adequacy",
    "Answer",
    "ChainTooShortWarning",
    "Efficiency",
    "FitResult",
    "IdentifiabilityWarning",
    "InadequateModelWarning",
    "Interval",
    "LogPosterior",
    "MCMCResult",
    "ModelDiscrepancy",
    "OutsideTableError",
    "Render",
    "RendererError",
    "Solver",
    "Tables",
    "answers",
    "fit",
    "log_posterior",
    "mcmc",
    "model_discrepancy",
    "renderer_error",
    "sample",
]
