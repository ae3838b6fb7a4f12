"""Image-texture lookup: bilinear or nearest, wrapping (pbrt's default "repeat")."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._scene import Textures


def lookup(textures: Textures, tex: Int[Array, ""], uv: Float[Array, "2"]) -> Float[Array, "3"]:
    """RGB of texture `tex` at uv; uv (0, 0) is the bottom-left of the image.

    Bilinear between texel centres, or (``Textures.nearest``) the texel holding uv. Returns zeros
    when there are no textures; callers select the table's constant for materials without a
    texture (tex < 0).
    """
    if textures.offset.shape[0] == 0:
        return jnp.zeros(3, textures.texel.dtype)
    t = jnp.maximum(tex, 0)
    w, h, off = textures.width[t], textures.height[t], textures.offset[t]
    half = 0.5 if textures.nearest is None else jnp.where(textures.nearest[t], 0.0, 0.5)
    x = uv[0] * w - half
    y = (1.0 - uv[1]) * h - half  # row 0 is the top of the image (v = 1)
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    if textures.nearest is not None:  # weights (1, 0): the texel (x0, y0) alone
        fx, fy = jnp.where(textures.nearest[t], 0.0, fx), jnp.where(textures.nearest[t], 0.0, fy)
    xi = jnp.mod(jnp.stack([x0, x0 + 1]).astype(jnp.int32), w)
    yi = jnp.mod(jnp.stack([y0, y0 + 1]).astype(jnp.int32), h)
    texel = textures.texel[off + yi[:, None] * w + xi[None, :]]  # (2, 2, 3)
    wx = jnp.stack([1 - fx, fx])
    wy = jnp.stack([1 - fy, fy])
    return jnp.einsum("i,j,ijc->c", wy, wx, texel)
