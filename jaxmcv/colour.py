"""Colour: the luminance of linear RGB (Rec. 709 / sRGB primaries), and an RGB mean rescaled to
a luminance estimate (the paper's §6: the CVs estimate luminance, the colour comes from the mean)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# linear Rec. 709; a NumPy constant, so that importing jaxmcv starts no JAX backend (which
# `jax.distributed.initialize` must precede)
LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)


def luminance(rgb: Float[Array, "... 3"]) -> Float[Array, "..."]:
    return rgb @ jnp.asarray(LUMINANCE, rgb.dtype)


def rgb_from_luminance(mean_rgb, Y_est):
    """Paper §6: scale the mean colour so its luminance is the CV estimate; where the mean's
    luminance is 0 (or subnormal) the plain mean. The guard is relative to the float range, not an
    absolute radiance, so the estimate is linear in the scene's radiance scale."""
    Y = luminance(mean_rgb)
    ok = jnp.abs(Y) > jnp.finfo(Y.dtype).tiny
    return jnp.where(ok[..., None], mean_rgb * (Y_est / jnp.where(ok, Y, 1.0))[..., None], mean_rgb)
