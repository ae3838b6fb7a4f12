"""Scenes: the device pytrees, the host-side raw form, loaders and built-ins."""

from ._build import build_scene
from ._load import load_raw, load_scene
from ..model import Camera, Lights, Materials, Scene, SceneInfo, Shapes, Textures
from ._raw import RawCamera, RawDisk, RawLight, RawMaterial, RawMesh, RawScene, RawSphere, RawTexture, look_at

__all__ = ["Camera", "Lights", "Materials", "RawCamera", "RawDisk", "RawLight", "RawMaterial", "RawMesh", "RawScene",
           "RawSphere", "RawTexture", "Scene", "SceneInfo", "Shapes", "Textures", "build_scene", "load_raw",
           "load_scene", "look_at"]
