"""MCV's cluster pre-pass: the rep points and light cuts of every pixel of an image, without samples,
to size the per-pixel cluster slots (`MCV.prepare`), to keep the clusters it finds for the render
(`ClusterCache`) and to map them (`jaxmcv stats`).

The coefficient state is C × K per pixel for C cluster slots. `resolve_max_clusters` sets C to
the largest cluster count of any pixel of the image, so no pixel of it merges; an unresolved MCV
uses the worst case min(M (max_cut − 1) + 1, N), correct but larger (benchmarks/RESULTS.md gives
the counts measured on the built-in scenes).

The clusters do not depend on the render's key, so the pre-pass keeps what it computed: a
`ClusterCache` holds every pixel's cluster nodes, and a render's `MCV.init` takes a tile's clusters
from it instead of cutting the light tree again at the rep points, when `ClusterCache.holds` finds
them current: the same threshold, and the same rep-point hits and light tree (sums of them, within
float rounding). Anything else (a threshold swept with `eqx.tree_at`, a camera or light moved
behind the scene's identity) recomputes the tile's clusters as before, so the cache only saves
time. The weights V are always computed by the render, from the rep points' hits, so that
``importance_power`` and ``floor`` stay traced and differentiable.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import _xla
from ..model import for_jit
from ..lights._tree_build import LightTree
from ._blocks import inverse
from ._clusters import max_clusters_bound, max_open, partition_from_opened
from ._regression import _safe_div

RESOLVE_TILE = 1024  # pixels per tile of the pre-pass
CACHE_WIDTH = 64     # cluster slots per pixel a ClusterCache holds at most (more: no cache, 256 B a pixel here)
_HIT_RTOL = 1e-4     # `ClusterCache.holds`: relative tolerance on the rep-point hit sums (float rounding
                     # differs between the pre-pass's program and a render's; a moved hit differs by far more)


def mean_cut_size(hit: Bool[Array, "P M"], size: Int[Array, "P M"], dtype) -> Float[Array, " P"]:
    """Each pixel's mean cut size over its rep points that hit (0 where none did)."""
    nh = jnp.sum(hit, axis=1).astype(dtype)
    return _safe_div(jnp.sum(jnp.where(hit, size, 0), axis=1).astype(dtype), nh)


def rep_fingerprint(p: Float[Array, "P M 3"], n: Float[Array, "P M 3"], hit: Bool[Array, "P M"]) -> Float[Array, "P 7"]:
    """Per pixel: the sums of its rep points' hit positions and normals over those with a hit, and
    their number: what a pixel's cuts depend on besides the light tree and the threshold."""
    h = hit[..., None]
    return jnp.concatenate([jnp.sum(jnp.where(h, p, 0), axis=1), jnp.sum(jnp.where(h, n, 0), axis=1),
                            jnp.sum(hit, axis=1, keepdims=True).astype(p.dtype)], axis=1)


def tree_fingerprint(tree: LightTree) -> Float[Array, "4"]:
    """Sums of the light tree's bounds, cones and powers and of its topology (4,)."""
    f = lambda a: jnp.sum(a.astype(jnp.float32))  # noqa: E731
    return jnp.stack([f(tree.lo) + f(tree.hi), f(tree.axis) + f(tree.cos_o) + f(tree.cos_e), f(tree.phi),
                      f(tree.second_or_light) + f(tree.begin)])


def _close(a, b, rtol):
    return jnp.all(jnp.abs(a - b) <= rtol * (1 + jnp.abs(b)))


class ClusterCache(eqx.Module):
    """The area-light clusters of every pixel of one image, kept by `MCV.prepare` from its
    pre-pass (module doc): ``nodes`` (H·W, C) in tree order padded -1 (no pixel merged),
    ``mean_cut_size`` (H·W,), ``hits`` (H·W, 7) the `rep_fingerprint`, ``threshold`` () and
    ``tree`` (4,) the `tree_fingerprint` they were found with."""

    nodes: Int[Array, "HW C"]
    mean_cut_size: Float[Array, " HW"]
    hits: Float[Array, "HW 7"]
    threshold: Float[Array, ""]
    tree: Float[Array, "4"]

    def holds(self, tree: LightTree, pixels: Int[Array, " P"], p, n, hit, threshold) -> Bool[Array, ""]:
        """Whether these are the clusters of all of `pixels` (traced): the same threshold, light
        tree and rep-point hits (p, n (P, M, 3), hit (P, M)) as when they were found."""
        fp = rep_fingerprint(p, n, hit)
        return ((threshold == self.threshold.astype(threshold.dtype))
                & _close(tree_fingerprint(tree), self.tree, 1e-5)
                & _close(fp, self.hits[pixels].astype(fp.dtype), _HIT_RTOL))


@_xla.jit(static_argnames=("tile", "width"))
def _counts(scene, mcv: MCV, pixels, tile: int, width: int = 0):
    """Per pixel: the cluster count before any cap (P,), the mean cut size over the rep points
    with a hit (P,), and how many rep points hit (P,); with ``width`` > 0 also the clusters' first
    ``width`` nodes (P, width) and the `rep_fingerprint` (P, 7)."""
    N, M, L = scene.num_lights, mcv.rep_points, mcv.max_cut
    osz, bound = max_open(N, M, L), max_clusters_bound(N, M, L)

    def one_tile(pix):
        _, opened, hit, p, n, size = mcv.rep_cuts(scene, mcv.cut_points(scene, pix))
        _, nodes, count = jax.vmap(lambda o, h: partition_from_opened(scene.light_tree, o, h, osz, bound))(opened, hit)
        out = (count, mean_cut_size(hit, size, jnp.float32), jnp.sum(hit, axis=1))
        return out + ((nodes[:, :width], rep_fingerprint(p, n, hit)) if width else ())

    return tuple(a.reshape((-1,) + a.shape[2:]) for a in jax.lax.map(one_tile, pixels.reshape(-1, tile)))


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


def _image_pixels(num: int, mcv: MCV | None = None, resolution=None) -> tuple[jax.Array, int]:
    """The pre-pass's slots, padded to whole tiles, and its tile: the pixels (one cut set each), or
    with MCV's blocks the block layout (a tile a multiple of B² slots; one cut set per B²)."""
    if mcv is None or mcv.block == 1:
        tile = min(RESOLVE_TILE, num)
        return jnp.minimum(jnp.arange(-(-num // tile) * tile, dtype=jnp.int32), num - 1), tile
    order = mcv.pixel_layout(resolution)
    g = mcv.tile_group
    tile = min(-(-RESOLVE_TILE // g) * g, order.size)
    pad = -(-order.size // tile) * tile - order.size
    return jnp.asarray(np.concatenate([order, np.full(pad, order[-1], np.int32)])), tile


def _per_pixel(a, mcv: MCV, resolution) -> np.ndarray:
    """A pre-pass output (one value per cut set) as one per pixel (W·H,)."""
    W, H = resolution
    a = np.asarray(a)
    if mcv.block == 1:
        return a[:W * H]
    order = mcv.pixel_layout(resolution)
    per_slot = np.repeat(a[:order.size // mcv.tile_group], mcv.tile_group, axis=0)
    return per_slot[inverse(order, W * H)]


def _area_maps(scene, mcv: MCV) -> dict[str, np.ndarray]:
    """`cluster_maps` with the area lights' clusters only in ``num_clusters``."""
    W, H = scene.resolution
    num = W * H
    if mcv.per_light(scene):
        return {"num_clusters": np.full((H, W), scene.num_lights, np.int32),
                "mean_cut_size": np.zeros((H, W), np.float32),
                "rep_hits": np.full((H, W), mcv.rep_points, np.int32)}
    pixels, tile = _image_pixels(num, mcv, scene.resolution)
    out = _counts(for_jit(scene), mcv.with_max_clusters(None), pixels, tile)
    names = ("num_clusters", "mean_cut_size", "rep_hits")
    return {k: _per_pixel(v, mcv, scene.resolution).reshape(H, W) for k, v in zip(names, out)}


def prepare_clusters(scene, mcv: MCV) -> tuple[int, ClusterCache | None]:
    """(`resolve_max_clusters`, the `ClusterCache` of the image at that many slots) from one
    pre-pass (light-tree regime); no cache where a pixel needs more than `CACHE_WIDTH` slots."""
    num = scene.resolution[0] * scene.resolution[1]
    unresolved = mcv.with_max_clusters(None)
    width = min(CACHE_WIDTH, unresolved.num_area_slots(scene))
    pixels, tile = _image_pixels(num, mcv, scene.resolution)
    sc = for_jit(scene)
    if mcv.block > 1:   # one cut set per block: no per-pixel cache (the render cuts B² times fewer sets)
        count, _, _ = _counts(sc, unresolved, pixels, tile)
        return int(np.max(_per_pixel(count, mcv, scene.resolution))), None
    count, size, _, nodes, hits = _counts(sc, unresolved, pixels, tile, width)
    cap = int(np.max(np.asarray(count)[:num]))
    if cap > width:
        return cap, None
    return cap, ClusterCache(nodes=nodes[:num, :cap], mean_cut_size=size[:num], hits=hits[:num],
                             threshold=jnp.asarray(mcv.threshold), tree=tree_fingerprint(sc.light_tree))


def sampled_max_clusters(scene, mcv: MCV, pixels: int = 8192, seed: int = 0) -> int:
    """The largest area-cluster count among `pixels` pixels of the image drawn at random (all of them
    if the image has fewer): a lower bound of `resolve_max_clusters`, at a small share of its cost
    on a large image (to refuse a render that cannot fit before the full pre-pass)."""
    W, H = scene.resolution
    if mcv.per_light(scene):
        return scene.num_lights
    if mcv.block > 1:   # the blocks' pre-pass is B² times cheaper than the pixels': all of it
        return prepare_clusters(scene, mcv)[0]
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
