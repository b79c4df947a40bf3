"""One fit for every scene: the scene picks the rung of the ladder.

``fit(targets, scene)`` fits the cheapest rung that explains the image and climbs only when the
scene requires it:

1. a profile model on the prepared scene (``"tabulated"``, exact for a half-space; ``"pbd"`` where
   g is free): milliseconds per evaluation;
2. judged by the adequacy verdict (reduced chi^2 and the residuals' structure) and by the model's
   own error on this scene at the fitted material, from a cheap exact walk of a few pixels, in units
   of the target's noise: where both pass, it is the answer;
3. else exact transport in the object's own shape (path tables traced around the profile fit, a
   new table wherever the fit walks out; the tables' correlated error from the spread of fits on
   splits of their paths where their noise matters);
4. a :class:`bssrdf_jax.LayeredScene` goes to the layered rung (tables of its free regions).

Every fit then checks its intervals along flat directions (:mod:`._intervals`): a coefficient the
image does not constrain is reported as a bound or unconstrained, not with a confident error bar.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj
from bssrdf_jax.transport import JointPathTable, PathTable

from ._adequacy import adequacy
from ._efficiency import efficiency
from ._guess import brightness_guess, model_error
from ._intervals import Interval, inside_95, profile_intervals
from ._options import Render, Tables
from ._parameters import CHANNELS, COEFFICIENTS, Parameters
from ._problem import ScreenedOut, as_target, build_problem, floored_mask, noise_known, on_draws, unscreenable
from ._renderable import ProfileRenderable, as_renderable
from ._renderer_error import RendererError, estimate_renderer_error
from ._result import FitResult, IdentifiabilityWarning, InadequateModelWarning
from ._solve import Solver, identifiability, laplace, solve
from ._tables import Tracer, fit_on_tables, outside, table_bounds, table_error

__all__ = ["EXACT", "MODEL_CHOICES", "fit"]

EXACT = "own-shape"  # exact transport in the object's own shape (path tables)
MODEL_CHOICES = ("auto", EXACT, *bj.models.MODELS, *bj.models.OPT_IN_MODELS)
# the profile rung is the answer when its own error on the scene is below this many noise sigmas
# (RMS per pixel): a model error that small moves chi^2 per pixel by under 10%
MODEL_ERROR_LIMIT = 0.3
# the tables' correlated error is estimated ("auto") when their variance is this large a part of
# the noise's at the fitted pixels (median)
TABLE_VARIANCE_SHARE = 0.05
# tables noisier than the image (median per-pixel variance share above this, after pooling):
# along a direction the image barely constrains, the tables' noise, not the image, shapes the
# likelihood (measured: docs/validation.md, the uniform-light sphere), so the coefficients of
# that direction are reported unconstrained
TABLES_NOISIER = 1.0


def fit(
    targets,
    scene,
    *,
    model="auto",
    free=("sigma_a", "sigma_s"),
    init=None,
    eta: float | None = None,
    solver: Solver | None = None,
    render: Render | None = None,
    tables: Tables | None = None,
    progress: bool = False,
) -> FitResult:
    """Fit the coefficients (mm^-1) of a material, or of a layered object's regions, to images.

    Args:
        targets: an (H, W, 3) linear-radiance image, a ``data_synth`` target (with ``mask`` and
            ``noise_std``), or a list of them (views or lights of one material).
        scene: what made them: a :class:`bssrdf_jax.Scene` (the fit prepares and traces what it
            needs), a :class:`bssrdf_jax.LayeredScene`, a prepared scene
            (:func:`bssrdf_jax.prepare`; profile models only), a :class:`bssrdf_jax.PathTable` or
            :class:`bssrdf_jax.JointPathTable`; one, or one per target.
        model: ``"auto"`` (the cheapest rung that explains the image, module docstring), a
            profile model's name or :class:`bssrdf_jax.models.ProfileModel`, or ``"own-shape"``
            (exact transport in the object's own shape).
        free: what is fitted: ``"sigma_a"``, ``"sigma_s"``, ``"g"`` (profile models without a
            table), ``"scale"`` (an unknown positive image factor per channel, as a photograph's
            exposure) or ``"overall_scale"`` (one factor); for a layered object also the free
            regions' names (default: every region with a medium, at most two).
        init: the starting material (or, for a layered object, {region: material}); its g and
            eta are the fixed ones.  Default: from the images' mean brightness.
        eta: the material's relative index when neither ``init`` nor the scene gives it.
        solver: a :class:`fitting.Solver` (default Levenberg-Marquardt).
        render: a :class:`fitting.Render`: the profile rungs' preparation and likelihood
            (samples, single-scattering table, the renderer's own error, a model discrepancy).
        tables: a :class:`fitting.Tables`: the exact rungs' tables (paths, ladder, rounds, their
            own error).
        progress: show progress bars.
    Returns:
        a :class:`fitting.FitResult`.
    Raises:
        ValueError: naming the argument, before any work (tracing, preparing, rendering).
    """
    solver = solver or Solver()
    render = render or Render()
    tables = tables or Tables()
    if not isinstance(solver, Solver) or not isinstance(render, Render) or not isinstance(tables, Tables):
        raise TypeError("solver, render and tables take fitting.Solver, fitting.Render and fitting.Tables")
    target_list = list(targets) if isinstance(targets, list | tuple) else [targets]
    if not target_list:
        raise ValueError("targets must be one image or target, or a non-empty list of them")
    scene_list = list(scene) if isinstance(scene, list | tuple) else [scene]
    if not scene_list:
        raise ValueError("scene must be one scene (or prepared scene, or table), or a list")
    if len(scene_list) == 1 and len(target_list) > 1:
        scene_list = scene_list * len(target_list)
    if len(scene_list) != len(target_list):
        raise ValueError(f"got {len(target_list)} targets but {len(scene_list)} scenes")
    kinds = {type(s) for s in scene_list}
    allowed = (bj.Scene, bj.LayeredScene, bj.Prepared, PathTable, JointPathTable)
    for s in scene_list:
        if not isinstance(s, allowed):
            raise TypeError(
                "scene must be a bssrdf_jax.Scene, LayeredScene, Prepared, PathTable or JointPathTable, got "
                f"{type(s).__name__}"
            )
    if len(kinds) > 1:
        raise ValueError(f"every target's scene must be of one kind, got {sorted(k.__name__ for k in kinds)}")
    for k, target in enumerate(target_list):
        image, _, _ = as_target(target)
        floored_mask(target)
        shape = _shape_of(scene_list[k])
        if image.shape[:2] != shape:
            raise ValueError(f"target {k} has shape {image.shape[:2]} but its scene renders {shape}")
    noise_known(target_list)
    coefficients, scale, regions = _free(free, scene_list[0])
    plan = _plan(model, scene_list[0], coefficients)
    start = _start(init, eta, scene_list[0], target_list, regions, coefficients)
    if tables.table_error not in (0, "auto") and not noise_known(target_list):
        raise ValueError("Tables(table_error=...) needs targets with a noise model (noise_std > 0)")
    if isinstance(render.renderer_error, RendererError) and plan[0][0] != "profile":
        raise ValueError(
            "Render(renderer_error=...) is the binned renderer's own error: it applies to profile models"
        )
    bj.enable_compilation_cache()
    bj.relieve_memory_maps()  # a catalogue of scenes in one process: each new size's programs add maps

    rungs = []
    outcome = None
    for step, (kind, chosen_model) in enumerate(plan):
        t0 = time.perf_counter()
        if kind == "profile":
            outcome = _profile_rung(target_list, scene_list, chosen_model, coefficients, scale, start, solver,
                                    render, progress)  # fmt: skip
        else:
            guess = None if outcome is None else outcome
            outcome = _table_rung(target_list, scene_list, regions, coefficients, scale, start, guess, solver,
                                  tables, progress)  # fmt: skip
        report = {"name": outcome.name, "seconds": time.perf_counter() - t0, "adequacy": outcome.verdict.verdict,
                  "reduced_chi2": outcome.verdict.reduced_chi2, "model_error": None, "chosen": True}  # fmt: skip
        if outcome.tracer is not None:  # where an exact rung's time went (the intervals' traces join later)
            report["traces"] = outcome.tracer.log
            report["trace_seconds"] = outcome.tracer.seconds
            report["table_error_seconds"] = outcome.table_error_seconds
        unreachable = _exact_unreachable(scene_list, float(np.asarray(start.materials[0].eta)))
        if step + 1 < len(plan) and unreachable:  # the top rung cannot render this scene
            report.update({"enough": True, "why": unreachable})
            outcome.notes.append(unreachable)
            rungs.append(report)
            break
        if step + 1 < len(plan):  # may climb: judge this rung on the scene
            judged = _judge(outcome, target_list, scene_list)
            report.update(judged)
            if judged["enough"]:
                rungs.append(report)
                break
            report["chosen"] = False
        rungs.append(report)
    return _finish(outcome, rungs, target_list, scene_list, solver, tables, progress)


def _shape_of(scene) -> tuple[int, int]:
    if isinstance(scene, bj.Scene | bj.LayeredScene):
        return scene.camera.height, scene.camera.width
    return scene.height, scene.width


def _free(free, scene):
    """(coefficients, scale, regions) from ``free``."""
    items = (free,) if isinstance(free, str) else tuple(free)
    coefficients = tuple(x for x in items if x in COEFFICIENTS)
    scale = "channel" if "scale" in items else "overall" if "overall_scale" in items else None
    if "scale" in items and "overall_scale" in items:
        raise ValueError("free: give 'scale' (one per channel) or 'overall_scale', not both")
    others = [x for x in items if x not in COEFFICIENTS and x not in ("scale", "overall_scale")]
    if isinstance(scene, bj.LayeredScene | JointPathTable) or (isinstance(scene, PathTable) and scene.region):
        names = (
            scene.names
            if isinstance(scene, bj.LayeredScene)
            else list(scene.regions)
            if isinstance(scene, JointPathTable)
            else [scene.region]
        )
        for x in others:
            if x not in names:
                raise ValueError(
                    f"free: {x!r} is neither a coefficient {COEFFICIENTS} nor a region of {names}"
                )
        if isinstance(scene, bj.LayeredScene):
            media = [r.name for r in scene.regions if r.medium is not None]
            regions = tuple(others) or tuple(media)
            for name in regions:
                if scene.region(name).medium is None:
                    raise ValueError(f"free region {name!r} is clear (no medium): nothing to fit")
            if len(regions) > 2:
                raise ValueError(
                    f"free: at most two regions of a layered object at once, got {list(regions)}"
                )
        else:
            regions = tuple(names)
            if others and tuple(others) != regions:
                raise ValueError(f"free: this table varies regions {regions}, not {others}")
    else:
        if others:
            raise ValueError(
                f"free must be drawn from {COEFFICIENTS + ('scale', 'overall_scale')}, got {others[0]!r}"
            )
        regions = ("medium",)
    if not coefficients:
        coefficients = ("sigma_a", "sigma_s") if not items or others or scale else ()
    if not coefficients:
        raise ValueError("free must name at least one coefficient (sigma_a, sigma_s, g)")
    if "g" in coefficients and regions != ("medium",):
        raise ValueError("free 'g' is for a profile model of one medium")
    return coefficients, scale, regions


def _plan(model, scene, coefficients) -> list:
    """The rungs to try, cheapest first: [(kind, model)]."""
    named = not (isinstance(model, str) and model in ("auto", EXACT))
    if named:
        model = bj.models.resolve_model(model)  # a clear error for an unknown name
    g_free = "g" in coefficients
    default = bj.models.resolve_model("pbd" if g_free else bj.models.DEFAULT_MODEL)
    if named and g_free and model.fixed_g:
        raise ValueError(
            f"free includes 'g', but model {model.name!r} is tabulated at one g (its table's): "
            "fit g with model='pbd' (or another model without a table)"
        )
    if isinstance(scene, bj.LayeredScene | PathTable | JointPathTable):
        if named:
            raise ValueError(
                f"a {type(scene).__name__} is fitted by exact transport: model must be 'auto' or {EXACT!r}"
            )
        if g_free:
            raise ValueError("a path table is traced for one g: free may not include 'g'")
        return [("table", None)]
    if isinstance(scene, bj.Prepared):
        if model == EXACT:
            raise ValueError(
                f"model={EXACT!r} traces the object's own shape: pass the Scene, not a prepared scene"
            )
        return [("profile", model if named else default)]
    if model == EXACT:
        if g_free:
            raise ValueError(
                "a path table is traced for one g: free may not include 'g' with model='own-shape'"
            )
        return [("table", None)]
    if named:
        return [("profile", model)]
    if g_free:
        return [("profile", default)]
    return [("profile", default), ("table", None)]


@dataclasses.dataclass(frozen=True)
class _Start:
    """Per free region the starting material; ``guess``: none was given (one medium: the
    brightness guess replaces ``materials``, which then only carry g and eta)."""

    materials: list
    guess: bool


def _start(init, eta, scene, targets, regions, coefficients) -> _Start:
    """The starting materials, with eta and g checked before any work."""
    if isinstance(scene, bj.LayeredScene):
        init = dict(init or {}) if not isinstance(init, bj.Material) else {regions[0]: init}
        out = []
        for name in regions:
            region = scene.region(name)
            m = init.get(name, region.medium)
            if not isinstance(m, bj.Material):
                raise TypeError(f"init[{name!r}] must be a bssrdf_jax.Material, got {type(m).__name__}")
            if abs(float(np.asarray(m.eta)) - region.eta) > 1e-9:
                raise ValueError(
                    f"init[{name!r}].eta = {float(np.asarray(m.eta))} must be the region's index {region.eta}"
                )
            _positive(m, f"init[{name!r}]")
            out.append(m)
        for name in init:
            if name not in regions:
                raise ValueError(f"init gives region {name!r}, which is not free ({list(regions)})")
        return _Start(out, False)
    known_eta = _eta_of(scene)
    if init is not None:
        if not isinstance(init, bj.Material):
            raise TypeError(f"init must be a bssrdf_jax.Material, got {type(init).__name__}")
        if known_eta is not None and abs(float(init.eta) - known_eta) > 1e-6:
            raise ValueError(f"init.eta = {float(init.eta)} differs from the eta of the scene ({known_eta})")
        if eta is not None and abs(float(init.eta) - float(eta)) > 1e-6:
            raise ValueError(f"init.eta = {float(init.eta)} differs from eta = {eta}")
        _positive(init, "init")
        return _Start([init], False)
    eta = known_eta if known_eta is not None else eta
    if eta is None:
        eta = _target_eta(targets)
    if eta is None:
        raise ValueError("eta is unknown: pass eta= (the material's relative index) or init=")
    if not 1.0 <= float(eta) <= 3.0:
        raise ValueError(f"eta must lie in [1, 3], got {eta}")
    g = float(getattr(scene, "g", 0.0)) if isinstance(scene, PathTable) else 0.0
    return _Start([bj.Material(1.0, 1.0, g, float(eta))], True)


def _positive(material, what):
    if not (np.all(np.asarray(material.sigma_a) > 0) and np.all(np.asarray(material.sigma_s) > 0)):
        raise ValueError(
            f"{what} must have sigma_a > 0 and sigma_s > 0 in every channel (the fit works in logs)"
        )


def _eta_of(scene):
    if isinstance(scene, bj.Prepared | PathTable):
        return float(scene.eta)
    return None


def _target_eta(targets):
    for target in targets:
        material = (getattr(target, "metadata", None) or {}).get("material")
        if isinstance(material, dict) and "eta" in material:
            return float(material["eta"])
    return None


@dataclasses.dataclass
class _Outcome:
    """One rung's fit: what it rendered, its problem and estimate, Laplace, verdict and notes."""

    name: str
    problem: object
    theta: np.ndarray
    lap: object
    verdict: object
    notes: list
    renderables: list
    converged: bool
    steps: int
    seconds: float
    trace_seconds: float = 0.0
    model: object = None
    extra: np.ndarray | None = None
    table_error: dict | None = None
    renderer_error: object = None
    discrepancy: object = None
    tracer: object = None
    variance_share: float | None = None
    drawn: tuple | None = None  # per target the N independent tables pooled (the tables' error)
    at: tuple | None = None  # the materials a fit on tables weighed its tables' variance at
    table_error_seconds: float = 0.0  # the fits on the tables' splits (their error), tracing excluded


def _assess(problem, theta, targets, expected=None):
    lap = laplace(problem, theta)
    data = np.concatenate(
        [
            np.asarray(d, np.float64).reshape(-1) * np.asarray(w).reshape(-1)
            for d, w in zip(problem.data, problem.weight, strict=True)
        ]
    )
    relative_rms = float(np.sqrt(np.mean(lap.residuals**2)) / max(np.sqrt(np.mean(data**2)), 1e-300))
    verdict = adequacy(
        problem.residual_images(lap.residuals / np.sqrt(lap.scale)),
        len(theta),
        problem.noise_known,
        relative_rms,
        [floored_mask(t) for t in targets],
        expected,
    )
    return lap, verdict


def _profile_rung(targets, scenes, model, coefficients, scale, start, solver, render, progress) -> _Outcome:
    model = bj.models.resolve_model(model)
    base = start.materials[0]
    prepared = []
    cache = {}
    for s in scenes:
        if isinstance(s, bj.Prepared):
            prepared.append(s)
            continue
        if id(s) not in cache:
            cache[id(s)] = bj.prepare(
                s, eta=float(base.eta), n_samples=render.n_samples, seed=render.seed, progress=progress,
                incidence_nodes=model.incidence_nodes,
            )  # fmt: skip
        prepared.append(cache[id(s)])
    eta = prepared[0].eta
    if any(p.eta != eta for p in prepared):
        raise ValueError("all prepared scenes of one fit must share one eta")
    g = float(np.mean(np.asarray(base.g)))
    bound = model.for_material(bj.Material(1.0, 1.0, g, eta))
    terms = None if render.terms is None else bj.rendering.resolve_terms(render.terms, bound)
    tabulate = (
        render.single_intervals is not None and render.mode == "binned" and "g" not in coefficients
        and "single" in (terms or ("single",)) and bound.separates_single
    )  # fmt: skip
    tables_of = {}
    renderables = []
    for p in prepared:
        table = None
        if tabulate and p.has_single:
            if id(p) not in tables_of:
                tables_of[id(p)] = bj.tabulate_single_scattering(p, g, int(render.single_intervals))
            table = tables_of[id(p)]
        renderables.append(ProfileRenderable(p, bound, table, render.mode, terms))
    t0 = time.perf_counter()
    low_rank = (
        render.renderer_error if isinstance(render.renderer_error, RendererError) else None,
        render.discrepancy,
    )
    # the targets against what renders them (shapes, masks, NaN, noise) before the guess renders
    build_problem(
        targets, renderables, Parameters.of(("medium",), [base], coefficients, scale), low_rank=low_rank
    )
    if start.guess:
        base = brightness_guess(targets, renderables, g, eta)
    parameters = Parameters.of(("medium",), [base], coefficients, scale)
    problem = build_problem(targets, renderables, parameters, low_rank=low_rank)
    theta0 = parameters.theta_of([base])
    theta, converged, steps = solve(theta0, problem, solver)
    if not np.all(np.isfinite(theta)):
        raise FloatingPointError(f"the {solver.name} solver produced non-finite parameters; try solver='lm'")
    notes = []
    error = expected = low_rank[0]
    if render.renderer_error == "auto" and problem.noise_known:
        if all(isinstance(s, bj.Scene) for s in scenes):
            estimated = estimate_renderer_error(
                problem, theta, scenes, render.error_preparations, progress=progress
            )
            expected = estimated  # in the residuals whether or not it moves the intervals
            if estimated.matters:
                error = estimated
                problem = build_problem(
                    targets, renderables, parameters, low_rank=(error, render.discrepancy)
                )
        else:
            notes.append(
                "the intervals omit the binned renderer's own sampling error (it needs re-preparations: "
                "pass the Scene, or Render(renderer_error=fitting.renderer_error(...)))"
            )
    lap, verdict = _assess(problem, theta, targets, expected)
    return _Outcome(
        bound.name, problem, theta, lap, verdict, notes, renderables, converged, steps, time.perf_counter() - t0,
        model=bound, renderer_error=error, discrepancy=render.discrepancy,
    )  # fmt: skip


def _exact_unreachable(scenes, eta: float) -> str | None:
    """Why the exact rung cannot render these scenes (a delta light behind a layered object's
    smooth dielectric: its walk has no refracted connections), or None."""
    if eta == 1.0:
        return None
    for scene in scenes:
        if isinstance(scene, bj.LayeredScene) and any(
            isinstance(light, bj.DirectionalLight | bj.PointLight) for light in scene.lights
        ):
            return (
                f"the exact rung cannot see a directional or point light through a smooth eta = {eta:g} boundary: "
                "the profile model's own error on this object is unchecked (light it with an area light or an "
                "environment map to let the fit check and climb)"
            )
    return None


def _judge(outcome, targets, scenes) -> dict:
    """Whether the profile rung is enough on this scene: its adequacy verdict, and its own error at
    the fitted material against a cheap exact walk, in the target's noise sigmas."""
    material = outcome.problem.parameters.concrete_materials(outcome.theta)[0]
    errors = []
    for target, scene, renderable in zip(targets[:2], scenes[:2], outcome.renderables[:2], strict=False):
        if isinstance(scene, bj.Scene):
            estimate = model_error(scene, material, renderable, target)
            if estimate is not None:
                errors.append(estimate)
    worst = max((e["rms_noise_sigma"] for e in errors), default=None)
    adequate = outcome.verdict.verdict == "consistent"
    small = worst is not None and worst <= MODEL_ERROR_LIMIT
    if worst is None:  # no noise model: the verdict alone
        enough, why = (
            adequate,
            f"adequacy {outcome.verdict.verdict}; no noise model to weigh the model's error",
        )
    else:
        enough = adequate and small
        why = (
            f"adequacy {outcome.verdict.verdict}; its error on this scene {worst:.2f} noise sigma per pixel "
            f"({'within' if small else 'above'} {MODEL_ERROR_LIMIT})"
        )
    return {"model_error": worst, "model_error_detail": errors, "enough": bool(enough), "why": why}


def _table_rung(
    targets, scenes, regions, coefficients, scale, start, previous, solver, options, progress
) -> _Outcome:
    layered = isinstance(scenes[0], bj.LayeredScene)
    given = isinstance(scenes[0], PathTable | JointPathTable)
    notes = []
    if given:
        renderables = [as_renderable(s) for s in scenes]
        base = None if start.guess else start.materials
        if base is None:
            stats = renderables[0].table.stats_dict()
            around = stats.get("around")
            if around is None:
                raise ValueError("fitting a PathTable needs init (the table was traced around a guess)")
            base = [
                bj.Material(
                    np.asarray(around[0]),
                    np.asarray(around[1]),
                    renderables[0].table.g,
                    renderables[0].table.eta,
                )
            ]
        parameters = Parameters.of(regions, base, coefficients, scale)
        screen = options.screen_for(layered or len(regions) == 2)
        from ._tables import irls, project

        t0 = time.perf_counter()
        theta, converged, steps, problem, at = irls(
            targets, renderables, parameters, parameters.theta_of(base), screen, solver
        )
        why = outside(parameters.concrete_materials(theta), renderables)
        if why:
            notes.append(f"the optimum lay outside the given table ({why}); held at its edge")
            theta = project(parameters, theta, renderables)
            theta, converged, more, problem, at = irls(
                targets, renderables, parameters, theta, screen, solver
            )
            theta = project(parameters, theta, renderables)
            steps += more
        lap, verdict = _assess(problem, theta, targets)
        return _Outcome("layered" if layered else EXACT, problem, theta, lap, verdict, notes, renderables,
                        converged, steps, time.perf_counter() - t0, at=at)  # fmt: skip
    if layered:
        base = start.materials
    else:
        base = _table_start(targets, scenes, start, previous, coefficients, solver, progress, notes)
    parameters = Parameters.of(regions, base, coefficients, scale)
    tracer = Tracer(scenes, regions, options, progress)
    screen = options.screen_for(layered)
    t0 = time.perf_counter()
    state = fit_on_tables(targets, tracer, parameters, base, solver, screen, options.seed, progress)
    notes += state.notes
    n_tables = options.table_error
    if n_tables == "auto":  # without a noise model there is no scale to weigh the tables' noise by
        n_tables = 4 if state.problem.noise_known and _tables_matter(state) else 0
        if n_tables:
            notes.append("the tables' own noise is a sizeable part of the likelihood: their correlated error "
                         "was estimated from fits on 4 splits of their paths")  # fmt: skip
    table_info = None
    error_seconds = 0.0
    if n_tables:
        t_error, traced_before = time.perf_counter(), tracer.seconds
        state = table_error(targets, tracer, parameters, state, int(n_tables), solver, screen,
                            options.noise_correction, progress)  # fmt: skip
        beyond = (state.pooled or {}).get("corrected_outside")
        if beyond is not None:
            state = _reach_corrected(targets, tracer, parameters, state, beyond, int(n_tables), solver, screen,
                                     options, progress, notes)  # fmt: skip
        notes = list(dict.fromkeys([*notes, *state.notes]))
        error_seconds = time.perf_counter() - t_error - (tracer.seconds - traced_before)
        table_info = {
            "tables": int(n_tables),
            "covariance": state.extra,
            "single_table_covariance": state.single,
            "bias": state.bias,
            "pooled": state.pooled,
        }
    seconds = time.perf_counter() - t0 - tracer.seconds
    lap, verdict = _assess(state.problem, state.theta, targets)
    share = _variance_share(state) if state.problem.noise_known else None
    return _Outcome(
        "layered" if layered else EXACT, state.problem, state.theta, lap, verdict, notes, state.renderables,
        state.converged, state.steps, seconds, tracer.seconds, extra=state.extra, table_error=table_info, tracer=tracer,
        variance_share=share, drawn=state.drawn, at=state.at, table_error_seconds=error_seconds,
    )  # fmt: skip


def _reach_corrected(targets, tracer, parameters, state, beyond, n_tables, solver, screen, options, progress,
                     notes):  # fmt: skip
    """The noise-corrected objective's minimum lay beyond the tables (the pooled least squares, biased
    toward where the tables are less noisy, set their ladder): trace N tables over a ladder that
    spans both estimates (x spread beyond either; the corrected one at most 8 x spread beyond the
    first) and repeat the tables' error there, once."""
    from ._tables import TableFit, irls

    ranges = []
    for near, far in zip(parameters.concrete_materials(state.theta), parameters.concrete_materials(beyond),
                         strict=True):  # fmt: skip
        near_t = np.asarray(near.sigma_t, np.float64)
        reach = 8.0 * options.spread  # as far as the intervals' wider ladder reaches (an unbounded
        # corrected objective can run off by orders of magnitude)
        far_t = np.clip(np.asarray(far.sigma_t, np.float64), near_t.min() / reach, near_t.max() * reach)
        both = np.concatenate([near_t, far_t])
        ranges.append((float(both.min()) / options.spread, float(both.max()) * options.spread))
    around = parameters.concrete_materials(state.theta)
    if progress:
        print(
            "fit: the noise-corrected minimum lies beyond the tables: tracing a ladder that spans it",
            flush=True,
        )
    renderables = tracer.trace(around, options.seed + 29, ranges=ranges,
                               why="a ladder that spans the noise-corrected minimum beyond the tables")  # fmt: skip
    try:
        theta, converged, steps, problem, at = irls(
            targets, renderables, parameters, state.theta, screen, solver
        )
    except (FloatingPointError, ValueError) as error:
        notes.append(f"the wider ladder for the noise-corrected minimum could not be fitted ({error})")
        return state
    wider = TableFit(theta, problem, renderables, at, converged, state.steps + steps, state.rounds + 1, [],
                     splits=tracer.drawn)  # fmt: skip
    again = table_error(targets, tracer, parameters, wider, n_tables, solver, screen, options.noise_correction,
                        progress)  # fmt: skip
    notes.append(
        "the noise-corrected minimum lay beyond the first tables' ladder: the tables were traced again over "
        f"sigma_t {', '.join(f'{lo:.3g}-{hi:.3g}' for lo, hi in ranges)} mm^-1 and their error estimated there"
    )
    return dataclasses.replace(again, notes=[*state.notes, *again.notes])


def _variance_share(state) -> float:
    """The median over the fitted pixels of the tables' variance over the image's."""
    shares = []
    for r, s, w in zip(state.problem.renderables, state.problem.select, state.problem.weight, strict=True):
        variance = np.asarray(r.pixel_variance(state.at), np.float64)[np.asarray(s)]
        shares.append((variance * np.asarray(w, np.float64) ** 2).reshape(-1))
    return float(np.median(np.concatenate(shares)))


def _tables_matter(state) -> bool:
    """Whether the tables' variance is a sizeable part of the likelihood's at the fitted pixels."""
    return _variance_share(state) > TABLE_VARIANCE_SHARE


def _chi2_at(outcome, materials) -> float:
    """The profile rung's chi^2 (its own weighted residuals) at ``materials`` (one per region),
    at its fitted image scale; inf where it does not render them finitely."""
    parameters = outcome.problem.parameters
    theta = parameters.theta_of(materials, np.asarray(parameters.scales(outcome.theta), np.float64))
    if not np.all(np.isfinite(theta)):
        return np.inf
    r = np.asarray(outcome.problem.residuals(jnp.asarray(theta, jnp.result_type(float))), np.float64)
    return float(r @ r) if np.all(np.isfinite(r)) else np.inf


def _table_start(targets, scenes, start, previous, coefficients, solver, progress, notes):
    """The first table's material: ``init``, else whichever of the profile rung's fit (a fast
    pbd fit where there is none) and the brightness guess explains the image better (the lower
    chi^2 on the profile rung's pixels); never by their distance (on a translucent material the
    brightness guess can be the one that is far off)."""
    if not start.guess:
        return start.materials
    eta, g = float(start.materials[0].eta), float(np.mean(np.asarray(start.materials[0].g)))
    if previous is None:
        previous = _profile_rung(
            targets, scenes, "pbd", coefficients, None, start, solver, Render(renderer_error=None), progress
        )
    fitted = previous.problem.parameters.concrete_materials(previous.theta)
    fast = fitted[0]
    brightness = brightness_guess(targets, previous.renderables, g, eta)
    chi2_fast = _chi2_at(previous, fitted) if previous.converged else np.inf
    chi2_guess = _chi2_at(previous, [brightness, *fitted[1:]])
    if not chi2_fast <= chi2_guess:
        notes.append(
            f"the path tables start from the brightness guess: it explains the image better than the "
            f"{previous.name} fit (chi^2 {chi2_guess:.4g} against {chi2_fast:.4g}"
            f"{'' if previous.converged else ', which did not converge'})"
        )
        return [brightness]
    return [bj.Material(fast.sigma_a, fast.sigma_s, g, eta)]


def _finish(outcome, rungs, targets, scenes, solver, tables, progress) -> FitResult:
    problem, theta, lap = outcome.problem, outcome.theta, outcome.lap
    parameters = problem.parameters
    names = parameters.names
    notes, cond = identifiability(names, lap, solver.condition_threshold)
    if not outcome.converged:
        notes.append(f"the solver did not converge in {outcome.steps} steps")
    covariance = lap.covariance
    domain = bounds = None
    if outcome.renderables[0].is_table:
        bounds = table_bounds(parameters, outcome.renderables)

        def domain(t):
            return outside(parameters.concrete_materials(t), outcome.renderables)

    labels = _labels(parameters)
    t0 = time.perf_counter()
    noisy = None
    if outcome.renderables[0].is_table:
        screen = tables.screen_for(outcome.name == "layered" or len(parameters.regions) == 2)
        noisy = unscreenable(outcome.renderables, parameters.concrete_materials(theta), screen)
    if noisy:  # a profile over such tables measures their noise: none is traced
        notes.append(f"{noisy}: every coefficient is reported unconstrained")
        intervals = _all_unconstrained(
            labels, theta, lap, "the path tables are too noisy to tell (see the notes)"
        )
    else:
        drawn = outcome.drawn if outcome.drawn and len(outcome.drawn[0]) >= 3 else None
        intervals = profile_intervals(
            problem, theta, covariance, solver, labels=labels, domain=domain, scale=lap.scale, bounds=bounds,
            draws=None if drawn is None else on_draws(problem, drawn),
        )  # fmt: skip
        widened = [name for name, iv in intervals.items() if iv.edge and iv.kind != "interval"]
        if widened and tables.widen and outcome.tracer is not None:
            intervals.update(
                _widened(outcome, widened, labels, intervals, targets, solver, tables, lap.scale, progress)
            )
        intervals.update(_noisier_tables(outcome, labels, intervals, solver.condition_threshold, notes))
    interval_seconds = time.perf_counter() - t0
    kept = None
    if outcome.renderables[0].is_table and problem.noise_known and outcome.at is not None:
        spp = int(outcome.renderables[0].table.stats_dict()["spp"])
        kept = efficiency(problem, theta, covariance, outcome.at, labels, spp)
    for interval in intervals.values():
        if interval.kind != "interval":
            # where the tables, not the likelihood, stopped the profile the image may well constrain it
            why = "" if interval.edge or interval.reason else ": the image does not constrain it there"
            notes.append(f"{interval.describe()}{why}")
    materials_list = parameters.concrete_materials(theta)
    materials = dict(zip(parameters.regions, materials_list, strict=True))
    stderr = _stderr(parameters, theta, covariance)
    warnings_list = [*outcome.notes, *notes]
    for message in notes:
        warnings.warn(message, IdentifiabilityWarning, stacklevel=3)
    if outcome.verdict.verdict != "consistent":
        warnings.warn(outcome.verdict.message, InadequateModelWarning, stacklevel=3)
    for message in outcome.notes:
        warnings.warn(message, UserWarning, stacklevel=3)
    if rungs:
        rungs[-1]["interval_seconds"] = interval_seconds
    return FitResult(
        materials=materials,
        params=np.asarray(theta, np.float64),
        names=names,
        covariance=covariance,
        stderr=stderr,
        intervals=intervals,
        scale=np.asarray(parameters.scales(jnp.asarray(theta, jnp.result_type(float))), np.float64),
        adequacy=outcome.verdict,
        identifiability=notes,
        rung=outcome.name,
        rungs=rungs,
        warnings=warnings_list,
        residual_norm=float(np.linalg.norm(lap.residuals)),
        iterations=int(outcome.steps),
        converged=bool(outcome.converged),
        seconds=float(outcome.seconds),
        trace_seconds=float(outcome.trace_seconds),
        condition_number=cond,
        singular_values=lap.singular_values,
        jacobian=lap.jacobian,
        noise_known=problem.noise_known,
        residual_scale=lap.scale,
        problem=problem,
        renderables=list(outcome.renderables),
        model=outcome.model,
        table_error=outcome.table_error,
        renderer_error=outcome.renderer_error,
        discrepancy=outcome.discrepancy,
        efficiency=kept,
    )


def _all_unconstrained(labels, theta, lap, reason) -> dict:
    """Every coefficient as an unconstrained interval with ``reason`` (no profile evaluated)."""
    values = np.exp(np.asarray(theta, np.float64))  # every fitted coefficient is a log
    std = np.sqrt(np.clip(np.diag(np.asarray(lap.covariance, np.float64)), 0.0, None)) * values
    std = np.where(np.isfinite(std), std, np.inf)
    return {
        name: Interval(
            name, float(v), "unconstrained", *(None,) * 4, float(s), (float(v), float(v)), reason=reason
        )
        for name, v, s in zip(labels, values, std, strict=True)
    }


def _noisier_tables(outcome, labels, intervals, threshold, notes) -> dict:
    """Where the tables are noisier than the image, or their noise moved a leave-one-table-out fit
    off the ladder, the coefficients of the directions the image barely constrains (weight > 0.3
    in a right singular vector below s_max / threshold), as unconstrained intervals; the rest keep
    theirs."""
    share = outcome.variance_share
    ran_off = int(((outcome.table_error or {}).get("pooled") or {}).get("ran_off", 0))
    if share is None or (share <= TABLES_NOISIER and not ran_off):
        return {}
    s, vt = outcome.lap.singular_values, outcome.lap.directions
    weak = {int(i) for k in np.flatnonzero(s < s[0] / threshold) for i in np.flatnonzero(np.abs(vt[k]) > 0.3)}
    if not weak:
        return {}
    names = [labels[i] for i in sorted(weak)]
    evidence = (
        f"a leave-one-table-out fit ran off the ladder (the tables' variance {share:.2g} x the image's)"
        if ran_off
        else f"the tables are noisier than the image (their variance {share:.2g} x the image's, median over the pixels)"
    )
    notes.append(
        f"{evidence}: along the direction the image barely constrains their noise, not the image, shapes the "
        f"likelihood, so {', '.join(names)} are reported unconstrained; more paths (Tables(spp=...)) can "
        "constrain them"
    )
    out = {}
    for name in names:
        old = intervals[name]
        out[name] = dataclasses.replace(
            old,
            kind="unconstrained",
            low68=None,
            high68=None,
            low95=None,
            high95=None,
            edge=(),
            reason="the tables' noise, not the image, shapes the likelihood along this direction",
        )
    return out


def _labels(parameters) -> list[str]:
    labels = []
    for _, region, key, c in parameters.coefficient_index():
        prefix = "" if region in ("medium", "image") else f"{region}."
        if key == "g":
            labels.append(f"{prefix}g")
        elif key == "scale" and parameters.scale == "overall":
            labels.append("scale")
        else:
            labels.append(f"{prefix}{key}[{CHANNELS[c]}]")
    return labels


def _stderr(parameters, theta, covariance) -> dict:
    var = np.diag(covariance)
    materials = parameters.concrete_materials(theta)
    out = {}
    for index, region, key, c in parameters.coefficient_index():
        prefix = "" if region in ("medium", "image") else f"{region}."
        name = f"{prefix}{key}"
        if key == "scale":
            value = float(np.exp(theta[index]))
        else:
            m = materials[parameters.regions.index(region)]
            value = float(np.asarray(getattr(m, key))[c])
        error = np.sqrt(var[index]) * (value if key != "g" else (1 - value**2))
        out.setdefault(name, np.zeros(3))
        if key in ("g",) or (key == "scale" and parameters.scale == "overall"):
            out[name][:] = error
        else:
            out[name][c] = error
    for region in parameters.regions:
        prefix = "" if region == "medium" else f"{region}."
        for key in ("sigma_a", "sigma_s", "g"):
            out.setdefault(f"{prefix}{key}", np.zeros(3))
    return out


def _widened(outcome, names, labels, intervals, targets, solver, tables, scale, progress) -> dict:
    """Profiles of the coefficients whose interval ran off the tables' ladder, on tables traced
    over a wider ladder on the side(s) they ran off: a factor 8 beyond the last below (paths there
    are short and cheap), ``spread`` beyond it above (a walk's scattering events grow about as
    sigma_t^2 there: a factor 8 above took over 20 minutes on a 64 px layered sphere; a profile that
    still reaches the top is reported as a bound up to it).  Where the fit measured its tables'
    error on N splits, the wide ladder is traced in N splits too (the cost of one table), pooled:
    their spread is the profile's own noise."""
    problem, theta = outcome.problem, outcome.theta
    parameters = problem.parameters
    materials = parameters.concrete_materials(theta)
    sides = set().union(*(intervals[name].edge for name in names))
    below = (8.0 if "low" in sides else 1.0) * tables.spread
    above = (2.0 if "high" in sides else 1.0) * tables.spread
    ranges = []
    for m in materials:
        sigma_t = np.asarray(m.sigma_t, np.float64)
        ranges.append((float(sigma_t.min()) / below, float(sigma_t.max()) * above))
    if progress:
        print(f"fit: {', '.join(names)} ran off the tables' ladder: tracing a wider one", flush=True)
    wide = outcome.tracer.trace(materials, tables.seed + 17, ranges=ranges,
                                why=f"a wider ladder for the intervals of {', '.join(names)}")  # fmt: skip
    wide_draws = outcome.tracer.drawn if outcome.drawn else None
    screen = tables.screen_for(outcome.name == "layered")
    at = tuple(materials)
    try:
        wide_problem = build_problem(targets, wide, parameters, weigh_at=at, screen=screen)
    except ScreenedOut as error:  # the wide ladder's nodes are too sparse for a reliable pixel here
        outcome.notes.append(f"the wider table for the intervals could not be fitted ({error}); "
                             "the intervals stop at the tables' edge")  # fmt: skip
        return {}
    lap = laplace(wide_problem, theta)

    def domain(t):
        return outside(parameters.concrete_materials(t), wide)

    indices = [labels.index(name) for name in names]
    options = dict(labels=labels, domain=domain, scale=scale, bounds=table_bounds(parameters, wide),
                   draws=None if wide_draws is None else on_draws(wide_problem, wide_draws))  # fmt: skip
    again, found = profile_intervals(wide_problem, theta, lap.covariance, solver, indices=indices,
                                     return_points=True, **options)  # fmt: skip
    # a coefficient whose own profile stayed within the first ladder may trade along the valley of
    # one that ran off: where that valley's points inside the 95% level carry it beyond its limits,
    # it is profiled on the wide tables too (with those points as evidence) and keeps the union
    coupled = [
        j for j, name in enumerate(labels) if name not in names and _carried(intervals[name], found, j)
    ]
    if coupled:
        more = profile_intervals(
            wide_problem, theta, lap.covariance, solver, indices=coupled, known=found, **options
        )
        again.update({labels[j]: _union(intervals[labels[j]], more[labels[j]]) for j in coupled})
    return again


def _carried(interval: Interval, found, j: int) -> bool:
    """Whether a profile point inside the 95% level has parameter ``j`` beyond ``interval``'s limits."""
    for rise, spread, held in found:
        if inside_95(rise, spread):
            value = float(np.exp(held[j]))
            if (interval.low95 is not None and value < interval.low95) or (
                interval.high95 is not None and value > interval.high95
            ):
                return True
    return False


def _union(first: Interval, second: Interval) -> Interval:
    """One coefficient's interval from its profiles on two sets of tables (each a sample of the same
    likelihood under different table noise): a value either finds inside is inside."""

    def side(a, b, pick):
        return None if a is None or b is None else pick(a, b)

    low68, high68 = side(first.low68, second.low68, min), side(first.high68, second.high68, max)
    low95, high95 = side(first.low95, second.low95, min), side(first.high95, second.high95, max)
    kind = {(True, True): "interval", (True, False): "lower bound", (False, True): "upper bound",
            (False, False): "unconstrained"}[(low95 is not None, high95 is not None)]  # fmt: skip
    edge = tuple(
        e
        for e, limit in (("low", low95), ("high", high95))
        if limit is None and e in (*first.edge, *second.edge)
    )
    return dataclasses.replace(
        first, kind=kind, low68=low68, high68=high68, low95=low95, high95=high95, edge=edge,
        reach=(min(first.reach[0], second.reach[0]), max(first.reach[1], second.reach[1])),
        rise_noise=max(first.rise_noise, second.rise_noise),
    )  # fmt: skip
