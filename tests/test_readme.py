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
    "fit": ["--samples", "512", "--single-nodes", "4"],
    "mcmc": ["--samples", "512", "--single-nodes", "4", "--walkers", "12", "--steps", "20"],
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
