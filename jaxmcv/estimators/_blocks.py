"""Blocks of pixels for MCV's pooled form (issue 31): the tile layout that keeps a block together,
which slots of a tile are real pixels, the block's representative points, and the block's
sufficient statistics with one pixel's own samples left out.

Layout (`block_layout`). The image is cut into B × B blocks (the last column and row of blocks
clipped by the image's edge); a render's tiles take the pixels block by block, each block as B²
consecutive slots in row-major order within the block. A slot outside the image repeats its block's
first pixel (its origin, always inside). A tile holds a multiple of B² slots, so every group of B²
consecutive slots of a tile is one block; `slot_valid` tells the real slots from the repeats
(a repeated id is not the id its place in the block expects), also for the tiles' end padding
(repeats of the last slot, which form groups of their own). The image is put back by the inverse
permutation (`inverse`), which reads each pixel from its real slot.

Leave-own-pixel-out statistics (`leave_out`). The block's total T over its real pixels is the
exact many-way Chan merge of their centred statistics (`block_total`); T minus pixel q is the
inverse of the pairwise merge: W' = W_T − W_q, φ̄' = (W_T φ̄_T − W_q φ̄_q) / W', and
M' = M_T − M_q − W_q d_q d_qᵀ − W' d' d'ᵀ with d = φ̄ − φ̄_T (the same for the cross and y terms).
A fit on T − q does not depend on pixel q's samples, so q's CV estimate on its own samples is
unbiased (the pixels' sample streams are independent, with either sampler).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._regression import Stats, _safe_div


def block_layout(W: int, H: int, B: int) -> np.ndarray:
    """Slot → pixel id (L,), L = ⌈W/B⌉ ⌈H/B⌉ B², blocks in row-major order, each block's B² slots
    row-major; a slot outside the image holds its block's origin (module doc)."""
    nbx, nby = -(-W // B), -(-H // B)
    by, bx, j = np.meshgrid(np.arange(nby), np.arange(nbx), np.arange(B * B), indexing="ij")
    x, y = bx * B + j % B, by * B + j // B
    inside = (x < W) & (y < H)
    origin = (by * B) * W + bx * B
    return np.where(inside, y * W + x, origin).reshape(-1).astype(np.int32)


def inverse(order: np.ndarray, num: int) -> np.ndarray:
    """Pixel id → its real slot in ``order`` (num,): the first slot holding it (a block's origin
    comes before the repeats of it that fill the block's slots outside the image)."""
    inv = np.full(num, -1, np.int64)
    ids = order[::-1]
    inv[ids] = len(order) - 1 - np.arange(len(order))   # the last write wins: the first slot
    if np.any(inv < 0):
        raise AssertionError("block layout misses a pixel")
    return inv.astype(np.int32)


def slot_valid(pixels: Int[Array, " P"], W: int, H: int, B: int) -> Bool[Array, " P"]:
    """Whether each slot of a tile in the block layout is a real pixel (P a multiple of B²): its id
    is the one its place in its group of B² expects from the group's first slot, the origin."""
    g = pixels.reshape(-1, B * B)
    x0, y0 = g[:, :1] % W, g[:, :1] // W
    j = jnp.arange(B * B)
    x, y = x0 + j % B, y0 + j // B
    return ((x < W) & (y < H) & (g == y * W + x)).reshape(-1)


def block_rep_raster(pixels: Int[Array, " P"], W: int, H: int, B: int, offsets: Float[Array, "M 2"]
                     ) -> Float[Array, "GM 2"]:
    """Raster positions of each block's M rep points (G = P / B² blocks): the unit-square
    ``offsets`` stretched over the block's part inside the image, (G * M, 2)."""
    o = pixels.reshape(-1, B * B)[:, 0]
    x0, y0 = (o % W).astype(offsets.dtype), (o // W).astype(offsets.dtype)
    ext = jnp.stack([jnp.minimum(B, W - x0), jnp.minimum(B, H - y0)], axis=-1)       # (G, 2)
    org = jnp.stack([x0, y0], axis=-1)
    return (org[:, None, :] + offsets[None] * ext[:, None, :]).reshape(-1, 2)


def block_total(stats: Stats, valid: Bool[Array, " B2"]) -> Stats:
    """The merged statistics of one block's real pixels: ``stats`` with a leading (B²,) pixel axis
    (fields (B², C, ...)); the many-way form of Chan's merge (module doc)."""
    w = jnp.where(valid[:, None], stats.W, 0.0)                                   # (B2, C)
    n = jnp.sum(jnp.where(valid[:, None], stats.n, 0.0), axis=0)
    Wt = jnp.sum(w, axis=0)
    mphi = _safe_div(jnp.sum(w[..., None] * stats.mean_phi, axis=0), Wt[:, None])
    my = _safe_div(jnp.sum(w * stats.mean_y, axis=0), Wt)
    dphi = stats.mean_phi - mphi                                                  # (B2, C, K)
    dy = stats.mean_y - my
    v = valid[:, None, None]
    Mpp = jnp.sum(jnp.where(v[..., None], stats.M_phiphi + w[..., None, None] * dphi[..., :, None] * dphi[..., None, :],
                            0.0), axis=0)
    Mpy = jnp.sum(jnp.where(v, stats.M_phiy + w[..., None] * dphi * dy[..., None], 0.0), axis=0)
    Myy = jnp.sum(jnp.where(valid[:, None], stats.M_yy + w * dy * dy, 0.0), axis=0)
    return Stats(n=n, W=Wt, mean_phi=mphi, mean_y=my, M_phiphi=Mpp, M_phiy=Mpy, M_yy=Myy)


def leave_out(total: Stats, own: Stats) -> Stats:
    """``total`` minus ``own`` (one pixel's statistics, part of the total): the inverse of the
    pairwise merge (module doc). Fields (C, ...); where nothing is left, zeros."""
    Wr = jnp.maximum(total.W - own.W, 0.0)
    left = Wr > 0
    mphi = jnp.where(left[:, None], _safe_div(total.W[:, None] * total.mean_phi - own.W[:, None] * own.mean_phi,
                                              Wr[:, None]), 0.0)
    my = jnp.where(left, _safe_div(total.W * total.mean_y - own.W * own.mean_y, Wr), 0.0)
    dq_phi, dq_y = own.mean_phi - total.mean_phi, own.mean_y - total.mean_y
    dr_phi, dr_y = mphi - total.mean_phi, my - total.mean_y
    wq = own.W
    Mpp = (total.M_phiphi - own.M_phiphi - wq[:, None, None] * dq_phi[:, :, None] * dq_phi[:, None, :]
           - Wr[:, None, None] * dr_phi[:, :, None] * dr_phi[:, None, :])
    Mpy = total.M_phiy - own.M_phiy - wq[:, None] * dq_phi * dq_y[:, None] - Wr[:, None] * dr_phi * dr_y[:, None]
    Myy = total.M_yy - own.M_yy - wq * dq_y ** 2 - Wr * dr_y ** 2
    keep = lambda a: jnp.where(left.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0)  # noqa: E731
    return Stats(n=jnp.maximum(total.n - own.n, 0.0), W=Wr, mean_phi=mphi, mean_y=my,
                 M_phiphi=keep(Mpp), M_phiy=keep(Mpy), M_yy=jnp.maximum(keep(Myy), 0.0))
