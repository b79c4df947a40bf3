"""Rendering: the differentiable renderer, its linear form and the tabulated single scattering."""

from ._linear import LinearForm, evaluate_linear, linear_form, linear_weights
from ._render import MODES, TERMS, render, render_lambertian, render_pixels, resolve_terms
from ._single_table import SingleScatteringTable, tabulate_single_scattering

__all__ = [
    "MODES",
    "TERMS",
    "LinearForm",
    "SingleScatteringTable",
    "evaluate_linear",
    "linear_form",
    "linear_weights",
    "render",
    "render_lambertian",
    "render_pixels",
    "resolve_terms",
    "tabulate_single_scattering",
]
