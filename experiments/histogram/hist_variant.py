"""The histogram as it was before 838f1c1 (``git show 80822ba:bssrdf_jax/scene/_histogram.py``),
patched at import: numba's cache off, per-pixel counters (``stats``: cells visited, samples summed
in one-edge leaves, in multi-edge leaves, whole cells added) and two switches, SOA32 (samples read
as float32) and MORTON (pixels walked in Z order).  Run from the repository root."""

import subprocess
import sys
import tempfile
from pathlib import Path

PATCHES = [  # (old text, new text), each must occur in the old file
    ("cache=True", "cache=False"),
    ("_TOP_LEVEL = 2\n", "_TOP_LEVEL = 2\nSOA32 = False\nMORTON = False\n"),
    ("steps, out, disk_count):", "steps, out, disk_count, stats):"),
    ("            c = stack[top]\n", "            c = stack[top]\n            stats[p, 0] += 1\n"),
    ("                out[p, b_near, 0] += cell_power[c, 0]\n",
     "                stats[p, 3] += 1\n                out[p, b_near, 0] += cell_power[c, 0]\n"),
    ("                    beyond0, beyond1, beyond2, n_beyond = _beyond(",
     "                    stats[p, 1] += last - first\n                    beyond0, beyond1, beyond2, n_beyond = _beyond("),
    ("                    for i in range(first, last):\n                        dx, dy, dz = soa[0, i] - px",
     "                    stats[p, 2] += last - first\n                    for i in range(first, last):\n"
     "                        dx, dy, dz = soa[0, i] - px"),
    ("    soa = np.ascontiguousarray(np.concatenate([samples, power], 1).T)\n",
     "    soa = np.ascontiguousarray(np.concatenate([samples, power], 1).T)\n"
     "    if SOA32:\n        soa = soa.astype(np.float32)\n"
     "    inv = None\n    if MORTON:\n"
     "        o = np.argsort(_morton(pixels, pixels.min(0), pixels.max(0)), kind='stable')\n"
     "        inv = np.empty_like(o)\n        inv[o] = np.arange(len(o))\n        pixels = pixels[o]\n"),
    ("    disk_count = np.zeros(len(pixels), np.int64)\n",
     "    disk_count = np.zeros(len(pixels), np.int64)\n    global stats\n    stats = np.zeros((len(pixels), 4), np.int64)\n"),
    ("            disk_count[lo : lo + chunk],\n        )", "            disk_count[lo : lo + chunk],\n            stats[lo : lo + chunk],\n        )"),
    ("    return (out, disk_count) if return_disk_count else out",
     "    if inv is not None:\n        out, disk_count = out[inv], disk_count[inv]\n"
     "    return (out, disk_count) if return_disk_count else out"),
]


def load():
    source = subprocess.run(["git", "show", "80822ba:bssrdf_jax/scene/_histogram.py"], check=True,
                            capture_output=True, text=True).stdout
    for old, new in PATCHES:
        assert old in source, old
        source = source.replace(old, new)
    folder = Path(tempfile.mkdtemp())
    (folder / "hist_old.py").write_text(source)
    sys.path.insert(0, str(folder))
    import hist_old

    return hist_old
