"""Every command the README shows runs as written (with smaller sizes, appended, so it is fast).

The README's ```bash blocks are read; each `bssrdf ...` line runs through the CLI's `main` in one
scratch folder, in order (a later command may use an earlier one's output), with fast settings
appended (argparse keeps the last value of a repeated option).  `pip install`, the test command
and the benchmark commands are CI's and the benchmarks' own business and are not run here.
"""

import re
import shlex
import sys
from pathlib import Path

import pytest

from bssrdf_cli.main import main

README = Path(__file__).resolve().parent.parent / "README.md"
FAST = {
    "render": ["--size", "16", "--samples", "512"],
    "synth": ["--size", "16", "--samples", "1024", "--spp", "16", "--passes", "2"],
    # the tables' own error (4 tables) is tested elsewhere: one table here
    "fit": ["--samples", "512", "--paths", "64", "--table-error", "0"],
    "mcmc": ["--samples", "512", "--paths", "64", "--table-error", "0", "--walkers", "12", "--steps", "20"],
    "demo": ["--size", "20", "--steps", "24"],
    "materials": [],
    "models": [],
}


def readme_commands() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    lines = [line.strip() for block in blocks for line in block.splitlines()]
    commands = []
    for line in lines:
        for part in line.split("&&"):
            part = part.strip()
            if part.startswith("bssrdf ") or part.startswith("python examples/"):
                commands.append(part)
    return commands


def test_readme_is_short_and_quotes_no_commit_or_issue():
    """A newcomer's page: at most 120 lines, no commit hash and no issue number (their
    provenance is docs/benchmarks.md's)."""
    text = README.read_text()
    assert len(text.splitlines()) <= 120
    hashes = re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", text)
    assert not hashes, hashes
    issues = re.findall(r"(?i)\bissues? \d+|#\d+\b", text)
    assert not issues, issues


def test_readme_shows_the_main_commands():
    commands = readme_commands()
    shown = {shlex.split(c)[1] for c in commands if c.startswith("bssrdf ")}
    assert {"demo", "render", "synth", "fit", "mcmc", "materials"} <= shown, shown


@pytest.mark.slow
def test_readme_commands_run(tmp_path, monkeypatch, capsys):
    pytest.importorskip("mitsuba")  # the README's synth example uses the reference renderer
    monkeypatch.chdir(tmp_path)
    for command in readme_commands():
        argv = shlex.split(command)
        if argv[0] == "bssrdf":
            sub = argv[1]
            code = main(argv[1:] + FAST[sub])
            assert code == 0, (command, capsys.readouterr().err)
        else:  # an example script: run its main with fast settings
            import runpy

            script = Path(__file__).resolve().parent.parent / argv[1]
            monkeypatch.setattr(sys, "argv", [str(script), *argv[2:], "--size", "16", "--samples", "512"])
            runpy.run_path(str(script), run_name="__main__")


def readme_python() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.slow
def test_readme_python_runs(tmp_path, monkeypatch):
    """The README's Python example, as written but at 16 px and a short chain."""
    monkeypatch.chdir(tmp_path)
    blocks = readme_python()
    assert len(blocks) == 1 and "fitting.fit(" in blocks[0]
    code = blocks[0].replace("size=32", "size=16").replace("n_steps=500", "n_steps=40")
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    result, image = namespace["result"], namespace["image"]
    assert image.shape == (16, 16, 3) and result.rung == "tabulated"
    truth = namespace["marble"]
    for c, channel in enumerate("RGB"):  # the default model's own target: the truth in its 95% intervals
        assert result.intervals[f"sigma_s[{channel}]"].contains(float(truth.sigma_s[c]))


@pytest.mark.slow
def test_fit_your_image_example_runs(tmp_path, monkeypatch):
    """examples/fit_your_image.py runs end to end on an EXR of a known material and scene."""
    import runpy

    import numpy as np

    import bssrdf_jax as bj
    import data_synth

    monkeypatch.chdir(tmp_path)
    scene = data_synth.scenes.sphere(size=16)
    skin = bj.materials.get("skin1")
    target = data_synth.make_target(scene, skin, noise="shot:1e5", seed=3, n_samples=16384, progress=False)
    bj.io.write_image(tmp_path / "photo.exr", target.image)
    scene.mesh.export(tmp_path / "object.ply")
    cam = scene.camera
    camera = ":".join(",".join(f"{x:.9g}" for x in np.ravel(v)) for v in (cam.origin, cam.target, cam.up))
    light = scene.lights[0]
    args = [
        "photo.exr",
        "--mesh",
        "object.ply",
        "--eta",
        str(float(skin.eta)),
        "--camera",
        f"{camera}:{cam.fov_deg}",
    ]
    args += ["--light", light.spec, "--noise-std", "1e-3", "--samples", "4096", "--steps", "40"]
    script = Path(__file__).resolve().parent.parent / "examples" / "fit_your_image.py"
    monkeypatch.setattr(sys, "argv", [str(script), *args])
    runpy.run_path(str(script), run_name="__main__")
    assert (tmp_path / "fit_out" / "corner.png").exists()
