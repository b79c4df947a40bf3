"""Physics: the material, boundary optics, single scattering and the measured presets (mm, mm^-1)."""

from . import materials, optics, single
from ._material import Material

__all__ = ["Material", "materials", "optics", "single"]
