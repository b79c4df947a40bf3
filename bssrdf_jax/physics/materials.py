"""Measured media as presets (Jensen et al. 2001 Table 1; Narasimhan et al. 2006).

The table (``data/measured_media.csv``, shipped with the package) gives the reduced scattering
coefficient ``sigma_s'`` and ``sigma_a`` in mm^-1 per RGB channel and the relative index used
with each material.  With the default isotropic phase (g = 0), ``sigma_s = sigma_s'``.
"""

from __future__ import annotations

import csv
import difflib
import functools
import importlib.resources

from ._material import Material

__all__ = ["get", "names", "source"]


@functools.cache
def _table() -> dict[str, dict]:
    text = importlib.resources.files("bssrdf_jax").joinpath("data/measured_media.csv").read_text()
    rows = {}
    for row in csv.DictReader(text.splitlines()):
        rows[row["name"].lower()] = {
            "name": row["name"],
            "source": row["source"],
            "sigma_s_reduced": [float(row[f"sigma_s_prime_{c}"]) for c in "rgb"],
            "sigma_a": [float(row[f"sigma_a_{c}"]) for c in "rgb"],
            "eta": float(row["eta"]),
        }
    return rows


def names() -> list[str]:
    """Names of all presets, as spelled in the source tables."""
    return [row["name"] for row in _table().values()]


def _row(name: str) -> dict:
    key = name.strip().lower()
    table = _table()
    if key not in table:
        close = difflib.get_close_matches(key, list(table), n=3, cutoff=0.4)
        suggestion = ", ".join(table[c]["name"] for c in close) or "none"
        raise KeyError(f"unknown material {name!r}; closest names: {suggestion}")
    return table[key]


def get(name: str, g: float = 0.0) -> Material:
    """The preset ``name`` (case-insensitive) as a :class:`Material` (mm^-1).

    Args:
        name: a name from :func:`names`, e.g. ``"marble"``, ``"skin1"``, ``"wholemilk"``.
        g: Henyey-Greenstein mean cosine; the measured reduced coefficient is kept, so
            ``sigma_s = sigma_s' / (1 - g)``.
    Raises:
        KeyError: unknown name (the message lists the closest names).
    """
    row = _row(name)
    return Material.from_reduced(row["sigma_s_reduced"], row["sigma_a"], g=g, eta=row["eta"])


def source(name: str) -> str:
    """The publication a preset's coefficients come from."""
    return _row(name)["source"]
