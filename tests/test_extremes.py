"""Every public quantity at the extremes of the domain: finite values, never a NaN derivative, and
derivatives that agree with central differences in float64 wherever the function is smooth.

The grid: sigma_a in {0, 1e-8, 1e-3, 1, 10} mm^-1, sigma_s in {1e-6, 1, 1e2, 1e4} mm^-1,
g in {-0.99, 0, 0.9, 0.99}, eta in {1, 1.33, 1.5, 2.5} (320 materials), for every model.

The whole grid is the validation tier (``-m slow``); the default tier checks every model at a
handful of its points: sigma_a = 0, albedo -> 1, eta = 1, g = 0.9, a thin medium.

Where the math allows no finite derivative, the behaviour is pinned and documented (README,
"Units and conventions"):
- at sigma_a = 0 the total reflectance goes like sqrt(sigma_a): its sigma_a-derivative is
  returned as a huge negative number (closed forms; <= -1e150 in float64) or, for the quadrature
  of pbd's total, a large finite one (the integration range is cut at 1e7 mean free paths);
  one-sided differences there converge only like sqrt(h), so they are compared loosely;
- at eta = 1 exactly, d/d eta is the derivative of the quadrature rules (the one-sided limit has
  a grazing-incidence boundary layer of width sqrt(eta - 1) that no fixed rule resolves): finite,
  not compared with differences (eta is fixed in fits).
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import bssrdf_jax as bj
from bssrdf_jax import optics, profiles

SIGMA_A = [0.0, 1e-8, 1e-3, 1.0, 10.0]
SIGMA_S = [1e-6, 1.0, 1e2, 1e4]
G = [-0.99, 0.0, 0.9, 0.99]
ETA = [1.0, 1.33, 1.5, 2.5]
GRID = np.array(list(itertools.product(SIGMA_A, SIGMA_S, G, ETA)), np.float64)
# the default tier's points: sigma_a = 0; albedo -> 1 at g = 0.9 and eta = 1; a thin medium; a
# dense one; eta = 2.5
SPOTS = np.array(
    [
        [0.0, 1.0, 0.0, 1.33],
        [1e-8, 1.0, 0.9, 1.0],
        [1e-3, 1e-6, 0.0, 1.5],
        [1.0, 1e2, 0.9, 1.33],
        [1e-3, 1e4, 0.0, 1.0],
        [10.0, 1.0, -0.99, 2.5],
        [0.0, 1e2, 0.99, 1.5],
    ]
)
LOWER = np.array([0.0, 0.0, -1.0, 1.0])  # the domain's lower edges per parameter
RADII = [1e-3, 0.1, 3.0]  # mm
EDGES = [0.0, 0.01, 0.1, 1.0, 10.0]
DISKS = [0.05, 2.0]


def _batched(fn, xs, chunk=40):
    return np.concatenate([np.asarray(fn(jnp.asarray(xs[i : i + chunk]))) for i in range(0, len(xs), chunk)])


def check_grid(f, points, lower=LOWER, smooth=None, rtol=1e-4, outputs=None):
    """f: (p,) -> (n,).  Values finite, Jacobian free of NaN, and equal to second-order
    differences (relative step 1e-5) wherever those are resolved: two step sizes agree, the change
    stands above float64 rounding, and ``smooth(points) (N, p)`` (and ``outputs(points) (N, n)``,
    per output) allows it.  Returns the Jacobian (N, n, p)."""
    evaluate = jax.jit(jax.vmap(f))  # one program for the values and every difference
    values = _batched(evaluate, points)
    jac = _batched(jax.jit(jax.vmap(jax.jacfwd(f))), points)
    assert np.all(np.isfinite(values)), points[~np.isfinite(values).all(1)][:5]
    assert not np.any(np.isnan(jac)), points[np.isnan(jac).any((1, 2))][:5]
    fmax = np.abs(values).max(1, keepdims=True)
    allowed = np.ones(points.shape, bool) if smooth is None else smooth(points)
    for k in range(points.shape[1]):
        x = points[:, k]
        h = np.where(x != 0, 1e-5 * np.abs(x), 1e-8)
        central = x - 2 * h >= lower[k]

        def difference(step, k=k, central=central):
            up, down = points.copy(), points.copy()
            up[:, k] += step
            down[:, k] -= np.where(central, step, 0.0)
            return (_batched(evaluate, up) - _batched(evaluate, down)) / np.where(central, 2 * step, step)[
                :, None
            ]

        d1, d2 = difference(h), difference(2 * h)
        atol = 1e-8 * fmax / np.maximum(np.abs(x), 1e-3)[:, None]
        resolved = (np.abs(d1 - d2) <= 1e-5 * np.abs(d1) + atol) & (np.abs(d1) * h[:, None] >= 1e-8 * fmax)
        resolved &= allowed[:, k : k + 1]
        if outputs is not None:
            resolved &= outputs(points)
        # one-sided differences at sigma = 0 converge like sqrt(h) (sqrt(sigma_a) terms)
        tolerance = np.where(central, rtol, 1e-2)[:, None]
        a = jac[:, :, k]
        bad = resolved & np.isfinite(a) & (np.abs(a - d1) > tolerance * np.abs(d1) + atol)
        assert not bad.any(), (k, points[np.argwhere(bad)[0][0]], a[bad][:3], d1[bad][:3])
        if allowed[:, k].any():  # the comparison is not vacuous
            assert resolved.mean() > 0.02 and resolved.sum() >= 3, (k, resolved.mean())
    return jac


def _material(x):
    return bj.Material(x[0], x[1], x[2], x[3])


def _not_at_eta_one(points):
    smooth = np.ones(points.shape, bool)
    smooth[:, 3] = points[:, 3] > 1.0
    return smooth


def _media(model, grid=GRID):
    """(model objects, points) to test: the grid for the analytic models; for the tabulated one
    each shipped table's medium (g = 0, eta in 1, 1.33, 1.5) over the grid's sigma_a x sigma_s
    (a table for every g and eta of the grid would take CI hours to walk)."""
    if model != "tabulated":
        return [(model, grid)]
    out = []
    for eta in (1.0, 1.33, 1.5):
        points = np.array(list(itertools.product(np.unique(grid[:, 0]), np.unique(grid[:, 1]), [0.0], [eta])))
        if grid is GRID:
            points = GRID[(GRID[:, 2] == 0.0) & (GRID[:, 3] == eta)]
        elif eta != 1.0:  # the default tier: one table
            continue
        out.append((bj.models.TabulatedHalfSpace.for_medium(0.0, eta, progress=False), points))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", bj.models.MODELS)
def test_profile_quantities_on_the_grid(x64, name):
    for model, grid in _media(name):
        _check_profile_quantities(model, grid)


# the tabulated model's x64 Jacobian program takes ~40 s to trace and compile: its derivatives are
# checked in the default tier through its rendered pixels at the spots (test_render_and_fit_residual_on_the_grid),
# its quantities here in the slow tier (pbd's and better_dipole's too, 15-22 s each; the seed's
# jensen2001 in the default tier)
@pytest.mark.parametrize(
    "name",
    [n if n == "jensen2001" else pytest.param(n, marks=pytest.mark.slow) for n in bj.models.MODELS],
)
def test_profile_quantities_at_the_extremes(x64, name):
    for model, grid in _media(name, SPOTS):
        _check_profile_quantities(model, grid)


def _check_profile_quantities(model, grid):
    r, edges, disks = jnp.asarray(RADII), jnp.asarray(EDGES), jnp.asarray(DISKS)
    # a tabulated model's g and eta are its table's: its derivatives are in sigma_a, sigma_s only
    tabulated = isinstance(model, bj.models.TabulatedHalfSpace)
    g_eta = grid[0, 2:] if tabulated else None
    points = grid[:, :2] if tabulated else grid
    lower = LOWER[:2] if tabulated else LOWER

    def material(x):
        return _material(jnp.concatenate([x, jnp.asarray(g_eta)]) if tabulated else x)

    def quantities(x):
        m = material(x)
        return jnp.concatenate(
            [
                profiles.radial_profile(r, m, model)[:, 0],
                profiles.bin_reflectance(edges, m, model)[:, 0],
                profiles.model_disk_reflectance(disks, m, model)[:, 0],
            ]
        )

    smooth = (lambda p: np.ones(p.shape, bool)) if tabulated else _not_at_eta_one
    if len(points) > len(SPOTS):
        check_grid(quantities, points, lower=lower, smooth=smooth)
        total = check_grid(
            lambda x: profiles.reflectance(material(x), model)[:1],
            points,
            lower=lower,
            smooth=lambda p: smooth(p) & (p[:, :1] > 0),  # sqrt(sigma_a) at sigma_a = 0
        )[:, :, :]
    else:  # the extremes only: one program (the total's sqrt(sigma_a) at 0 leaves its differences
        # unresolved there, which check_grid skips)
        n_quantities = len(RADII) + len(EDGES) - 1 + len(DISKS)
        both = check_grid(
            lambda x: jnp.concatenate([quantities(x), profiles.reflectance(material(x), model)[:1]]),
            points,
            lower=lower,
            smooth=smooth,
            # the total goes like sqrt(sigma_a) at sigma_a = 0: not compared there
            outputs=lambda p: np.concatenate([np.ones((len(p), n_quantities), bool), p[:, :1] > 0], axis=1),
        )
        total = both[:, -1:, :]
    at_zero = points[:, 0] == 0
    slope = total[at_zero, 0, 0]
    assert np.all(slope < 0), slope
    if model in ("jensen2001", "better_dipole"):  # closed forms: the true -inf, as a huge number
        assert np.all(slope <= -1e150), slope.max()


@pytest.mark.slow
def test_optics_and_planar_single_scattering_on_the_grid(x64):
    cosines = np.array([0.0, 0.5, 1.0])
    points = np.array(list(itertools.product(cosines, ETA + [1 / e for e in ETA[1:]])))
    check_grid(
        lambda x: jnp.stack(
            [optics.fresnel_reflectance(x[0], x[1]), optics.fresnel_transmittance(x[0], x[1])]
        ),
        points,
        lower=np.array([0.0, 0.0]),
        smooth=lambda p: np.stack([(p[:, 0] > 0) & (p[:, 0] < 1), np.abs(p[:, 1] - 1) > 0], 1),
    )
    with_cos = np.array([np.r_[x, c] for x in GRID for c in (0.5, 1.0)])
    check_grid(
        lambda x: bj.single.total_reflectance(_material(x[:4]), x[4])[:1],
        with_cos,
        lower=np.r_[LOWER, 0.0],
        smooth=lambda p: np.c_[_not_at_eta_one(p[:, :4]), np.zeros(len(p), bool)],
    )


def _tiny_scene():
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=4.0)
    camera = bj.Camera((0, 0, 16), (0, 0, 0), (0, 1, 0), 40, 6, 6)
    return bj.Scene(mesh, camera, [bj.DirectionalLight((0.3, -1.0, -0.5), 1.0), bj.EnvironmentLight(0.2)])


@pytest.mark.parametrize(
    "eta, extent",
    [pytest.param(e, "grid", marks=pytest.mark.slow) for e in ETA] + [(1.33, "spots")],
)
def test_render_and_fit_residual_on_the_grid(x64, eta, extent):
    """Rendered pixels for every model (eta fixed by prepare: d/d sigma_a, sigma_s, g) and the
    fit's weighted residual (d/d log sigma; sigma_a > 0); on the whole grid, or (the default
    tier) at its extreme points."""
    import data_synth
    from fitting._parameters import Parameters
    from fitting._problem import build_problem
    from fitting._renderable import ProfileRenderable

    prepared = bj.prepare(
        _tiny_scene(), eta=eta, n_samples=128, n_bins=12, n_single_nodes=4, n_env_directions=4, progress=False
    )
    points = np.array(list(itertools.product(SIGMA_A, SIGMA_S, G))) if extent == "grid" else SPOTS[:, :3]
    weights = jnp.linspace(0.5, 1.5, prepared.position.shape[0] * 3).reshape(-1, 3)
    # the default tier: the default model (every model's profile quantities are checked at the
    # extremes above); the grid: every model
    for model in bj.models.MODELS if extent == "grid" else (bj.models.DEFAULT_MODEL,):
        grid = points
        if model == "tabulated":  # its shipped tables: g = 0
            if eta not in (1.0, 1.33, 1.5):
                continue
            model = bj.models.TabulatedHalfSpace.for_medium(0.0, eta, progress=False)
            grid = points[points[:, 2] == 0.0][:, :2]
            if extent != "grid":  # the extreme points of sigma_a and sigma_s at g = 0
                grid = np.array(list(itertools.product([0.0, 1e-3, 10.0], [1e-6, 1.0, 1e4])))

        def pixels(x, model=model):
            g = x[2] if x.shape[0] == 3 else 0.0
            out = bj.render_pixels(prepared, bj.Material(x[0], x[1], g, eta), model=model)
            return jnp.sum(weights * out, axis=0)

        check_grid(pixels, grid, lower=LOWER[: grid.shape[1]])
    target = data_synth.Target(
        np.asarray(bj.render(prepared, bj.Material(0.1, 1.0, 0.0, eta)), np.float32),
        prepared.mask,
        np.full((6, 6, 3), 0.01, np.float32),
        {},
    )
    medium = bj.Material(0.1, 1.0, 0.0, eta)
    model = bj.models.resolve_model(bj.models.DEFAULT_MODEL)
    if eta in (1.0, 1.33, 1.5):
        model = model.for_material(medium)
    else:  # no shipped table at this eta: the residual of pbd
        model = bj.models.resolve_model("pbd")
    renderable = ProfileRenderable(prepared, model, None, "binned", None)
    problem = build_problem([target], [renderable], Parameters.of(("medium",), [medium]))
    pairs = itertools.product(SIGMA_A[1:], SIGMA_S) if extent == "grid" else SPOTS[SPOTS[:, 0] > 0, :2]
    thetas = np.log(np.array([[a, s] for a, s in pairs]))
    check_grid(
        lambda t: problem.residuals(jnp.repeat(t, 3))[:12],
        thetas,
        lower=np.array([-np.inf, -np.inf]),
    )


@pytest.mark.slow
def test_float32_is_nan_free_on_the_grid():
    """The default precision: values and Jacobians of every model's quantities on the grid."""
    r = jnp.asarray(RADII, jnp.float32)
    for name in bj.models.MODELS:
        for model, grid in _media(name):
            _check_float32(model, grid.astype(np.float32), r)


def _check_float32(model, points, r):
    def quantities(x):
        m = _material(x)
        return jnp.concatenate(
            [
                profiles.radial_profile(r, m, model)[:, 0],
                profiles.model_disk_reflectance(jnp.asarray(DISKS), m, model)[:, 0],
                profiles.reflectance(m, model)[:1],
            ]
        )

    values = _batched(jax.jit(jax.vmap(quantities)), points)
    jac = _batched(jax.jit(jax.vmap(jax.jacfwd(quantities))), points)
    assert np.all(np.isfinite(values)), model
    assert not np.any(np.isnan(jac)), (model, points[np.isnan(jac).any((1, 2))][:5])
