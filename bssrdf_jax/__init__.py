"""bssrdf-jax: differentiable rendering and inversion of translucent materials (Jensen et al. 2001).

Units are mm and mm^-1 throughout.
"""

from . import io, materials, optics, profiles, single
from ._linear import LinearForm, evaluate_linear, linear_form, linear_weights
from ._material import Material
from ._prepare import Prepared, prepare
from ._render import covered, render, render_lambertian, render_pixels
from ._scene import Camera, DirectionalLight, EnvironmentLight, PointLight, Scene
from ._single_table import SingleScatteringTable, tabulate_single_scattering

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "LinearForm",
    "Material",
    "PointLight",
    "Prepared",
    "Scene",
    "SingleScatteringTable",
    "io",
    "materials",
    "optics",
    "prepare",
    "profiles",
    "covered",
    "evaluate_linear",
    "linear_form",
    "linear_weights",
    "render",
    "render_lambertian",
    "render_pixels",
    "single",
    "tabulate_single_scattering",
]
__version__ = "0.1.0"
