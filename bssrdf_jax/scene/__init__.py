"""Scene description (mesh in mm, camera, lights; Mitsuba 3's conventions), layered objects (nested
regions, :class:`LayeredScene`) and geometry preparation."""

from ._layered import LayeredScene, Region
from ._lights import DirectionalLight, EnvironmentLight, PointLight, RectLight, SphereLight, parse_light
from ._prepare import Prepared, prepare
from ._scene import Camera, Scene

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "LayeredScene",
    "PointLight",
    "RectLight",
    "Region",
    "Prepared",
    "Scene",
    "SphereLight",
    "parse_light",
    "prepare",
]
