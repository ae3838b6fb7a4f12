"""Host BVH build (NumPy): binned SAH, collapsed to a 4-wide BVH, flattened for the JAX traversal.

Layout (chosen for XLA:CPU, see ``_traverse.py``): ``W = 4`` children per node stored as
structure-of-arrays boxes (one 96-byte tile per node), leaves of at most ``L = 4`` triangles
referenced from their parent's child slot, each leaf one 144-byte tile of coordinate-major
vertex rows (the 4 lanes of the vectorised leaf test). Four and four keep the per-iteration
memory traffic of the
traversal loop under XLA's 1 KiB "small while loop" limit, which is what lets XLA compile the
whole traversal into one native loop (3-8x faster than the thunk-per-op runtime).
"""

from __future__ import annotations


import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

W = 4  # children per node
L = 4  # triangles per leaf (at most)
NBINS = 16  # SAH bins per axis
EMPTY = -1  # child code of an unused slot (its box is inverted, so it is never entered)
NO_PRIM = 2 ** 31 - 1


class BVH(eqx.Module):
    """Flat 4-wide BVH over T triangles (``build_bvh``); every array is a leaf, sizes are static.

    boxes (Nw, 6, 4): per node, rows lo_x, lo_y, lo_z, hi_x, hi_y, hi_z of its 4 child boxes.
    child (Nw, 4): child code: >= 0 an inner node index; < 0 a leaf ``-(tile * 16 + count) - 1``
        whose triangles are lanes ``0 .. count`` of ``tri[tile]``; an unused slot has an inverted box.
    tri (NL, 9, 4): one tile per leaf, rows (x0, y0, z0, x1, y1, z1, x2, y2, z2), unused lanes NaN
        (a NaN triangle never hits). prim (NL, 4): original triangle id per lane.
    root: child code of the root (a leaf when T <= 4). scale: the largest |vertex coordinate|
    (for the traversal's box margin, see `_shapes.BOX_MARGIN`). stack: traversal stack size, an
    upper bound on the entries a ray can have pending ((W - 1) per level + W).
    """

    boxes: Float[Array, "Nw 6 4"]
    child: Int[Array, "Nw 4"]
    tri: Float[Array, "NL 9 4"]
    prim: Int[Array, "NL 4"]
    root: Int[Array, ""]
    scale: Float[Array, ""]
    stack: int = eqx.field(static=True)
    num_triangles: int = eqx.field(static=True)


def build_bvh(vertices) -> BVH:
    """Binned-SAH BVH (16 bins per axis) over float32 triangles ``vertices`` (T, 3, 3).

    Works for T = 0 and 1, degenerate (zero-area) triangles and coincident centroids (object-median
    fallback). Build time (single-threaded NumPy, CPU time on the 2-core dev box): 0.5 s for an
    82k-triangle icosphere, 11 s for 1.3M triangles and 12 s for a 1M-triangle random soup
    (26-28 s wall clock while the box was shared).
    """
    v = np.asarray(vertices, np.float32)
    if v.ndim != 3 or v.shape[1:] != (3, 3):
        raise ValueError(f"build_bvh: vertices must have shape (T, 3, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("build_bvh: vertices must be finite")
    T = v.shape[0]
    if T == 0:
        tri = np.full((1, 9, L), np.nan, np.float32)
        prim = np.full((1, L), NO_PRIM, np.int32)
        boxes = np.zeros((1, 6, W), np.float32)
        boxes[:, :3], boxes[:, 3:] = np.inf, -np.inf
        return BVH(jnp.asarray(boxes), jnp.full((1, W), EMPTY, jnp.int32), jnp.asarray(tri),
                   jnp.asarray(prim), root=jnp.int32(EMPTY), scale=jnp.float32(0), stack=W + 1,
                   num_triangles=0)
    nlo, nhi, left, right, start, count, perm = _binary_sah(v.min(1), v.max(1), L, NBINS)
    leaf = np.flatnonzero(left < 0)
    leaf = leaf[np.argsort(start[leaf])]  # tiles in build order: spatially coherent
    tile = np.full(left.size, -1)
    tile[leaf] = np.arange(leaf.size)
    lane = np.arange(T) - np.repeat(start[leaf], count[leaf])
    tl = np.repeat(np.arange(leaf.size), count[leaf])
    tri = np.full((leaf.size, L, 9), np.nan, np.float32)
    prim = np.full((leaf.size, L), NO_PRIM, np.int32)
    tri[tl, lane] = v[perm].reshape(T, 9)
    prim[tl, lane] = perm
    tri = np.ascontiguousarray(tri.transpose(0, 2, 1))
    boxes, child, root, depth = _collapse(nlo, nhi, left, right, tile, count)
    return BVH(jnp.asarray(boxes), jnp.asarray(child), jnp.asarray(tri), jnp.asarray(prim),
               root=jnp.int32(root), scale=jnp.float32(np.abs(v).max()), stack=(W - 1) * depth + W + 1,
               num_triangles=T)


def _collapse(nlo, nhi, left, right, tile, count):
    """4-wide nodes from the binary tree: each node absorbs its largest-area inner children.

    Returns ``(boxes (Nw,6,4) f32, child (Nw,4) i32, root code, depth in wide levels)``.
    """
    N = left.size
    inner = left >= 0
    code = -(tile * 16 + count) - 1  # leaf codes (valid where ~inner)
    if not inner[0]:
        boxes = np.zeros((1, 6, W), np.float32)
        boxes[:, :3], boxes[:, 3:] = np.inf, -np.inf
        return boxes, np.full((1, W), EMPTY, np.int32), code[0], 0
    area = _half_area(nlo, nhi)
    ii = np.flatnonzero(inner)
    ch = np.full((ii.size, W), -1, np.int64)
    ch[:, 0], ch[:, 1] = left[ii], right[ii]
    rows = np.arange(ii.size)
    for k in range(2, W):  # expand the largest-area inner child, W - 2 times
        cz = np.maximum(ch, 0)
        a = np.where((ch >= 0) & inner[cz], area[cz], -1.0)
        j = np.argmax(a, axis=1)
        r = rows[a[rows, j] >= 0]
        c = ch[r, j[r]]
        ch[r, j[r]], ch[r, k] = left[c], right[c]
    slot = np.full(N, -1)
    slot[ii] = rows
    levels, frontier = [], np.array([0])
    while frontier.size:  # wide nodes, breadth first from the root
        levels.append(frontier)
        kids = ch[slot[frontier]].reshape(-1)
        frontier = kids[(kids >= 0) & inner[np.maximum(kids, 0)]]
    order = np.concatenate(levels)
    wid = np.full(N, -1)
    wid[order] = np.arange(order.size)
    C = ch[slot[order]]
    used = C >= 0
    Cz = np.maximum(C, 0)
    boxes = np.empty((order.size, 6, W), np.float32)  # exact: boxes of float32 triangles
    boxes[:, :3] = np.where(used[..., None], nlo[Cz], np.inf).transpose(0, 2, 1)
    boxes[:, 3:] = np.where(used[..., None], nhi[Cz], -np.inf).transpose(0, 2, 1)
    child = np.where(used, np.where(inner[Cz], wid[Cz], code[Cz]), EMPTY).astype(np.int32)
    return boxes, child, 0, len(levels)


def _binary_sah(lo: np.ndarray, hi: np.ndarray, max_leaf: int = 4, nbins: int = 16):
    """Binary BVH over boxes ``lo, hi`` (T, 3) by binned SAH, built level by level.

    All nodes of one level are split at once with segment-wise NumPy reductions, so the work per
    level is a few O(T) passes. A node of at most ``max_leaf`` primitives is a leaf (the traversal
    tests a leaf's slots as one vector, so smaller leaves would only add node visits). Nodes whose
    centroids coincide fall back to an object-median split. Returns node arrays in creation
    (breadth-first) order: ``(node_lo (N,3), node_hi (N,3), left (N,), right (N,), start (N,),
    count (N,), perm (T,))``; ``left = right = -1`` marks a leaf holding ``perm[start:start+count]``.
    """
    T = lo.shape[0]
    lo = np.asarray(lo, np.float32)  # exact: boxes of float32 triangles are float32
    hi = np.asarray(hi, np.float32)
    cen = 0.5 * (lo + hi)
    perm = np.arange(T, dtype=np.int64)
    out = {k: [] for k in ("id", "lo", "hi", "left", "right", "start", "count")}
    fr_id, fr_start, fr_count = np.zeros(1, np.int64), np.zeros(1, np.int64), np.array([T])
    next_id = 1
    while fr_id.size:
        K = fr_id.size
        offs = np.concatenate([[0], np.cumsum(fr_count)[:-1]])
        seg = np.repeat(np.arange(K), fr_count)
        rank = np.arange(seg.size) - offs[seg]
        tri = perm[fr_start[seg] + rank]
        blo = np.minimum.reduceat(lo[tri], offs, axis=0)
        bhi = np.maximum.reduceat(hi[tri], offs, axis=0)
        n = fr_count
        leaf = n <= max_leaf
        sp = np.flatnonzero(~leaf)
        lid = next_id + 2 * np.arange(sp.size)
        l_arr, r_arr = np.full(K, -1, np.int64), np.full(K, -1, np.int64)
        l_arr[sp], r_arr[sp] = lid, lid + 1
        next_id += 2 * sp.size
        for k, v in zip(out, (fr_id, blo, bhi, l_arr, r_arr, fr_start, np.where(leaf, n, 0))):
            out[k].append(v)
        if sp.size == 0:
            break
        # --- only the segments that split go on
        m = ~leaf[seg]
        seg_s = np.cumsum(~leaf) - 1  # new segment index of each splitting old segment
        tri, seg, rank = tri[m], seg_s[seg[m]], rank[m]
        n, start = n[sp], fr_start[sp]
        offs = np.concatenate([[0], np.cumsum(n)[:-1]])
        # bins: nbins for large segments, fewer for small ones (the (segment, bin) arrays would
        # otherwise dominate the deep levels, where most segments hold a few triangles)
        go_left = np.empty(seg.size, bool)
        seg_bins = np.where(n > 64, nbins, np.where(n > 16, min(nbins, 8), min(nbins, 4)))
        for nb in np.unique(seg_bins):
            g = seg_bins == nb
            gm = g[seg]
            gn = n[g]
            go_left[gm] = _split_sides(lo[tri[gm]], hi[tri[gm]], cen[tri[gm]], (np.cumsum(g) - 1)[seg[gm]],
                                       np.concatenate([[0], np.cumsum(gn)[:-1]]), gn, int(nb))
        # stable in-place partition of every segment
        cl = np.cumsum(go_left) - go_left
        lrank = cl - cl[offs][seg]
        nleft = np.add.reduceat(go_left.astype(np.int64), offs)
        perm[start[seg] + np.where(go_left, lrank, nleft[seg] + rank - lrank)] = tri
        fr_id = np.stack([lid, lid + 1], 1).reshape(-1)
        fr_start = np.stack([start, start + nleft], 1).reshape(-1)
        fr_count = np.stack([nleft, n - nleft], 1).reshape(-1)
    order = np.argsort(np.concatenate(out.pop("id")))
    res = [np.concatenate(out[k])[order] for k in ("lo", "hi", "left", "right", "start", "count")]
    return (*res, perm)


def _split_sides(lo, hi, c, seg, offs, n, nbins):
    """Side (True: left) of every primitive under each segment's best binned-SAH split.

    Segments whose centroids all coincide (or whose bins all land on one side) split at the
    object median instead: their first ``n // 2`` primitives go left.
    """
    K = n.size
    cmin = np.minimum.reduceat(c, offs, axis=0)
    cmax = np.maximum.reduceat(c, offs, axis=0)
    ext = cmax - cmin
    has_ext = ext > (np.abs(cmax).max(axis=1, keepdims=True) * 1e-6 + 1e-30)
    scale = np.where(has_ext, nbins / np.where(has_ext, ext, 1), 0).astype(c.dtype)
    b = np.clip(((c - cmin[seg]) * scale[seg]).astype(np.int64), 0, nbins - 1)  # (M, 3)
    best = np.full(K, np.inf)
    best_axis = np.zeros(K, np.int64)
    best_bin = np.zeros(K, np.int64)
    rows = np.arange(K)
    for a in range(3):
        key = seg * nbins + b[:, a]
        cnt = np.bincount(key, minlength=K * nbins).reshape(K, nbins)
        bl = np.empty((K, nbins, 3), lo.dtype)
        bh = np.empty((K, nbins, 3), lo.dtype)
        for j in range(3):
            x = np.full(K * nbins, np.inf, lo.dtype)
            np.minimum.at(x, key, lo[:, j])
            bl[:, :, j] = x.reshape(K, nbins)
            x = np.full(K * nbins, -np.inf, lo.dtype)
            np.maximum.at(x, key, hi[:, j])
            bh[:, :, j] = x.reshape(K, nbins)
        al = _half_area(np.minimum.accumulate(bl, 1), np.maximum.accumulate(bh, 1))[:, :-1]
        ar = _half_area(np.minimum.accumulate(bl[:, ::-1], 1),
                        np.maximum.accumulate(bh[:, ::-1], 1))[:, ::-1][:, 1:]
        nl = np.cumsum(cnt, axis=1)[:, :-1]
        nr = n[:, None] - nl
        cost = np.where((nl > 0) & (nr > 0) & has_ext[:, a:a + 1], al * nl + ar * nr, np.inf)
        j = np.argmin(cost, axis=1)
        better = cost[rows, j] < best
        best = np.where(better, cost[rows, j], best)
        best_axis = np.where(better, a, best_axis)
        best_bin = np.where(better, j, best_bin)
    rank = np.arange(seg.size) - offs[seg]
    side = b[np.arange(seg.size), best_axis[seg]] <= best_bin[seg]
    return np.where(np.isfinite(best)[seg], side, rank < n[seg] // 2)


def _half_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = np.maximum(hi - lo, 0.0)
    d = np.where(np.isfinite(d), d, 0.0)
    return d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0]
