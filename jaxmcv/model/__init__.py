"""The device-side scene model, the bottom layer: the pytrees a loader produces (`Scene` and its
parts), the material and shape kind codes, and the two kernels that read them without any other
layer (`generate_ray` for the camera, `lookup` for textures).

Layers, bottom up: ``model`` → ``bsdf``, ``geometry``, ``lights`` (device kernels over the model) →
``scene`` (host loaders and the build of a `Scene`, which calls the BVH and light-tree builders) →
``integrand``, ``estimators`` → rendering, the CLI. No module imports one of a higher layer.
"""

from ._camera import generate_ray, screen_extent
from ._scene import (COATED_DIFFUSE, CONDUCTOR, DIELECTRIC, DIFFUSE, DIFFUSE_TRANSMISSION, DISK, MATERIAL_KINDS,
                     SPHERE, TRIANGLE, Alpha, Camera, Lights, Materials, Scene, SceneInfo, Shapes, Textures,
                     empty_i, for_jit)
from ._texture import lookup

__all__ = ["COATED_DIFFUSE", "CONDUCTOR", "DIELECTRIC", "DIFFUSE", "DIFFUSE_TRANSMISSION", "DISK", "MATERIAL_KINDS",
           "SPHERE", "TRIANGLE", "Alpha", "Camera", "Lights", "Materials", "Scene", "SceneInfo", "Shapes",
           "Textures", "empty_i", "for_jit", "generate_ray", "lookup", "screen_extent"]
