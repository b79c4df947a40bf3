"""bssrdf-jax: differentiable rendering and inversion of translucent materials (Jensen et al. 2001).

Units are mm and mm^-1 throughout.  Layout (each group a subpackage, its public names here):

- ``physics``: :class:`Material`, ``materials`` (measured presets), ``optics`` (Fresnel),
  ``single`` (single scattering);
- ``models``: the profile-model interface :class:`models.ProfileModel` and the named models;
  ``profiles``: the same quantities as functions;
- ``scene``: :class:`Scene`, :class:`Camera`, the lights, layered objects (:class:`LayeredScene`
  of nested :class:`Region` s), and :func:`prepare` (all geometry, once);
- ``rendering``: :func:`render` and its linear form, tabulated single scattering;
- ``transport``: exact transport in the object's own shape (:func:`trace_paths` ->
  :class:`PathTable`, rendered by :func:`render` like a prepared scene);
- ``io``: images.
"""

from . import io, models, transport
from ._compile_cache import enable_compilation_cache, relieve_memory_maps
from .models import profiles
from .physics import Material, materials, optics, single
from .rendering import (
    LinearForm,
    SingleScatteringTable,
    evaluate_linear,
    linear_form,
    linear_weights,
    render,
    render_lambertian,
    render_pixels,
    tabulate_single_scattering,
)
from .scene import (
    Camera,
    DirectionalLight,
    EnvironmentLight,
    LayeredScene,
    PointLight,
    Prepared,
    RectLight,
    Region,
    Scene,
    SphereLight,
    parse_light,
    prepare,
)
from .transport import JointPathTable, PathTable, trace_joint_paths, trace_paths

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "JointPathTable",
    "LayeredScene",
    "LinearForm",
    "PathTable",
    "Material",
    "PointLight",
    "Prepared",
    "RectLight",
    "Region",
    "Scene",
    "SphereLight",
    "SingleScatteringTable",
    "enable_compilation_cache",
    "evaluate_linear",
    "io",
    "linear_form",
    "linear_weights",
    "materials",
    "models",
    "optics",
    "parse_light",
    "prepare",
    "profiles",
    "relieve_memory_maps",
    "render",
    "render_lambertian",
    "render_pixels",
    "single",
    "tabulate_single_scattering",
    "trace_joint_paths",
    "trace_paths",
    "transport",
]
__version__ = "0.1.0"
