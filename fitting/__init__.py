"""fitting: recover sigma_a and sigma_s (mm^-1) from images, by least squares and by MCMC.

``fit(targets, prepared, ...)`` returns a :class:`FitResult` (optimistix Levenberg-Marquardt by
default, Laplace covariance, identifiability diagnostics); ``fit_own_shape(targets, scene)``
fits with exact transport in the object's own shape (path tables, :mod:`bssrdf_jax.transport`);
``fit_layers(targets, layered_scene, free)`` the coefficients of one or two regions of a layered
object (``mcmc_layers`` samples them);
``renderer_error(targets, scene, prepared, fit_result)`` the binned renderer's own error as a
low-rank covariance that ``fit(..., renderer_error=...)`` carries into the likelihood, and
``model_discrepancy(targets, prepared, fit_result)`` a smooth multiplicative model error
(``fit(..., discrepancy=...)``);
``mcmc(targets, prepared, fit_result)`` an :class:`MCMCResult` (emcee, with acceptance and
autocorrelation diagnostics), made of
``log_posterior`` (the fitted problem's flat, vectorised log-probability) and ``sample`` (emcee
over any log-probability).
"""

from ._adequacy import Adequacy
from ._batch import fit_batch
from ._discrepancy import ModelDiscrepancy, model_discrepancy
from ._layers import LayeredFit, fit_layers, mcmc_layers
from ._least_squares import (
    SOLVERS,
    TABLE_RELATIVE_STD,
    FitResult,
    IdentifiabilityWarning,
    InadequateModelWarning,
    OutsideTableError,
    fit,
)
from ._mcmc import (
    DEFAULT_PRIOR_BOUNDS,
    ChainTooShortWarning,
    LogPosterior,
    MCMCResult,
    log_posterior,
    mcmc,
    sample,
)
from ._own_shape import OwnShapeFit, fit_own_shape
from ._problem import default_initial_material
from ._renderer_error import RendererError, pool_table_error, renderer_error

__all__ = [
    "DEFAULT_PRIOR_BOUNDS",
    "Adequacy",
    "SOLVERS",
    "TABLE_RELATIVE_STD",
    "ChainTooShortWarning",
    "FitResult",
    "IdentifiabilityWarning",
    "InadequateModelWarning",
    "LayeredFit",
    "LogPosterior",
    "OutsideTableError",
    "OwnShapeFit",
    "MCMCResult",
    "ModelDiscrepancy",
    "RendererError",
    "default_initial_material",
    "fit",
    "fit_batch",
    "fit_layers",
    "fit_own_shape",
    "log_posterior",
    "mcmc",
    "mcmc_layers",
    "model_discrepancy",
    "pool_table_error",
    "renderer_error",
    "sample",
]
