"""Image-texture lookup: bilinear, wrapping (pbrt's default "repeat")."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._model import Textures


def lookup(textures: Textures, tex: Int[Array, ""], uv: Float[Array, "2"]) -> Float[Array, "3"]:
    """Bilinear RGB lookup of texture `tex` at uv; uv (0, 0) is the bottom-left of the image.

    Returns zeros when there are no textures; callers select the table's constant reflectance
    for materials without a texture (tex < 0).
    """
    if textures.offset.shape[0] == 0:
        return jnp.zeros(3, textures.texel.dtype)
    t = jnp.maximum(tex, 0)
    w, h, off = textures.width[t], textures.height[t], textures.offset[t]
    x = uv[0] * w - 0.5
    y = (1.0 - uv[1]) * h - 0.5  # row 0 is the top of the image (v = 1)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    xi = jnp.mod(jnp.stack([x0, x0 + 1]).astype(jnp.int32), w)
    yi = jnp.mod(jnp.stack([y0, y0 + 1]).astype(jnp.int32), h)
    texel = textures.texel[off + yi[:, None] * w + xi[None, :]]  # (2, 2, 3)
    wx = jnp.stack([1 - fx, fx])
    wy = jnp.stack([1 - fy, fy])
    return jnp.einsum("i,j,ijc->c", wy, wx, texel)
