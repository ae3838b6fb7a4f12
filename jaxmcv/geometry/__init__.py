"""Geometry: host BVH build, jittable ray casting (JAX BVH or Embree), ray offsets.

Public names: build_bvh, BVH, trace, occluded, Hit, miss, spawn_ray, spawn_ray_to, offset_origin,
brute_trace, brute_occluded, surface_point.
"""

from ._brute import brute_occluded, brute_trace
from ._bvh import BVH, build_bvh
from ._hit import Hit, choose, miss
from ._offset import offset_origin, spawn_ray, spawn_ray_to, surface_point
from ._trace import occluded, trace

__all__ = ["BVH", "Hit", "brute_occluded", "brute_trace", "build_bvh", "choose", "miss", "occluded",
           "offset_origin", "spawn_ray", "spawn_ray_to", "surface_point", "trace"]
