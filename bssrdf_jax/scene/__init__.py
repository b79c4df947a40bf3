"""Scene description (mesh in mm, camera, lights; Mitsuba 3's conventions), layered objects (nested
regions, :class:`LayeredScene`) and geometry preparation."""

from ._layered import LayeredScene, Region
from ._prepare import Prepared, prepare
from ._scene import Camera, DirectionalLight, EnvironmentLight, PointLight, Scene, parse_light

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "LayeredScene",
    "PointLight",
    "Region",
    "Prepared",
    "Scene",
    "parse_light",
    "prepare",
]
