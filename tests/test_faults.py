"""The fault set (issue 44, item 6): damaged inputs, unwritable outputs and signals mid-trace.

Each case runs the command line as a user would and asserts what the user sees: exit status 2
(bad input) or 130 (Ctrl-C), one line on stderr and no traceback, and no output file, whole or
partial.  Signals go to a real subprocess; the rest run in-process (an exception escaping
``main`` would fail the test just the same).
"""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import OpenImageIO as oiio
import pytest

from bssrdf_cli.main import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def saved_target(tmp_path_factory):
    folder = tmp_path_factory.mktemp("target")
    argv = ["synth", "--scene", "cube", "--size", "8", "--samples", "4096", "--noise", "shot:1e4"]
    assert main([*argv, "--out", str(folder / "t")]) == 0
    return folder / "t"


def _copy(saved, folder):
    for suffix in (".exr", ".json"):
        (folder / f"t{suffix}").write_bytes(saved.with_suffix(suffix).read_bytes())
    return folder / "t"


def _truncate(path):
    exr = path.with_suffix(".exr")
    exr.write_bytes(exr.read_bytes()[: exr.stat().st_size // 2])


def _wrong_shape(path):
    sidecar = path.with_suffix(".json")
    data = json.loads(sidecar.read_text())
    data["shape"] = [16, 16, 3]
    sidecar.write_text(json.dumps(data))


def _other_image(path):
    exr = path.with_suffix(".exr")
    stack = oiio.ImageInput.open(str(exr)).read_image("float")
    stack[..., 0] *= 1.5  # another image of the same shape: the checksum no longer matches
    out = oiio.ImageOutput.create(str(exr))
    out.open(str(exr), oiio.ImageSpec(stack.shape[1], stack.shape[0], stack.shape[2], "float"))
    out.write_image(np.ascontiguousarray(stack))
    out.close()


def _nan_pixels(path):
    exr = path.with_suffix(".exr")
    stack = oiio.ImageInput.open(str(exr)).read_image("float")
    stack[2:4, 2:4, :3] = np.nan
    out = oiio.ImageOutput.create(str(exr))
    out.open(str(exr), oiio.ImageSpec(stack.shape[1], stack.shape[0], stack.shape[2], "float"))
    out.write_image(np.ascontiguousarray(stack))
    out.close()
    sidecar = path.with_suffix(".json")  # the sidecar agrees, so only the pixels are wrong
    data = json.loads(sidecar.read_text())
    data["checksum"] = float("nan")
    sidecar.write_text(json.dumps(data))


DAMAGE = {
    "truncated image": (_truncate, "cannot decode the pixels of"),
    "sidecar of another shape": (_wrong_shape, "but its sidecar says [16, 16, 3]"),
    "image that is not the sidecar's": (_other_image, "does not match its sidecar"),
    "NaN pixels": (_nan_pixels, "has 4 pixels with NaN or inf values"),
}


def _one_line(err):
    """One message line (progress bars, which redraw with carriage returns, aside), no traceback."""
    lines = [line for line in err.splitlines() if line.startswith("bssrdf ")]
    return len(lines) == 1 and "Traceback" not in err


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_target_is_refused_with_one_line(saved_target, tmp_path, capsys, damage):
    spoil, message = DAMAGE[damage]
    path = _copy(saved_target, tmp_path)
    spoil(path)
    out = tmp_path / "fit.json"
    assert main(["fit", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "bssrdf fit: error:" in err and message in err, err
    assert not out.exists() and not list(tmp_path.glob(".fit.*"))


def test_an_unwritable_output_is_refused_with_one_line(saved_target, tmp_path, capsys):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("a file where the output's folder should be")
    for argv in (
        ["render", "--size", "8", "--samples", "1024", "--out", str(blocker / "r.exr")],
        ["fit", str(saved_target), "--out", str(blocker / "fit.json")],
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert _one_line(err) and "not_a_folder is a file, not a folder" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["not_a_folder"]


def _render_until_tracing(tmp_path):
    """An own-shape render far too long to finish (16 px, 10^6 paths per pixel and node: hours),
    started and waited for until its walks run."""
    out, log = tmp_path / "r.exr", tmp_path / "stderr.txt"
    argv = ["bssrdf", "render", "--model", "own-shape", "--eta", "1", "--size", "16", "--paths", "1000000"]
    argv += ["--out", str(out)]
    # Python keeps SIGINT ignored when it starts ignored (a job a non-interactive shell put in the
    # background, as a CI runner may): give the command a terminal's Ctrl-C, as a user has
    start = (
        "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        f"sys.argv = {argv!r}; runpy.run_module('bssrdf_cli.main', run_name='__main__')"
    )
    command = [sys.executable, "-c", start]
    stderr = open(log, "w")
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr)
    deadline = time.monotonic() + 300
    while "tracing paths:   0%" not in log.read_text() and time.monotonic() < deadline:
        assert process.poll() is None, log.read_text()
        time.sleep(0.2)
    time.sleep(2.0)  # the walks are running now
    return process, stderr, out, log


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_a_signal_mid_trace_leaves_no_file(tmp_path, sig):
    """SIGINT: the running GIL-free walks are told to stop, the command prints one line and exits
    130.  SIGKILL: nothing can run, and nothing half-written is left.  (The 300 s bound only keeps a
    hang from stalling the suite; without the stop flag the walks would run on for hours.)"""
    process, stderr, out, log = _render_until_tracing(tmp_path)
    try:
        process.send_signal(sig)
        returncode = process.wait(timeout=300)
    finally:
        process.kill()
        stderr.close()
    text = log.read_text()
    if sig == signal.SIGINT:
        assert returncode == 130, text
        assert text.rstrip().splitlines()[-1].split("\r")[-1].strip() == "bssrdf render: interrupted", text
        assert "Traceback" not in text
    else:
        assert returncode == -signal.SIGKILL
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["stderr.txt"]
