"""Image I/O round trips and the command line."""

import json
import os

import numpy as np
import pytest

from bssrdf_cli.main import main
from bssrdf_jax import io


def test_exr_round_trip_with_attributes(tmp_path):
    image = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32) * 10
    path = io.write_image(tmp_path / "a.exr", image, attributes={"settings": {"n": 3}, "note": "x"})
    np.testing.assert_array_equal(io.read_image(path), image)
    attrs = io.read_attributes(path)
    assert json.loads(attrs["settings"]) == {"n": 3} and attrs["note"] == "x"


def test_png_is_srgb_encoded(tmp_path):
    image = np.full((2, 2, 3), 0.5, np.float32)
    io.write_image(tmp_path / "a.png", image, exposure=1.0)  # 0.5 * 2 = 1 -> 255
    np.testing.assert_allclose(io.read_image(tmp_path / "a.png"), 1.0)
    io.write_image(tmp_path / "b.png", np.full((2, 2, 3), 0.2140, np.float32))
    # sRGB(0.214) = 0.5 -> 128/255, decoded back to linear within 8-bit rounding
    np.testing.assert_allclose(io.read_image(tmp_path / "b.png"), 0.214, atol=3e-3)


def test_bad_images_rejected(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        io.write_image(tmp_path / "a.png", np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="shape"):
        io.write_image(tmp_path / "a.exr", np.zeros((2, 2, 3, 1)))
    with pytest.raises(ValueError, match="NaN"):
        io.write_image(tmp_path / "a.exr", np.full((2, 2, 3), np.nan))
    with pytest.raises(ValueError, match=".exr or .png"):
        io.write_image(tmp_path / "a.tif", np.zeros((2, 2, 3)))
    with pytest.raises(FileNotFoundError):
        io.read_image(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="cannot read"):
        io.read_image(tmp_path / "junk.exr")
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temp files left


def test_cli_render(tmp_path, capsys):
    out, png = tmp_path / "r.exr", tmp_path / "r.png"
    code = main(
        [
            "render",
            "--mesh",
            "sphere",
            "--material",
            "skin1",
            "--size",
            "24",
            "--samples",
            "2048",
            "--light",
            "dir:0,-1,-1:2",
            "--out",
            str(out),
            "--png",
            str(png),
        ]
    )
    assert code == 0 and out.exists() and png.exists()
    image = io.read_image(out)
    assert image.shape == (24, 24, 3) and image.max() > 0
    settings = json.loads(io.read_attributes(out)["bssrdf_settings"])
    assert settings["material"] == "skin1" and settings["n_samples"] == 2048


def test_cli_errors(capsys):
    assert main(["render", "--material", "marbel", "--out", "x.exr"]) == 2
    assert "closest names" in capsys.readouterr().err
    assert main(["render", "--light", "spot:1,2,3", "--out", "x.exr"]) == 2
    assert "expected dir" in capsys.readouterr().err


def test_cli_synth_then_fit(tmp_path):
    """A fine target (262,144 samples) fitted by a coarse renderer (8,192): the coefficients within
    10%, and the verdict expects the renderer's own error, estimated from 4 re-preparations, in
    chi^2 of the fit's own (independent) preparation: within 3 of its spread where it dominates
    chi^2 (noise alone: 1 +- 0.05).  (At 1,024 samples the renderer is biased too, by about half
    its variance again, which re-preparations cannot see: docs/validation.md.)"""
    target = tmp_path / "skin"
    assert (
        main(
            [
                "synth",
                "--scene",
                "sphere",
                "--material",
                "skin1",
                "--size",
                "24",
                "--samples",
                "262144",
                "--noise",
                "shot:1e5",
                "--out",
                str(target),
            ]
        )
        == 0
    )
    assert (tmp_path / "skin.exr").exists() and (tmp_path / "skin.json").exists()
    out = tmp_path / "fit.json"
    # the target is the tabulated model's own image: fit it with that model (auto would judge the
    # model against exact transport in the sphere, and climb)
    assert main(["fit", str(target), "--model", "tabulated", "--samples", "8192", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    fitted = summary["materials_per_mm"]["medium"]
    np.testing.assert_allclose(fitted["sigma_a"], [0.032, 0.17, 0.48], rtol=0.1)
    np.testing.assert_allclose(fitted["sigma_s"], [0.74, 0.88, 1.01], rtol=0.1)
    assert summary["rung"] == "tabulated" and set(summary["intervals"]) >= {"sigma_a[R]", "sigma_s[B]"}
    verdict = summary["adequacy"]
    assert verdict["reduced_chi2"] > 1.5 and abs(verdict["chi2_z"]) < 3, verdict["message"]
    assert verdict["verdict"] == "consistent" and "the renderer's own error" in verdict["message"]


def test_cli_synth_mitsuba_refuses_delta_light_through_dielectric(tmp_path, capsys):
    pytest.importorskip("mitsuba")
    args = [
        "synth",
        "--backend",
        "mitsuba",
        "--material",
        "marble",
        "--size",
        "8",
        "--out",
        str(tmp_path / "m"),
    ]
    assert main(args) == 2
    assert "cannot render directional" in capsys.readouterr().err


def test_cli_models_are_the_library_models(capsys):
    import bssrdf_jax as bj

    assert main(["models"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert listed == list(bj.models.MODELS + bj.models.OPT_IN_MODELS)
    assert main(["render", "--model", "dipole2", "--out", "x.exr"]) == 2
    assert "--model must be one of jensen2001, better_dipole, pbd" in capsys.readouterr().err


def test_cli_own_shape_render_and_its_options(tmp_path, capsys):
    """--model own-shape: render traces path tables (index-matched, and behind eta 1.4 under the
    default directional light by refracted connections); fit's exact-rung options are checked
    before any work."""
    image = tmp_path / "own.exr"
    args = ["render", "--model", "own-shape", "--material", "skin1", "--eta", "1", "--size", "12"]
    assert main([*args, "--paths", "16", "--out", str(image)]) == 0
    assert image.exists()
    assert main([*args, "--terms", "single", "--out", str(image)]) == 2
    assert "apply to profile models" in capsys.readouterr().err
    dielectric = tmp_path / "dielectric.exr"
    args = ["render", "--model", "own-shape", "--material", "skin1", "--eta", "1.4", "--size", "12"]
    assert main([*args, "--paths", "16", "--out", str(dielectric)]) == 0
    assert io.read_image(dielectric).max() > 0
    target = tmp_path / "skin"
    synth = ["synth", "--scene", "cube", "--material", "skin1", "--eta", "1", "--size", "12"]
    assert main([*synth, "--samples", "1024", "--noise", "shot:1e5", "--out", str(target)]) == 0
    out = tmp_path / "fit.json"
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", str(target), "--model", "own-shape", "--table-error", "2", "--out", str(out)])
    assert exit_info.value.code == 2
    assert main(["fit", str(target), "--model", "pbd", "--table-error", "3", "--out", str(out)]) == 2
    assert "applies to the exact rungs" in capsys.readouterr().err
    args = ["fit", str(target), "--model", "own-shape", "--paths", "32", "--max-paths", "16"]
    assert main([*args, "--out", str(out)]) == 2  # fewer than --paths 32
    assert "Tables.max_spp must be None or an integer >= spp (32), got 16" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_cli_own_shape_fit(tmp_path):
    """fit --model own-shape from a Mitsuba target: the exact rung, its six intervals, and
    --table-error 0 (no table error in the likelihood)."""
    pytest.importorskip("mitsuba")
    target = tmp_path / "skin"
    synth = ["synth", "--backend", "mitsuba", "--scene", "cube", "--material", "skin1", "--eta", "1"]
    synth += ["--size", "12", "--spp", "64", "--passes", "4", "--noise", "shot:1e5", "--out", str(target)]
    assert main(synth) == 0
    out = tmp_path / "fit.json"
    args = ["fit", str(target), "--model", "own-shape", "--paths", "32"]
    assert main([*args, "--table-error", "0", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["rung"] == "own-shape" and summary["rungs"][-1]["name"] == "own-shape"
    assert summary["table_error"] is None and len(summary["intervals"]) == 6


@pytest.mark.slow
def test_cli_own_shape_is_honest_by_default(tmp_path):
    """skin1 from a coarse 12 px Mitsuba target traced at 32 paths: the tables' own noise matters,
    so by default their error is in the likelihood (4 tables) and every reported 95% interval or
    bound holds the truth (with their error left out, measured: sigma_a[G] 0.099 +- 0.007 against
    0.17, 10 standard errors away)."""
    pytest.importorskip("mitsuba")
    target = tmp_path / "skin"
    synth = ["synth", "--backend", "mitsuba", "--scene", "cube", "--material", "skin1", "--eta", "1"]
    synth += ["--size", "12", "--spp", "64", "--passes", "4", "--noise", "shot:1e5", "--out", str(target)]
    assert main(synth) == 0
    out = tmp_path / "fit.json"
    assert main(["fit", str(target), "--model", "own-shape", "--paths", "32", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["table_error"]["tables"] == 4
    for key, truth in (("sigma_a", [0.032, 0.17, 0.48]), ("sigma_s", [0.74, 0.88, 1.01])):
        for c, channel in enumerate("RGB"):
            interval = summary["intervals"][f"{key}[{channel}]"]
            low, high = interval["low95"], interval["high95"]
            assert (low is None or low <= truth[c]) and (high is None or truth[c] <= high), (
                key,
                channel,
                interval,
            )


@pytest.mark.slow
def test_cli_own_shape_recovery_and_pooled_tables(tmp_path):
    """skin1 from a 24 px Mitsuba target at 64 paths: within 3 standard errors and 30%; with
    --table-error 3 the fit pools 3 tables and reports the estimate it chose."""
    pytest.importorskip("mitsuba")
    target = tmp_path / "skin"
    synth = ["synth", "--backend", "mitsuba", "--scene", "cube", "--material", "skin1", "--eta", "1"]
    synth += ["--size", "24", "--spp", "64", "--passes", "4", "--noise", "shot:1e5", "--out", str(target)]
    assert main(synth) == 0
    out = tmp_path / "fit.json"
    assert main(["fit", str(target), "--model", "own-shape", "--paths", "64", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    for key, truth in (("sigma_a", [0.032, 0.17, 0.48]), ("sigma_s", [0.74, 0.88, 1.01])):
        fitted = np.asarray(summary["materials_per_mm"]["medium"][key])
        stderr = np.asarray(summary["stderr_per_mm"][key])
        assert np.all(np.abs(fitted - truth) < 3 * stderr), (key, fitted, stderr)
        np.testing.assert_allclose(fitted, truth, rtol=0.3)
    args = ["fit", str(target), "--model", "own-shape", "--paths", "64", "--table-error", "3"]
    assert main([*args, "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    te = summary["table_error"]
    assert te["tables"] == 3 and te["pooled"]["chosen"] in ("corrected", "uncorrected")
    # the reported pooled estimate is the one of smaller estimated mean square error
    if "corrected" in te["pooled"]:
        expected = (
            "corrected"
            if te["pooled"]["uncorrected_squared_bias"] >= te["pooled"]["correction_added_variance"]
            else "uncorrected"
        )
        assert te["pooled"]["chosen"] == expected
    reported = np.log(
        np.concatenate([summary["materials_per_mm"]["medium"][k] for k in ("sigma_a", "sigma_s")])
    )
    np.testing.assert_allclose(reported, te["pooled"][te["pooled"]["chosen"]], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_cli_layered_render_synth_fit(tmp_path, capsys):
    """--layers: a built-in layered object rendered (exact walk), synthesised with the paths
    backend, and one region fitted with the others known; bad usage in one line."""
    image = tmp_path / "milk.exr"
    assert (
        main(["render", "--layers", "glass_of_milk", "--size", "12", "--paths", "8", "--out", str(image)])
        == 0
    )
    rendered = io.read_image(image)
    assert rendered.shape == (12, 12, 3) and np.all(np.isfinite(rendered))
    assert float(rendered[0, 0, 0]) == 1.0  # a corner sees the uniform environment
    spec = tmp_path / "sphere.json"
    spec.write_text(
        json.dumps(
            {
                "regions": [
                    {
                        "name": "outer",
                        "mesh": "sphere",
                        "material": {"sigma_a": 0.05, "sigma_s": 0.9, "eta": 1.0},
                    },
                    {
                        "name": "core",
                        "mesh": "sphere",
                        "scale": 0.8,
                        "inside": "outer",
                        "material": {"sigma_a": 0.04, "sigma_s": 1.3, "eta": 1.0},
                    },
                ],
                "lights": ["dir:0.3,-1,-0.5"],
            }
        )
    )
    target = tmp_path / "sphere"
    synth = ["synth", "--layers", str(spec), "--backend", "paths", "--size", "12", "--spp", "512"]
    assert main([*synth, "--noise", "shot:1e5", "--out", str(target)]) == 0
    out = tmp_path / "fit.json"
    assert (
        main(
            ["fit", str(target), "--free", "core", "--paths", "128", "--table-error", "0", "--out", str(out)]
        )
        == 0
    )
    summary = json.loads(out.read_text())
    assert set(summary["materials_per_mm"]) == {"core"}
    np.testing.assert_allclose(summary["materials_per_mm"]["core"]["sigma_s"], 1.3, rtol=0.5)
    capsys.readouterr()
    assert main(["fit", str(target), "--free", "skin", "--out", str(out)]) == 2
    assert "no region 'skin'" in capsys.readouterr().err
    assert main(["render", "--layers", "nope", "--out", str(image)]) == 2
    assert "neither one of" in capsys.readouterr().err
    assert main(["render", "--layers", "glass_of_milk", "--mesh", "cube", "--out", str(image)]) == 2
    assert "does not apply with --layers" in capsys.readouterr().err
    assert main(["synth", "--layers", "glass_of_milk", "--out", str(target)]) == 2
    assert "--backend mitsuba or paths" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"regions": [{"name": "a", "mesh": "sphere", "material": {"sigma_a": 0.1}}]}))
    assert main(["render", "--layers", str(bad), "--out", str(image)]) == 2
    assert "regions[0].material needs sigma_s" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_planar_layer_render_and_fit(tmp_path, capsys):
    """--layer MATERIAL:THICKNESS_MM: the two-layer diffusion model renders (darker than the base
    alone in blue, where skin1 absorbs more) and fits the medium under the layer; bad usage in
    one line."""
    base, layered = tmp_path / "base.exr", tmp_path / "layered.exr"
    common = ["render", "--material", "skin2", "--size", "12", "--samples", "4096"]
    assert main([*common, "--model", "jensen2001", "--terms", "diffusion", "--out", str(base)]) == 0
    assert main([*common, "--layer", "skin1:3", "--out", str(layered)]) == 0
    plain, covered = io.read_image(base), io.read_image(layered)
    lit = plain[..., 2] > 0
    assert np.all(np.isfinite(covered)) and covered[..., 2][lit].mean() < plain[..., 2][lit].mean()
    target = tmp_path / "skin"
    assert (
        main(["synth", "--material", "skin2", "--size", "12", "--samples", "4096", "--out", str(target)]) == 0
    )
    out = tmp_path / "fit.json"
    assert main(["fit", str(target), "--layer", "skin1:0.2", "--samples", "4096", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["layer"] == "skin1:0.2" and np.all(
        np.isfinite(summary["materials_per_mm"]["medium"]["sigma_a"])
    )
    capsys.readouterr()
    for bad, message in (
        (["--layer", "skin1"], "--layer must be MATERIAL:THICKNESS_MM"),
        (["--layer", "skin1:-1"], "--layer must be MATERIAL:THICKNESS_MM"),
        (["--layer", "skin1:1", "--model", "jensen2001"], "leave out --model"),
    ):
        assert main([*common, *bad, "--out", str(layered)]) == 2
        assert message in capsys.readouterr().err
    assert main(["fit", str(target), "--layer", "skin1:1", "--free", "core", "--out", str(out)]) == 2
    assert "--layers/--free are exact regions" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_synth_and_render_with_the_incidence_model(tmp_path):
    """--model tabulated_incidence: synth and render prepare its incidence split themselves
    (shipped tables, g = 0, eta 1.3), and the render records the model."""
    target = tmp_path / "skin"
    common = ["--model", "tabulated_incidence", "--samples", "2048", "--size", "12"]
    assert main(["synth", "--scene", "sphere", "--material", "skin1", *common, "--out", str(target)]) == 0
    meta = json.loads((tmp_path / "skin.json").read_text())["metadata"]
    assert meta["settings"]["model"] == "tabulated_incidence"
    assert meta["settings"]["incidence_nodes"] == list(bj_nodes())
    out = tmp_path / "r.exr"
    assert main(["render", "--mesh", "sphere", "--material", "skin1", *common, "--out", str(out)]) == 0
    settings = json.loads(io.read_attributes(out)["bssrdf_settings"])
    assert settings["model"] == "tabulated_incidence" and settings["incidence_nodes"] == list(bj_nodes())
    assert io.read_image(out).max() > 0


def bj_nodes():
    import bssrdf_jax as bj

    return bj.models.INCIDENCE_NODES
