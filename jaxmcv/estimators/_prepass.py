"""MCV's cluster pre-pass: the rep points and light cuts of every pixel of an image, without samples,
to size the per-pixel cluster slots (`MCV.prepare`) and to map the clusters (`jaxmcv stats`).

The coefficient state is C × K per pixel for C cluster slots. `resolve_max_clusters` sets C to
the largest cluster count of any pixel of the image, so no pixel of it merges; an unresolved MCV
uses the worst case min(M (max_cut − 1) + 1, N), correct but larger (benchmarks/RESULTS.md gives
the counts measured on the built-in scenes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import _xla
from ..integrand import primary
from ..model import for_jit
from ._clusters import max_clusters_bound, max_open, partition_from_opened
from ._regression import _safe_div

RESOLVE_TILE = 1024  # pixels per tile of the pre-pass


def mean_cut_size(hit: Bool[Array, "P M"], size: Int[Array, "P M"], dtype) -> Float[Array, " P"]:
    """Each pixel's mean cut size over its rep points that hit (0 where none did)."""
    nh = jnp.sum(hit, axis=1).astype(dtype)
    return _safe_div(jnp.sum(jnp.where(hit, size, 0), axis=1).astype(dtype), nh)


@_xla.jit(static_argnames=("tile",))
def _counts(scene, mcv: MCV, pixels, tile: int):
    """Per pixel: the cluster count before any cap (P,), the mean cut size over the rep points
    with a hit (P,), and how many rep points hit (P,)."""
    N, M, L = scene.num_lights, mcv.rep_points, mcv.max_cut
    osz, bound = max_open(N, M, L), max_clusters_bound(N, M, L)

    def one_tile(pix):
        _, opened, hit, _, _, size = mcv.rep_cuts(scene, primary(scene, mcv.rep_raster(scene, pix)))
        _, _, count = jax.vmap(lambda o, h: partition_from_opened(scene.light_tree, o, h, osz, bound))(opened, hit)
        return count, mean_cut_size(hit, size, jnp.float32), jnp.sum(hit, axis=1)

    return tuple(a.reshape(-1) for a in jax.lax.map(one_tile, pixels.reshape(-1, tile)))


def cluster_maps(scene, mcv: MCV) -> dict[str, np.ndarray]:
    """Host-side maps (H, W) of the many-light regime's clusters for every pixel of `scene`'s image,
    by a jitted, tiled pass over the rep points and their cuts only (no samples):

    ``num_clusters`` (before any ``max_clusters`` cap: the number of CVs the pixel would get, the
    E extra lights' clusters included), ``mean_cut_size`` (over the rep points with a hit) and
    ``rep_hits`` (rep points that hit). In the per-light regime every pixel has N + E clusters and
    no cuts (mean_cut_size 0; a scene with only extra lights has N = 0).
    """
    maps = _area_maps(scene, mcv)
    maps["num_clusters"] = maps["num_clusters"] + np.int32(mcv.num_extra(scene))
    return maps


def _area_maps(scene, mcv: MCV) -> dict[str, np.ndarray]:
    """`cluster_maps` with the area lights' clusters only in ``num_clusters``."""
    W, H = scene.resolution
    num = W * H
    if mcv.per_light(scene):
        return {"num_clusters": np.full((H, W), scene.num_lights, np.int32),
                "mean_cut_size": np.zeros((H, W), np.float32),
                "rep_hits": np.full((H, W), mcv.rep_points, np.int32)}
    tile = min(RESOLVE_TILE, num)
    pixels = jnp.minimum(jnp.arange(-(-num // tile) * tile, dtype=jnp.int32), num - 1)
    out = _counts(for_jit(scene), mcv.with_max_clusters(None), pixels, tile)
    names = ("num_clusters", "mean_cut_size", "rep_hits")
    return {k: np.asarray(v)[:num].reshape(H, W) for k, v in zip(names, out)}


def sampled_max_clusters(scene, mcv: MCV, pixels: int = 8192, seed: int = 0) -> int:
    """The largest area-cluster count among `pixels` pixels of the image drawn at random (all of them
    if the image has fewer): a lower bound of `resolve_max_clusters`, at a small share of its cost
    on a large image (to refuse a render that cannot fit before the full pre-pass)."""
    W, H = scene.resolution
    if mcv.per_light(scene):
        return scene.num_lights
    num = W * H
    pick = np.sort(np.random.default_rng(seed).choice(num, size=min(pixels, num), replace=False))
    tile = min(RESOLVE_TILE, pick.size)
    padded = np.resize(pick, -(-pick.size // tile) * tile).astype(np.int32)   # repeats fill the last tile
    count, _, _ = _counts(for_jit(scene), mcv.with_max_clusters(None), jnp.asarray(padded), tile)
    return int(np.max(np.asarray(count)))


def _identity(scene) -> tuple:
    """What `MCV.prepare` sizes the cluster cap for: resolution, light count and source."""
    return (tuple(scene.resolution), int(scene.num_lights), scene.info.source)


def resolve_max_clusters(scene, mcv: MCV) -> int:
    """The largest area-cluster count of any pixel of `scene`'s image (before any cap), by
    `cluster_maps` (the cap ``max_clusters`` is the area lights'; the E extra lights' clusters
    come on top); N in the per-light regime."""
    if mcv.per_light(scene):
        return scene.num_lights
    return int(np.max(_area_maps(scene, mcv)["num_clusters"]))
