"""Scene description (mesh in mm, camera, lights; Mitsuba 3's conventions) and geometry preparation."""

from ._prepare import Prepared, prepare
from ._scene import Camera, DirectionalLight, EnvironmentLight, PointLight, Scene, parse_light

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "PointLight",
    "Prepared",
    "Scene",
    "parse_light",
    "prepare",
]
