"""Camera rays (pbrt-v4's perspective camera, pinhole, no depth of field)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._scene import Camera


def screen_extent(resolution: tuple[int, int]) -> tuple[float, float]:
    """Half-extents (sx, sy) of the screen window at z = 1 in units of tan(fov/2).

    pbrt: the fov spans the shorter axis, so the shorter half-extent is 1 and the longer one is the
    aspect ratio.
    """
    W, H = resolution
    return (W / H, 1.0) if W >= H else (1.0, H / W)


def generate_ray(camera: Camera, raster: Float[Array, "2"]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """World-space ray (origin, unit direction) through the raster point (x, y).

    raster: continuous pixel coordinates, (0, 0) at the image's top-left corner, (W, H) at the
    bottom-right; pixel (i, j) covers [i, i + 1) x [j, j + 1). Camera space looks down +z with +y
    up and +x to the image's right (pbrt).
    """
    W, H = camera.resolution
    ex, ey = screen_extent(camera.resolution)
    sx = (2.0 * raster[0] / W - 1.0) * ex
    sy = (1.0 - 2.0 * raster[1] / H) * ey
    d_cam = jnp.stack([sx * camera.tan_half_fov, sy * camera.tan_half_fov, jnp.ones_like(sx)])
    M = camera.camera_to_world
    d = M[:3, :3] @ d_cam
    return M[:3, 3], d / jnp.linalg.norm(d)
