"""The fitting problem: targets, prepared scenes, the parameterisation and the residual function.

Parameterisation: theta = (log sigma_a[R, G, B], log sigma_s[R, G, B]) in log mm^-1, plus
atanh(g) (one g for all channels) when g is fitted.  Logs keep the coefficients positive and make
the problem well conditioned (relative changes, many decades); d sigma / d theta = sigma, so the
standard error of sigma is sigma times that of its log (delta method).  eta is fixed: it is baked
into the prepared geometry (refracted rays, Fresnel factors).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj
from bssrdf_jax.transport import PathTable

CHANNELS = ("R", "G", "B")
FREE_CHOICES = ("sigma_a", "sigma_s", "g")


def _as_target(target):
    """(image (H, W, 3), mask (H, W) or None, noise std (H, W, 3) or None) from an array or Target."""
    if hasattr(target, "image"):
        image = np.asarray(target.image, np.float64)
        mask = None if getattr(target, "mask", None) is None else np.asarray(target.mask, bool)
        std = None if getattr(target, "noise_std", None) is None else np.asarray(target.noise_std, np.float64)
    else:
        image, mask, std = np.asarray(target, np.float64), None, None
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"a target image must have shape (H, W, 3), got {image.shape}")
    if std is not None:
        if std.shape != image.shape:
            raise ValueError(f"target noise_std must have the image's shape {image.shape}, got {std.shape}")
        if np.any(std < 0) or not np.all(np.isfinite(std)):
            raise ValueError("target noise_std must be finite and >= 0")
    return image, mask, std


def floored_mask(target):
    """A target's ``noise_floored`` (H, W, 3) bool: where its noise std is a floor, not the
    noise's own std (data_synth.NoiseModel.floored); None for an array or a target without it."""
    floored = getattr(target, "noise_floored", None)
    if floored is None:
        return None
    floored = np.asarray(floored, bool)
    shape = np.shape(target.image)
    if floored.shape != shape:
        raise ValueError(f"target noise_floored must have the image's shape {shape}, got {floored.shape}")
    return floored


class Problem(eqx.Module):
    """Fixed data of a fit (a pytree): per (target, prepared) pair, the selected pixels, the
    observed values and their weights."""

    prepared: tuple
    select: tuple  # per pair: int indices into render_pixels' rows
    data: tuple  # per pair: (n, 3) observed radiance
    weight: tuple  # per pair: (n, 3) 1 / noise std (ones when the noise is unknown)
    base: bj.Material
    tables: tuple  # per pair: a SingleScatteringTable for base.g, or None (direct evaluation)
    model: bj.models.ProfileModel
    # the renderer's own error (fitting.renderer_error): with the weighted residuals' covariance
    # I + V V^T and V = P S Q^T, residuals r become (I + V V^T)^(-1/2) r = r + P (c * P^T r),
    # c = 1 / sqrt(1 + S^2) - 1 (Woodbury on an orthonormal basis); None: diagonal noise only
    whiten: tuple | None
    noise_known: bool = eqx.field(static=True)
    free: tuple = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    terms: tuple | None = eqx.field(static=True)
    # per pair, the N >= 2 independent path tables whose mean is that pair's (pooled) table
    # (fitting.pool_table_error), for the noise correction of the objective; None: no correction
    draws: tuple | None = None

    @property
    def names(self) -> list[str]:
        names = []
        if "sigma_a" in self.free:
            names += [f"log_sigma_a[{c}]" for c in CHANNELS]
        if "sigma_s" in self.free:
            names += [f"log_sigma_s[{c}]" for c in CHANNELS]
        if "g" in self.free:
            names += ["atanh_g"]
        return names

    def theta_of(self, material: bj.Material) -> np.ndarray:
        """The parameter vector of ``material`` (-inf where a free coefficient is 0)."""
        parts = []
        with np.errstate(divide="ignore"):
            if "sigma_a" in self.free:
                parts.append(np.log(np.asarray(material.sigma_a, np.float64)))
            if "sigma_s" in self.free:
                parts.append(np.log(np.asarray(material.sigma_s, np.float64)))
        if "g" in self.free:
            parts.append([np.arctanh(float(np.mean(np.asarray(material.g))))])
        return np.concatenate(parts)

    def material(self, theta) -> bj.Material:
        """The material at parameter vector ``theta`` (traceable)."""
        i = 0
        sigma_a, sigma_s, g = self.base.sigma_a, self.base.sigma_s, self.base.g
        if "sigma_a" in self.free:
            sigma_a = jnp.exp(theta[i : i + 3])
            i += 3
        if "sigma_s" in self.free:
            sigma_s = jnp.exp(theta[i : i + 3])
            i += 3
        if "g" in self.free:
            g = jnp.broadcast_to(jnp.tanh(theta[i]), (3,))
        # exp and tanh keep the domain: no runtime checks (a trial step at the float edge must be
        # rejected by the solver, not abort the fit)
        return bj.Material.unchecked(sigma_a, sigma_s, g, self.base.eta)

    def predictions(self, theta):
        """Rendered values at the selected pixels, one (n, 3) array per pair."""
        material = self.material(theta)
        return [
            # a path table extrapolates a trial step outside it: fit checks the optimum
            p.render_pixels(material, check=False)[s]
            if isinstance(p, PathTable)
            else bj.render_pixels(
                p, material, terms=self.terms, mode=self.mode, model=self.model, single_table=t
            )[s]
            for p, s, t in zip(self.prepared, self.select, self.tables, strict=True)
        ]

    def residuals(self, theta):
        """Weighted (and, with a renderer error, whitened) residuals, flat (n_residuals,)."""
        parts = [
            ((pred - d) * w).reshape(-1)
            for pred, d, w in zip(self.predictions(theta), self.data, self.weight, strict=True)
        ]
        r = jnp.concatenate(parts)
        if self.whiten is not None:
            basis, shrink = self.whiten
            r = r + basis @ (shrink * (basis.T @ r))
        return r

    def noise_correction(self, theta):
        """What the pooled tables' own noise adds to |residuals|^2 in expectation, estimated
        without bias from their N draws: sum_i |r_i - r_mean|^2 / (N (N - 1)), r_i the residuals
        with draw i in place of the pooled table (Problem.draws; 0.0 without draws).

        The residuals' squared norm on a noisy table T is, in expectation over the table's noise,
        the one on the exact table plus that noise's variance, which depends on the material: its
        minimum is biased toward where the table is less noisy, and where the image constrains
        a combination weakly that bias is large (sigma_s -5% on the 64 px marble cube behind
        eta = 1.5 from 6 pooled 256-path tables).  |r|^2 - noise_correction is an unbiased
        estimate of the exact table's |r|^2 (a corrected score, Nakamura 1990), and its minimum
        lost that bias (within 1.6% there; the measurement is in fitting.pool_table_error).
        """
        if self.draws is None:
            return jnp.zeros((), jnp.result_type(float))
        material = self.material(theta)
        return draws_variance(
            self.draws,
            self.select,
            self.weight,
            self.whiten,
            lambda t: t.render_pixels(material, check=False),
        )

    def sigma_units(self, theta: np.ndarray, cov: np.ndarray | None):
        """(values, standard errors) of sigma_a, sigma_s (mm^-1) and g from theta and its covariance."""
        material = self.material(jnp.asarray(theta))
        var = np.diag(cov) if cov is not None else np.full(len(theta), np.nan)
        values = {
            "sigma_a": np.asarray(material.sigma_a, np.float64),
            "sigma_s": np.asarray(material.sigma_s, np.float64),
            "g": np.asarray(material.g, np.float64),
        }
        errors = {k: np.zeros_like(v) for k, v in values.items()}
        i = 0
        for name in ("sigma_a", "sigma_s"):
            if name in self.free:
                errors[name] = values[name] * np.sqrt(var[i : i + 3])
                i += 3
        if "g" in self.free:
            errors["g"] = np.full(3, (1 - values["g"][0] ** 2) * np.sqrt(var[i]))
        return values, errors


def draws_variance(draws, select, weight, whiten, render):
    """sum_i |r_i - r_mean|^2 / (N (N - 1)): the variance the N draws' noise adds to the squared
    norm of the residuals on their mean (``Problem.noise_correction``), unbiased.

    Args:
        draws: per target, the N tables pooled into its table; select, weight: per target, the
            fitted rows and their weights; whiten: ``Problem.whiten`` or None; render: a table
            -> its (n_pixels, 3) radiance at the current coefficients (traceable).
    """
    parts = []
    for tables, rows, w in zip(draws, select, weight, strict=True):
        values = jnp.stack([render(table)[rows] for table in tables])
        parts.append(((values - values.mean(axis=0)) * w).reshape(len(tables), -1))
    deviations = jnp.concatenate(parts, axis=1)  # (N, n_residuals), weighted
    if whiten is not None:
        basis, shrink = whiten
        deviations = deviations + ((deviations @ basis) * shrink) @ basis.T
    n = deviations.shape[0]
    return jnp.sum(deviations**2) / (n * (n - 1))


# path-length intervals of the tabulated single scattering fits use by default (benchmarks/tradeoff.py)
DEFAULT_SINGLE_INTERVALS = 64


def renders_single(terms, model) -> bool:
    """Whether a fit's renders include a separate single-scattering term (``terms=None``: all)."""
    return "single" in (terms or ("single",)) and bj.models.resolve_model(model).separates_single


def check_single_intervals(single_intervals):
    if single_intervals is not None and (int(single_intervals) != single_intervals or single_intervals < 2):
        raise ValueError(f"single_intervals must be None or an integer >= 2, got {single_intervals}")


def as_list(values, what: str, kind) -> list:
    """``values`` (one, or a non-empty list/tuple) as a list, each an instance of ``kind`` (a
    class or a tuple of classes)."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    label = " or ".join(f"{k.__module__}.{k.__name__}" for k in kinds)
    items = list(values) if isinstance(values, list | tuple) else [values]
    if not items:
        raise ValueError(f"{what} must be one {label} or a non-empty list of them, got an empty list")
    for k, item in enumerate(items):
        if not isinstance(item, kinds):
            raise TypeError(f"{what}[{k}] must be a {label}, got {type(item).__name__}")
    return items


def check_free_g(model, free):
    """``model``, or a ValueError when ``free`` includes g and the model's data fix g (before its
    table is loaded or walked)."""
    if "g" in tuple(free) and model.fixed_g:
        raise ValueError(
            f"free includes 'g', but model {model.name!r} is tabulated at one g (its table's): "
            "fit g with model='pbd' (or another model without a table)"
        )
    return model


def build_problem(
    targets,
    prepared,
    free,
    base,
    mode,
    terms,
    model=bj.models.DEFAULT_MODEL,
    single_intervals=None,
    table_variance_at=None,
    max_table_relative_std=None,
    low_rank=(),
) -> Problem:
    """Validate and assemble the fixed data (before any tracing).

    ``low_rank``: covariance terms beside the noise, each with ``factors`` (one (H, W, 3, rank)
    image per target, radiance): :class:`fitting.RendererError`, :class:`fitting.ModelDiscrepancy`.

    ``table_variance_at``: a material at which each path table's Monte Carlo variance joins the
    targets' noise variance (None: the targets' noise only).  ``max_table_relative_std``: with
    it, the pixels whose table estimate at that material has a larger relative Monte Carlo std
    (in any channel) are left out (see :data:`fitting.TABLE_RELATIVE_STD`).

    ``single_intervals``: with g fixed and ``mode="binned"``, tabulate each scene's single
    scattering for ``base.g`` over this many path-length intervals (None: evaluate it directly).
    """
    targets = list(targets) if isinstance(targets, list | tuple) else [targets]
    if not targets:
        raise ValueError("targets must be one image or target, or a non-empty list of them")
    prepared = as_list(prepared, "prepared", (bj.Prepared, PathTable))
    if len(prepared) == 1 and len(targets) > 1:
        prepared = prepared * len(targets)
    if len(targets) != len(prepared):
        raise ValueError(f"got {len(targets)} targets but {len(prepared)} prepared scenes")
    free = tuple(free)
    for name in free:
        if name not in FREE_CHOICES:
            raise ValueError(f"free parameters must be drawn from {FREE_CHOICES}, got {name!r}")
    if not free:
        raise ValueError("at least one parameter must be free")
    if "g" in free and any(isinstance(p, PathTable) for p in prepared):
        raise ValueError("a path table is traced for one g: free may not include 'g' with a PathTable")
    model = check_free_g(bj.models.resolve_model(model), free).for_material(base)
    if terms is not None:
        terms = bj.rendering.resolve_terms(terms, model)
    selects, data, weights, known = [], [], [], []
    for k, (target, prep) in enumerate(zip(targets, prepared, strict=True)):
        image, mask, std = _as_target(target)
        floored_mask(target)  # its shape, before any rendering
        if image.shape[:2] != (prep.height, prep.width):
            raise ValueError(
                f"target {k} has shape {image.shape[:2]} but its prepared scene renders {(prep.height, prep.width)}"
            )
        rows = np.asarray(prep.pixel_index)[: prep.n_pixels]
        use = np.ones(prep.n_pixels, bool)
        if mask is not None:
            if mask.shape != image.shape[:2]:
                raise ValueError(f"target {k} mask has shape {mask.shape}, expected {image.shape[:2]}")
            use &= mask.reshape(-1)[rows]
        if not np.any(use):
            raise ValueError(f"target {k}: no pixel is both in its mask and covered by the object")
        if isinstance(prep, PathTable) and table_variance_at is not None and max_table_relative_std:
            value = np.abs(np.asarray(prep.render_pixels(table_variance_at, check=False), np.float64))
            spread = np.sqrt(np.asarray(prep.pixel_variance(table_variance_at), np.float64))
            reliable = np.all(spread <= max_table_relative_std * value, axis=1)
            if not np.any(use & reliable):
                raise ValueError(
                    f"target {k}: no fitted pixel's path-table estimate has a relative std <= "
                    f"{max_table_relative_std} at sigma_a = {np.asarray(table_variance_at.sigma_a).tolist()}, "
                    f"sigma_s = {np.asarray(table_variance_at.sigma_s).tolist()}: trace with more spp"
                )
            use &= reliable
        values = image.reshape(-1, 3)[rows[use]]
        if not np.all(np.isfinite(values)):
            raise ValueError(f"target {k} has NaN or inf pixels inside the object")
        pixel_std = None if std is None else std.reshape(-1, 3)[rows[use]]
        if pixel_std is not None and np.any(pixel_std > 0):
            zero = int(np.sum(np.any(pixel_std <= 0, axis=1)))
            if zero:
                raise ValueError(
                    f"target {k}: noise_std is 0 at {zero} of {len(pixel_std)} fitted pixels but positive "
                    "elsewhere; give every fitted pixel a positive std (> 0), or none (all 0: noise "
                    "unknown, estimated from the residuals), or exclude those pixels with the mask"
                )
            if isinstance(prep, PathTable) and table_variance_at is not None:  # the table's own error
                table_var = np.asarray(prep.pixel_variance(table_variance_at), np.float64)[use]
                pixel_std = np.sqrt(pixel_std**2 + table_var)
            w = 1.0 / pixel_std
            known.append(True)
        else:  # no noise model (None or all 0): unit weights, scale from the residuals
            w = np.ones_like(values)
            known.append(False)
        dtype = jnp.result_type(float)
        selects.append(jnp.asarray(np.flatnonzero(use), jnp.int32))
        data.append(jnp.asarray(values, dtype))
        weights.append(jnp.asarray(w, dtype))
    if any(known) and not all(known):
        raise ValueError("either every target carries a positive noise std or none does")
    check_single_intervals(single_intervals)
    tabulate = (
        single_intervals is not None and mode == "binned" and "g" not in free and renders_single(terms, model)
    )
    cache = {}  # one table per distinct scene (a list may repeat one)
    for prep in prepared:
        if tabulate and isinstance(prep, bj.Prepared) and prep.has_single and id(prep) not in cache:
            cache[id(prep)] = bj.tabulate_single_scattering(prep, base.g, int(single_intervals))
    tables = [cache.get(id(prep)) for prep in prepared]
    whiten = None
    low_rank = tuple(term for term in low_rank if term is not None)
    if low_rank:
        whiten = _whitening(low_rank, prepared, selects, weights, all(known))
        if whiten[0].shape[1] == 0:  # zero covariance (e.g. a term that only carries draws)
            whiten = None
    draws = _draws_of(low_rank, prepared)
    return Problem(
        tuple(prepared),
        tuple(selects),
        tuple(data),
        tuple(weights),
        base,
        tuple(tables),
        model,
        whiten,
        all(known),
        free,
        mode,
        terms,
        draws,
    )


def _draws_of(low_rank, prepared):
    """Problem.draws from a low-rank term that carries the draws of pooled tables
    (:func:`fitting.pool_table_error`'s RendererError), checked against ``prepared``; else None."""
    carrying = [term for term in low_rank if getattr(term, "draws", ())]
    if not carrying:
        return None
    if len(carrying) > 1:
        raise ValueError("only one low-rank term may carry the draws of pooled path tables")
    draws = tuple(tuple(d) for d in carrying[0].draws)
    if len(draws) == 1 and len(prepared) > 1:
        draws = draws * len(prepared)
    if len(draws) != len(prepared):
        raise ValueError(
            f"the renderer_error holds draws for {len(draws)} tables, the fit has {len(prepared)}"
        )
    if len({len(d) for d in draws}) != 1 or len(draws[0]) < 2:
        raise ValueError("every pooled table needs the same number (>= 2) of draws")
    for k, (table, d) in enumerate(zip(prepared, draws, strict=True)):
        if not isinstance(table, PathTable) or not all(
            isinstance(t, PathTable)
            and t.n_pixels == table.n_pixels
            and t.log_sigma_t == table.log_sigma_t
            and np.array_equal(np.asarray(t.pixel_index), np.asarray(table.pixel_index))
            for t in d
        ):
            raise ValueError(
                f"renderer_error draws for table {k} are not re-traces of the fitted table "
                "(pooled tables are fitted with the error fitting.pool_table_error returned for them)"
            )
    return draws


def _whitening(terms, prepared, selects, weights, noise_known):
    """(basis P (n_residuals, k), shrink c (k,)) of Problem.whiten from low-rank covariance terms."""
    for term in terms:
        if not hasattr(term, "factors"):
            raise TypeError(
                f"a low-rank covariance term must be a fitting.RendererError or ModelDiscrepancy, got {type(term).__name__}"
            )
    if not noise_known:
        raise ValueError("renderer_error and discrepancy need targets with a noise model (noise_std > 0)")
    tables = any(isinstance(p, PathTable) for p in prepared)
    for term in terms:
        kind = getattr(term, "kind", None)  # a RendererError: "preparations" or "tables"
        if tables and kind != "tables":
            raise ValueError(
                "with path tables, the only low-rank term is a fitting.renderer_error estimated from "
                "re-traced tables (a path table is exact transport: no model discrepancy, no binning)"
            )
        if not tables and kind == "tables":
            raise ValueError("this renderer_error was estimated from path tables: fit it with those tables")
    columns = []
    for term in terms:
        factors = list(term.factors)
        if len(factors) != len(prepared):
            raise ValueError(
                f"{type(term).__name__} has {len(factors)} factor images for {len(prepared)} targets"
            )
        blocks = []
        for k, (factor, prep, select, w) in enumerate(zip(factors, prepared, selects, weights, strict=True)):
            factor = np.asarray(factor, np.float64)
            if factor.ndim != 4 or factor.shape[:3] != (prep.height, prep.width, 3):
                raise ValueError(
                    f"{type(term).__name__} factor {k} must have shape ({prep.height}, {prep.width}, 3, rank), "
                    f"got {factor.shape}"
                )
            rows = np.asarray(prep.pixel_index)[np.asarray(select)]
            picked = factor.reshape(-1, 3, factor.shape[-1])[rows]  # (n, 3, rank), radiance
            blocks.append((picked * np.asarray(w, np.float64)[..., None]).reshape(-1, factor.shape[-1]))
        if len({b.shape[1] for b in blocks}) != 1:
            raise ValueError(f"{type(term).__name__}'s factor images must share one rank")
        columns.append(np.concatenate(blocks))
    v = np.concatenate(columns, axis=1)
    if not np.all(np.isfinite(v)):
        raise ValueError("the low-rank covariance factors must be finite inside the fitted pixels")
    return whitening_of(v)


def whitening_of(v: np.ndarray):
    """(basis P, shrink c) that whiten residuals of covariance I + V V^T (V: (n, k), weighted
    residual units): r -> r + P (c * P^T r), Woodbury on V's orthonormal basis."""
    basis, singular, _ = np.linalg.svd(v, full_matrices=False)
    keep = singular > 1e-12 * max(singular.max(initial=0.0), 1e-300)
    dtype = jnp.result_type(float)
    shrink = 1.0 / np.sqrt(1.0 + singular[keep] ** 2) - 1.0
    return jnp.asarray(basis[:, keep], dtype), jnp.asarray(shrink, dtype)


# the closed-form total reflectance the brightness guess inverts, whatever model is fitted (it is
# within ~15% of every model here; a quadrature model's own total costs ~1.5 s per 257 albedos)
_GUESS_PROXY = bj.models.BetterDipole()


@jax.jit
def _reflectance_sweep(albedos, sigma_t_reduced, g, eta):
    """Red-channel total reflectance of the proxy at each albedo, for a fixed sigma_t' (mm^-1)."""

    def one(a):
        material = bj.Material(sigma_t_reduced * (1 - a), sigma_t_reduced * a / (1 - g), g, eta)
        return bj.profiles.reflectance(material, _GUESS_PROXY)[0]

    return jax.vmap(one)(albedos)


@jax.jit
def _proxy_reflectance(material):
    """The proxy's total reflectance (3,) of ``material``: jitted, since evaluated eagerly each of
    its ~60 primitives compiled on its own (0.8 s of the first fit)."""
    return bj.profiles.reflectance(material, _GUESS_PROXY)


def default_initial_material(
    problem_targets, prepared, g=0.0, eta=1.0, sigma_t_reduced=1.0, model=bj.models.DEFAULT_MODEL
) -> bj.Material:
    """A robust first guess from the images' mean brightness (per channel).

    A reference render with ``model`` fixes the geometry's brightness factor; the observed ratio
    to it gives a total reflectance, inverted through the better dipole's closed-form total
    reflectance (tabulated over 257 albedos in one vectorised call) for the albedo at a reduced
    extinction of ``sigma_t_reduced`` mm^-1 (the images' mean alone does not constrain the mean
    free path).
    """
    reference = bj.Material(0.01, 1.0, g, eta)
    ratio_num, ratio_den = np.zeros(3), np.zeros(3)
    for target, prep in zip(problem_targets, prepared, strict=True):
        image, mask, _ = _as_target(target)
        rows = np.asarray(prep.pixel_index)[: prep.n_pixels]
        use = np.ones(prep.n_pixels, bool) if mask is None else mask.reshape(-1)[rows]
        rendered = np.asarray(bj.render_pixels(prep, reference, model=model))[: prep.n_pixels][use]
        ratio_num += image.reshape(-1, 3)[rows[use]].sum(0)
        ratio_den += rendered.sum(0)
    total_ref = np.asarray(_proxy_reflectance(reference), np.float64)
    wanted = np.clip(total_ref * ratio_num / np.maximum(ratio_den, 1e-30), 1e-3, 0.98)
    # reflectance is monotone in the albedo: tabulate it once and interpolate the inverse
    grid = 1.0 - np.geomspace(1.0, 1e-4, 257)[::-1]  # dense near albedo 1
    grid = np.concatenate([[1e-3], grid[grid > 1e-3]])
    dtype = jnp.result_type(float)
    table = _reflectance_sweep(jnp.asarray(grid, dtype), sigma_t_reduced, g, eta)
    table = np.maximum.accumulate(np.asarray(table, np.float64))
    albedo = np.interp(wanted, table, grid)
    sigma_a = np.maximum(sigma_t_reduced * (1 - albedo), 1e-6)
    sigma_s = sigma_t_reduced * albedo / (1.0 - g)
    return bj.Material(sigma_a, sigma_s, g, eta)


@eqx.filter_jit
def residuals(theta, problem: Problem):
    return problem.residuals(theta)
