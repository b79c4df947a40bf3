"""Bad input is refused with a clear error naming the field and its range, before expensive work;
under jit a runtime error, never a NaN; the command line exits 2 with one line, no traceback."""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import bssrdf_jax as bj
import data_synth
import fitting
from bssrdf_cli.main import main
from bssrdf_jax import io


@pytest.fixture(scope="module")
def sphere():
    scene = data_synth.scenes.sphere(size=12)
    prepared = bj.prepare(scene, eta=1.3, n_samples=512, n_single_nodes=4, progress=False)
    truth = bj.Material((0.05, 0.1, 0.2), (1.0, 1.2, 1.5), 0.0, 1.3)
    return scene, prepared, truth, np.asarray(bj.render(prepared, truth))


# --- the material --------------------------------------------------------------------------


def test_material_refuses_bad_values_concrete_and_traced():
    with pytest.raises(ValueError, match=r"Material.sigma_a must be >= 0"):
        bj.Material(-1.0, 1.0)
    with pytest.raises(ValueError, match=r"Material.eta must lie in \[1, 3\]"):
        bj.Material(0.1, 1.0, 0.0, 1e30)
    with pytest.raises(ValueError, match="does not fit the working precision"):
        bj.Material(1e39, 1.0)  # float32 by default: would become inf
    make = jax.jit(lambda a, g: bj.Material(a, 1.0, g, 1.3).sigma_t)
    assert np.all(np.isfinite(np.asarray(make(0.1, 0.2))))
    with pytest.raises(Exception, match="sigma_a must be >= 0"):
        jax.block_until_ready(make(-0.1, 0.2))
    with pytest.raises(Exception, match=r"g must lie in \(-1, 1\)"):
        jax.block_until_ready(make(0.1, 1.5))
    with pytest.raises(Exception, match="sigma_a must be >= 0"):  # NaN is refused too
        jax.block_until_ready(make(jnp.nan, 0.2))


def test_traced_eta_mismatch_is_a_runtime_error(sphere):
    _, prepared, truth, _ = sphere
    # the default (tabulated) model cannot load a table for a traced g and eta: it says how to bind it
    with pytest.raises(ValueError, match="bind it before tracing"):
        eqx.filter_jit(lambda m: bj.render_pixels(prepared, m))(truth)
    for model in (bj.models.resolve_model("tabulated").for_material(truth), "pbd"):
        render = eqx.filter_jit(lambda m, model=model: bj.render_pixels(prepared, m, model=model))
        jax.block_until_ready(render(truth))
        with pytest.raises(Exception, match="differs from the eta the scene was prepared with"):
            jax.block_until_ready(render(bj.Material(truth.sigma_a, truth.sigma_s, 0.0, 1.5)))


@pytest.mark.slow
def test_linear_form_refuses_other_materials(sphere):
    _, prepared, truth, _ = sphere
    table = bj.tabulate_single_scattering(prepared, 0.0, 16)
    form = bj.linear_form(prepared, single_table=table)
    np.testing.assert_allclose(
        np.asarray(bj.evaluate_linear(form, truth)),
        np.asarray(bj.render_pixels(prepared, truth, single_table=table)),
        rtol=1e-4,
        atol=1e-7,
    )
    with pytest.raises(ValueError, match="tabulated for g"):
        bj.evaluate_linear(form, bj.Material(truth.sigma_a, truth.sigma_s, 0.5, 1.3))
    with pytest.raises(ValueError, match="linear form was made for"):
        bj.linear_weights(form, bj.Material(truth.sigma_a, truth.sigma_s, 0.0, 1.5))
    weights = eqx.filter_jit(bj.linear_weights)
    with pytest.raises(Exception, match="differs from the g"):
        jax.block_until_ready(weights(form, bj.Material(truth.sigma_a, truth.sigma_s, 0.5, 1.3)))


# --- fits ------------------------------------------------------------------------------------


def test_fit_refuses_what_it_cannot_use(sphere):
    _, prepared, truth, clean = sphere
    with pytest.raises(TypeError, match="scene must be a bssrdf_jax"):
        fitting.fit(clean, "x")
    with pytest.raises(ValueError, match="or a list"):
        fitting.fit(clean, [])
    with pytest.raises(ValueError, match="init.eta = 1.5 differs"):
        fitting.fit(clean, prepared, init=bj.Material(0.1, 1.0, 0.0, 1.5))
    with pytest.raises(ValueError, match="init must have sigma_a > 0"):
        fitting.fit(clean, prepared, init=bj.Material(0.0, 1.0, 0.0, 1.3))
    std = np.full_like(clean, 0.01)
    std[prepared.mask] = 0.01
    std[np.argwhere(prepared.mask)[0][0], np.argwhere(prepared.mask)[0][1]] = 0.0
    target = data_synth.Target(clean.astype(np.float32), prepared.mask, std.astype(np.float32), {})
    with pytest.raises(ValueError, match="noise_std is 0 at 1 of"):
        fitting.fit(target, prepared)
    nan_std = data_synth.Target(clean.astype(np.float32), prepared.mask, np.full_like(clean, np.nan), {})
    with pytest.raises(ValueError, match="noise_std must be finite"):
        fitting.fit(nan_std, prepared)


@pytest.mark.slow
def test_mcmc_samples_the_problem_that_was_fitted(sphere):
    _, prepared, truth, clean = sphere
    only_s = fitting.fit(clean, prepared, init=truth, free=("sigma_s",))
    posterior = fitting.log_posterior(only_s)
    assert posterior.names == ["log_sigma_s[R]", "log_sigma_s[G]", "log_sigma_s[B]"]
    assert np.isfinite(posterior(only_s.params[None])[0])
    with pytest.raises(TypeError, match="result must be a fitting.FitResult"):
        fitting.mcmc(truth)


# --- preparation and rendering ----------------------------------------------------------------


def test_prepare_checks_settings_before_any_work(sphere):
    scene = sphere[0]
    with pytest.raises(ValueError, match="n_samples must be an integer >= 16, got nan"):
        bj.prepare(scene, eta=1.3, n_samples=float("nan"), progress=False)
    with pytest.raises(ValueError, match=r"eta must lie in \[1, 3\]"):
        bj.prepare(scene, eta=float("nan"), progress=False)
    start = time.perf_counter()
    with pytest.raises(ValueError, match="near_field must be a finite number > 0"):
        bj.prepare(scene, eta=1.3, n_samples=10**9, near_field=-1.0, progress=False)
    assert time.perf_counter() - start < 5  # refused before sampling a billion points


def test_render_checks_chunk(sphere):
    _, prepared, truth, _ = sphere
    with pytest.raises(ValueError, match="chunk must be a positive integer"):
        bj.render(prepared, truth, mode="exact", chunk=0)


def test_noise_text_keeps_its_reason():
    with pytest.raises(ValueError, match="photons must be > 0"):
        data_synth.parse_noise("shot:0")
    with pytest.raises(ValueError, match="noise must be none, gaussian"):
        data_synth.parse_noise("shot:many")


def test_nan_images_are_refused(tmp_path, sphere):
    scene, prepared, truth, clean = sphere
    import OpenImageIO as oiio

    path = tmp_path / "nan.exr"
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(2, 2, 3, "float"))
    out.write_image(np.full((2, 2, 3), np.nan, np.float32))
    out.close()
    with pytest.raises(ValueError, match="NaN or inf"):
        io.read_image(path)
    assert np.isnan(io.read_image(path, allow_nonfinite=True)).all()
    target = data_synth.Target(
        clean.astype(np.float32), prepared.mask, np.full_like(clean, 0.01, np.float32), {}
    )
    data_synth.save_target(target, tmp_path / "t")
    (tmp_path / "t.exr").unlink()
    path.rename(tmp_path / "t.exr")
    with pytest.raises(ValueError, match="NaN or inf"):
        data_synth.load_target(tmp_path / "t")


# --- the command line --------------------------------------------------------------------------


def test_cli_bad_usage_exits_2_without_traceback(tmp_path, capsys):
    for argv in (
        ["render", "--size", "-3", "--out", "x.exr"],
        ["render", "--samples", "many", "--out", "x.exr"],
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert "Traceback" not in capsys.readouterr().err
    open_box = trimesh.creation.box(extents=(10, 10, 10))
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)
    mesh_path = tmp_path / "open.ply"
    open_box.export(mesh_path)
    start = time.perf_counter()
    cases = [
        (["render", "--mesh", str(mesh_path), "--size", "8", "--out", str(tmp_path / "r.exr")], "open edges"),
        (["render", "--size", "8", "--out", str(tmp_path / "r.tif")], "--out must end in .exr"),
        (
            ["synth", "--scene", "teapot", "--size", "8", "--out", str(tmp_path / "t")],
            "unknown scene 'teapot'",
        ),
        (["fit", str(tmp_path / "missing"), "--out", str(tmp_path / "f.json")], "no saved target"),
        (["synth", "--noise", "shot:0", "--size", "8", "--out", str(tmp_path / "t")], "photons must be > 0"),
        (["render", "--size", "8", "--out", str(tmp_path / "open.ply" / "r.exr")], "is a file, not a folder"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert time.perf_counter() - start < 30  # refused before preparing or rendering anything
