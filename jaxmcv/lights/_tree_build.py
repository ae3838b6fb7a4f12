"""Host build of the light tree (Conty Estevez & Kulla 2018, "Importance sampling of many lights
with adaptive tree splitting"; paper §5.3.1: "light hierarchy construction").

The build is top-down and **level by level**: every node of one depth is split in the same NumPy
pass (segment reductions over the lights, which are kept contiguous per node), so the Python
overhead is per level, not per node. Splits minimise the SAOH cost

    cost = K_r · (φ_L · M_Ω(L) · area(L) + φ_R · M_Ω(R) · area(R)),   K_r = max extent / extent along the axis,

over 12 buckets of the centroids along each axis; a node whose centroids coincide, or whose best
cost is not positive (zero power, zero-area bounds), is split at the median (by count) instead.
Every leaf holds exactly one light; a tree of N lights has 2N − 1 nodes.

Orientation cones of nodes (and of buckets) are "mean-axis" cones: the axis is the normalised sum
of the members' axes and θ_o the largest (angle to that axis + member θ_o), clamped at π; θ_e is
the members' largest. This bounds every member's cone (triangle inequality) without an
order-dependent union. The two sides of a candidate split take the running union of their
buckets' cones (the smallest cone holding two cones, Conty Estevez & Kulla 2018 §4.1).
Two-sided flat emitters (triangles, disks), which the light table gives θ_o = π, are bounded by
θ_o = 0 with the two-sided flag (|cos θ_w| in the importance), as pbrt-v4 does; their axes are
first flipped into one common hemisphere so that mirrored normals merge into a tight cone.

Layout (docs/design.md §3): nodes in depth-first order, first child at index + 1; ``second_or_light``
holds the second child's index (interior) or the light's original index (leaf).

Build times up to 10^5 lights: benchmarks/light_tree.py (benchmarks/RESULTS.md, "Light selection").
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..model import DISK, TRIANGLE, Lights

NUM_BUCKETS = 12


class LightTree(eqx.Module):
    """Flattened light BVH, K = 2N − 1 nodes in depth-first order (first child at index + 1).

    Per node: bounds lo/hi and their bounding sphere (``centre`` (3, K), components first, and
    ``radius2``, the squared radius), orientation cone (w, and ``axis`` = wᵀ (3, K); theta_o,
    theta_e in radians, and cos_o, sin_o, cos_e, their cosines and sine, so that the per-sample
    kernels need no trigonometry: set at build; an edit of lo, hi, w, theta_o or theta_e must
    update them too), power phi, two_sided,
    the light range [begin, end) in tree order, ``second_or_light`` (second child's index for an
    interior node, the ORIGINAL light index for a leaf), parent (-1 at the root), depth, and
    right_turns (how many steps of the root-to-node path go to a second child); max_depth (static):
    the deepest node's depth.
    perm (N,): tree order -> original light index; inv_perm its inverse; leaf_of (N,): original
    light -> its leaf node.
    """

    lo: Float[Array, "K 3"]
    hi: Float[Array, "K 3"]
    w: Float[Array, "K 3"]
    centre: Float[Array, "3 K"]
    radius2: Float[Array, " K"]
    axis: Float[Array, "3 K"]
    theta_o: Float[Array, " K"]
    theta_e: Float[Array, " K"]
    cos_o: Float[Array, " K"]
    sin_o: Float[Array, " K"]
    cos_e: Float[Array, " K"]
    phi: Float[Array, " K"]
    two_sided: Bool[Array, " K"]
    begin: Int[Array, " K"]
    end: Int[Array, " K"]
    second_or_light: Int[Array, " K"]
    parent: Int[Array, " K"]
    depth: Int[Array, " K"]
    right_turns: Int[Array, " K"]
    perm: Int[Array, " N"]
    inv_perm: Int[Array, " N"]
    leaf_of: Int[Array, " N"]
    max_depth: int = eqx.field(static=True)   # the deepest leaf's depth: the descents' step count

    @property
    def num_nodes(self) -> int:
        return self.phi.shape[0]

    @property
    def num_lights(self) -> int:
        return self.perm.shape[0]

    @property
    def is_leaf(self) -> Bool[Array, " K"]:
        return self.end - self.begin == 1


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors (float64: about 1e-8 rad of error near 0, ample for bounds)."""
    return np.arccos(np.clip(np.einsum("...i,...i->...", a, b), -1.0, 1.0))


def _cone_axis(wsum: np.ndarray, count: np.ndarray):
    """Mean axis from a sum of unit axes; degenerate (|sum| tiny) -> +z and 'whole sphere'."""
    norm = np.linalg.norm(wsum, axis=-1)
    ok = norm > 1e-6 * np.maximum(count, 1)
    axis = np.where(ok[..., None], wsum / np.where(ok, norm, 1.0)[..., None], [0.0, 0.0, 1.0])
    return axis, ok


def _m_omega(theta_o: np.ndarray, theta_e: np.ndarray, two_sided: np.ndarray) -> np.ndarray:
    """Orientation measure M_Ω of a cone (Conty Estevez & Kulla 2018, Eq. 1); doubled (≤ 4π) when two-sided."""
    theta_w = np.minimum(theta_o + theta_e, np.pi)
    s, c = np.sin(theta_o), np.cos(theta_o)
    m = 2 * np.pi * (1 - c) + np.pi / 2 * (2 * theta_w * s - np.cos(theta_o - 2 * theta_w) - 2 * theta_o * s + c)
    return np.where(two_sided, np.minimum(2 * m, 4 * np.pi), m)


def _surface_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = np.maximum(hi - lo, 0.0)
    return 2 * (d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0])


def _reduce(ufunc, arr: np.ndarray, B: np.ndarray, E: np.ndarray) -> np.ndarray:
    """ufunc over each of the disjoint, sorted segments [B_i, E_i) of arr (along axis 0)."""
    ind = np.stack([B, E], axis=1).ravel()  # odd outputs are the gaps between segments
    if ind[-1] == arr.shape[0]:
        ind = ind[:-1]
    return ufunc.reduceat(arr, ind, axis=0)[::2]


def _light_inputs(lights: Lights):
    """Per-light build inputs (float64): bounds, centroid, axis, θ_o, θ_e, φ, two-sided."""
    lo = np.asarray(lights.lo, np.float64)
    hi = np.asarray(lights.hi, np.float64)
    w = _unit(np.asarray(lights.axis, np.float64))
    theta_o = np.clip(np.asarray(lights.theta_o, np.float64), 0.0, np.pi)
    theta_e = np.clip(np.asarray(lights.theta_e, np.float64), 0.0, np.pi)
    phi = np.maximum(np.nan_to_num(np.asarray(lights.power, np.float64)), 0.0)
    two = np.asarray(lights.two_sided, bool)
    kind = np.asarray(lights.kind)
    flat2 = two & ((kind == TRIANGLE) | (kind == DISK)) & (np.linalg.norm(w, axis=1) > 0)
    if flat2.any():
        # Flip the two-sided axes into the hemisphere of their principal direction.
        wf = w[flat2]
        ref = np.linalg.eigh(wf.T @ wf)[1][:, -1]
        w[flat2] = np.where((wf @ ref < 0)[:, None], -wf, wf)
        theta_o = np.where(flat2, 0.0, theta_o)
    w = np.where((np.linalg.norm(w, axis=1) > 0)[:, None], w, [0.0, 0.0, 1.0])
    theta_o = np.where(np.linalg.norm(np.asarray(lights.axis), axis=1) > 0, theta_o, np.pi)
    X = np.concatenate([lo, -hi, phi[:, None], w, theta_e[:, None], two[:, None], theta_o[:, None], 0.5 * (lo + hi)],
                       axis=1)
    return X


# Columns of the packed per-light matrix X: min-reduced (lo, -hi), sum-reduced (φ, w),
# max-reduced (θ_e, two-sided), θ_o, centroid.
MIN, SUM, MAX, TO, CEN = slice(0, 6), slice(6, 10), slice(10, 12), 12, slice(13, 16)
W = slice(7, 10)


def _node_bounds(B, E, X):
    """Bounds, mean-axis cone, power and flags of the segments [B, E) of the tree-ordered matrix X."""
    cnt = E - B
    mn, sm = _reduce(np.minimum, X[:, MIN], B, E), _reduce(np.add, X[:, SUM], B, E)
    mx = _reduce(np.maximum, X[:, MAX], B, E)
    axis, ok = _cone_axis(sm[:, 1:], cnt)
    idx = _ranges(B, E)
    spread = _angle(np.repeat(axis, cnt, axis=0), X[idx, W]) + X[idx, TO]
    t_o = np.maximum.reduceat(spread, np.concatenate([[0], np.cumsum(cnt)[:-1]]))
    t_o = np.where(ok, np.minimum(t_o, np.pi), np.pi)
    return mn[:, :3], -mn[:, 3:], axis, t_o, mx[:, 0], sm[:, 0], mx[:, 1] > 0


def _ranges(B: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Concatenation of arange(B_i, E_i), vectorised."""
    cnt = E - B
    starts = np.repeat(B - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
    return np.arange(cnt.sum()) + starts


def _cone_union(wa, ta, wb, tb):
    """Smallest cone around cone a that also holds cone b (θ < 0 marks an empty cone)."""
    swap = tb > ta
    w1, t1 = np.where(swap[..., None], wb, wa), np.where(swap, tb, ta)
    w2, t2 = np.where(swap[..., None], wa, wb), np.where(swap, ta, tb)
    cos_d = np.clip(np.einsum("...i,...i->...", w1, w2), -1.0, 1.0)
    td = np.arccos(cos_d)
    t = np.minimum(0.5 * (t1 + td + t2), np.pi)
    # Rotate w1 towards w2 by t - t1 in their common plane.
    sin_d = np.sqrt(1.0 - cos_d * cos_d)
    ok = sin_d > 1e-7
    u = (w2 - cos_d[..., None] * w1) / np.where(ok, sin_d, 1.0)[..., None]
    if not ok.all():  # (anti)parallel axes: any perpendicular will do
        e = np.where((np.abs(w1[..., :1]) < 0.9), [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        perp = _unit(e - np.einsum("...i,...i->...", e, w1)[..., None] * w1)
        u = np.where(ok[..., None], u, perp)
    tr = (t - t1)[..., None]
    w = np.cos(tr) * w1 + np.sin(tr) * u
    keep = (td + t2 <= t1) | (t2 < 0)  # b already inside a, or b empty
    return np.where(keep[..., None], w1, w), np.where(keep, t1, t)


def _cone_scan(axes: np.ndarray, thetas: np.ndarray) -> np.ndarray:
    """Running union of cones along axis 1: θ of the union of cones 0..j for every j (-1: empty)."""
    w, t = axes[:, 0], thetas[:, 0]
    out = np.empty_like(thetas)
    out[:, 0] = t
    for j in range(1, thetas.shape[1]):
        w, t = _cone_union(w, t, axes[:, j], thetas[:, j])
        out[:, j] = t
    return out


def _saoh_split(B, E, node_lo, node_hi, X, nb=NUM_BUCKETS, by_rank=False):
    """Best SAOH bucket split of each node [B, E) (all nodes and all 3 axes at once).

    nb buckets of the centroid extent per axis; ``by_rank``: nodes of exactly nb lights, one light
    per bucket in centroid order (every split a 12-bucket pass could make, and more).
    Returns (axis (k,), split bucket s (k,): bucket > s goes right, valid (k,), each light's bucket
    per axis (3, n) in the order of `_ranges(B, E)`, centroid extent (k, 3))."""
    k, cnt = len(B), E - B
    owner = np.repeat(np.arange(k), cnt)
    X = X[_ranges(B, E)]  # compact: node j holds rows first[j] .. first[j] + cnt[j] - 1
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    c = X[:, CEN]
    c_lo, c_hi = np.minimum.reduceat(c, first, axis=0), np.maximum.reduceat(c, first, axis=0)
    ext = c_hi - c_lo
    if by_rank:
        buckets = np.empty((3, len(X)), np.int64)
        local = np.tile(np.arange(nb), k)
        for a in range(3):
            srt = np.lexsort((c[:, a], owner))
            buckets[a, srt] = local
    else:
        t = (c - c_lo[owner]) / np.where(ext > 0, ext, 1.0)[owner]
        buckets = np.clip((t * nb).astype(np.int64), 0, nb - 1).T  # (3, n)
    # One key space for (axis, node, bucket): groups g = axis * k + node.
    key = ((np.arange(3)[:, None] * k + owner[None]) * nb + buckets).ravel()
    srt = np.argsort(key, kind="stable")
    rows = X[srt % len(X), :TO + 1]
    if by_rank:
        # One light per bucket: the bucket aggregates are the (sorted) light rows themselves.
        bmin, bsum, bmax = rows[:, MIN], rows[:, SUM], rows[:, MAX]
        bcnt = np.ones(len(rows), np.int64)
        baxis, bto = rows[:, W], rows[:, TO]
    else:
        ks = key[srt]
        starts = np.flatnonzero(np.concatenate([[True], ks[1:] != ks[:-1]]))
        ends = np.concatenate([starts[1:], [len(ks)]])
        keys = ks[starts]
        G = 3 * k * nb
        bmin = np.full((G, 6), np.inf)
        bmin[keys] = np.minimum.reduceat(rows[:, MIN], starts, axis=0)
        bsum = np.zeros((G, 4))
        bsum[keys] = np.add.reduceat(rows[:, SUM], starts, axis=0)
        bmax = np.zeros((G, 2))
        bmax[keys] = np.maximum.reduceat(rows[:, MAX], starts, axis=0)
        bcnt = np.zeros(G, np.int64)
        bcnt[keys] = ends - starts
        baxis, bok = _cone_axis(bsum[:, 1:], bcnt)
        bto = np.full(G, -1.0)  # -1: empty bucket
        bto[keys] = np.maximum.reduceat(_angle(baxis[ks], rows[:, W]) + rows[:, TO], starts)
        bto = np.where(bcnt > 0, np.where(bok, np.minimum(bto, np.pi), np.pi), -1.0)
    # Sides, stacked as (side, axis * k + node, bucket): left = buckets 0..s, right = s+1..nb-1.
    shp = (3 * k, nb)

    def sides(x, ufunc):
        x = x.reshape(shp + x.shape[1:])
        return np.stack([ufunc.accumulate(x, axis=1)[:, :-1], ufunc.accumulate(x[:, ::-1], axis=1)[:, ::-1][:, 1:]])

    s_lo, s_nhi = sides(bmin[:, :3], np.minimum), sides(bmin[:, 3:], np.minimum)
    s_sum, s_max, s_cnt = sides(bsum, np.add), sides(bmax, np.maximum), sides(bcnt, np.add)
    ax = baxis.reshape(shp + (3,))
    th = bto.reshape(shp)
    s_to = _cone_scan(np.concatenate([ax, ax[:, ::-1]]), np.concatenate([th, th[:, ::-1]]))
    s_to = np.stack([s_to[:3 * k, :-1], s_to[3 * k:, ::-1][:, 1:]])
    cost = (s_sum[..., 0] * _m_omega(np.maximum(s_to, 0.0), s_max[..., 0], s_max[..., 1] > 0)
            * _surface_area(s_lo, -s_nhi))
    cost = np.where(s_cnt > 0, cost, np.inf).sum(axis=0).reshape(3, k, nb - 1)
    diag = node_hi - node_lo
    kr = diag.max(axis=1)[None, :] / np.where(diag > 0, diag, 1.0).T  # (3, k)
    cost = np.where((ext.T > 0)[..., None], kr[..., None] * cost, np.inf)
    flat = cost.transpose(1, 0, 2).reshape(k, 3 * (nb - 1))
    j = np.argmin(flat, axis=1)
    best = flat[np.arange(k), j]
    valid = np.isfinite(best) & (best > 0)
    return j // (nb - 1), j % (nb - 1), valid, buckets, ext


def build_light_tree(lights: Lights) -> LightTree:
    """Build the light tree on the host (NumPy); see the module docstring for the method.

    A single light gives a single leaf. Raises ValueError for an empty light table.
    """
    X0 = _light_inputs(lights)
    N = X0.shape[0]
    if N == 0:
        raise ValueError("build_light_tree: the scene has no lights")
    K = 2 * N - 1
    out = dict(lo=np.zeros((K, 3)), hi=np.zeros((K, 3)), w=np.zeros((K, 3)), theta_o=np.zeros(K),
               theta_e=np.zeros(K), phi=np.zeros(K), two_sided=np.zeros(K, bool),
               begin=np.zeros(K, np.int64), end=np.zeros(K, np.int64), second_or_light=np.zeros(K, np.int64),
               parent=np.zeros(K, np.int64), depth=np.zeros(K, np.int64))
    order = np.arange(N)
    # Current level: begin, end, node index (depth-first), parent, depth.
    B, E = np.array([0]), np.array([N])
    I, P, D = np.array([0]), np.array([-1]), np.array([0])
    while len(B):
        X = X0[order]
        n_lo, n_hi, n_w, n_to, n_te, n_phi, n_two = _node_bounds(B, E, X)
        for name, val in zip(("lo", "hi", "w", "theta_o", "theta_e", "phi", "two_sided", "begin", "end",
                              "parent", "depth"), (n_lo, n_hi, n_w, n_to, n_te, n_phi, n_two, B, E, P, D)):
            out[name][I] = val
        leaf = (E - B) == 1
        out["second_or_light"][I[leaf]] = order[B[leaf]]
        inner = ~leaf
        B, E, I, D = B[inner], E[inner], I[inner], D[inner]
        n_lo, n_hi = n_lo[inner], n_hi[inner]
        if not len(B):
            break
        k, cnt = len(B), E - B
        idx = _ranges(B, E)
        owner = np.repeat(np.arange(k), cnt)
        right = (idx - B[owner]) >= 1  # two lights: one leaf each, no cost to compare
        valid = np.ones(k, bool)
        ext = np.zeros((k, 3))
        # Nodes of more than NUM_BUCKETS lights: 12 buckets; smaller ones (grouped by size m):
        # m rank buckets, i.e. every split between sorted centroids.
        classes = [(cnt > NUM_BUCKETS, NUM_BUCKETS, False)]
        classes += [(cnt == m, m, True) for m in range(3, NUM_BUCKETS + 1)]
        for mask, nb, by_rank in classes:
            if not mask.any():
                continue
            sel = np.flatnonzero(mask)
            axis, split, valid_b, buckets, ext_b = _saoh_split(B[sel], E[sel], n_lo[sel], n_hi[sel], X, nb=nb,
                                                             by_rank=by_rank)
            o_b = np.repeat(np.arange(len(sel)), cnt[sel])
            right[mask[owner]] = buckets[axis[o_b], np.arange(len(o_b))] > split[o_b]
            valid[sel], ext[sel] = valid_b, ext_b
        if not valid.all():
            # Median split (by count) along the widest centroid axis; ties keep the current order.
            m_axis = np.argmax(ext, axis=1)
            coord = X[idx, 13 + m_axis[owner]]
            srt = np.lexsort((np.arange(len(idx)), coord, owner))
            rank = np.empty(len(idx), np.int64)
            rank[srt] = np.arange(len(idx)) - np.repeat(np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)[srt]
            right = np.where(valid[owner], right, rank >= (cnt // 2)[owner])
        # Stable partition inside each node: left members first.
        perm_local = np.argsort(owner * 2 + right, kind="stable")
        order[idx] = order[idx][perm_local]
        n_left = cnt - np.bincount(owner, weights=right, minlength=k).astype(np.int64)
        out["second_or_light"][I] = I + 2 * n_left  # the left subtree holds 2 n_left - 1 nodes
        B, E, I, P, D = (np.concatenate([B, B + n_left]), np.concatenate([B + n_left, E]),
                         np.concatenate([I + 1, I + 2 * n_left]), np.concatenate([I, I]),
                         np.concatenate([D + 1, D + 1]))
        srt = np.argsort(B, kind="stable")
        B, E, I, P, D = B[srt], E[srt], I[srt], P[srt], D[srt]
    inv = np.empty(N, np.int64)
    inv[order] = np.arange(N)
    leaf_nodes = np.flatnonzero(out["end"] - out["begin"] == 1)
    leaf_of = np.empty(N, np.int64)
    leaf_of[out["second_or_light"][leaf_nodes]] = leaf_nodes
    right_turns = np.zeros(K, np.int64)
    second = np.arange(K) != out["parent"] + 1     # not at parent + 1: a second child (root: parent -1)
    for d in range(1, int(out["depth"].max()) + 1):  # parents first, one level at a time
        at = np.flatnonzero(out["depth"] == d)
        right_turns[at] = right_turns[out["parent"][at]] + second[at]
    f = jnp.asarray(lights.lo).dtype
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    return LightTree(
        lo=jnp.asarray(out["lo"], f), hi=jnp.asarray(out["hi"], f), w=jnp.asarray(out["w"], f),
        centre=jnp.asarray(0.5 * (out["lo"] + out["hi"]).T, f),
        radius2=jnp.asarray(0.25 * np.sum((out["hi"] - out["lo"]) ** 2, axis=1), f),
        axis=jnp.asarray(out["w"].T, f),
        theta_o=jnp.asarray(out["theta_o"], f), theta_e=jnp.asarray(out["theta_e"], f),
        cos_o=jnp.asarray(np.cos(out["theta_o"]), f), sin_o=jnp.asarray(np.sin(out["theta_o"]), f),
        cos_e=jnp.asarray(np.cos(out["theta_e"]), f),
        phi=jnp.asarray(out["phi"], f), two_sided=jnp.asarray(out["two_sided"]),
        begin=i32(out["begin"]), end=i32(out["end"]), second_or_light=i32(out["second_or_light"]),
        parent=i32(out["parent"]), depth=i32(out["depth"]),
        right_turns=i32(right_turns), perm=i32(order), inv_perm=i32(inv),
        leaf_of=i32(leaf_of), max_depth=int(out["depth"].max()))
