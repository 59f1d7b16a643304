"""Scenes: the description and its JSON loading (``description``), the built-in scenes
(``builtin``), the packed form the tracer reads (``packed``) and its BVH (``bvh``)."""

from .builtin import BUILTIN, builtin_scene
from .description import Camera, Material, Quad, Scene, SceneError, Sphere, load_scene, scene_from_dict
from .packed import PackedScene, pack

__all__ = ["BUILTIN", "Camera", "Material", "PackedScene", "Quad", "Scene", "SceneError", "Sphere",
           "builtin_scene", "load_scene", "pack", "scene_from_dict"]  # fmt: skip
