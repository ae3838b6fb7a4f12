"""Per-pixel light clusters for MCV (paper §5.3.2; docs/design.md §2): representative points, the merge of
their light cuts into a partition of the lights, the cap on the cluster count, and the weights V_i.

Every kernel here is for ONE pixel (vmap it outside), with fixed shapes:

- Representative points (`rep_offsets`): M = k² sub-pixel centres ((i + ½)/k, (j + ½)/k), each a
  primary hit with its own `light_cut` (computed by the caller, in one wavefront for all pixels).
- Merge (`open_nodes`, `frontier`): the clusters are the cuts' **common refinement** in the tree.
  Let O be the set of strict ancestors of every chosen cut node ("open" nodes). O contains the root
  (unless it is empty) and is closed under `parent`, so it is a rooted subtree, and its frontier,
  the children of open nodes that are not open themselves, is a partition of all lights with
  |O| + 1 members; O = ∅ gives the root alone. Each light lies in the deepest chosen node that holds
  it, so a rep point that picked a node and another that picked its descendant do not count the
  descendant's lights twice (plain de-duplication by node id would). A cut of size s has exactly
  s − 1 open nodes (it was made by s − 1 splits), so |O| ≤ min(M (max_cut − 1), N − 1) =
  `max_open(...)`, and there are at most that + 1 clusters (`max_clusters_bound`). Those s − 1
  open nodes are exactly the nodes the cut split (`Cut.opened`), so MCV forms O as their union
  (`partition_from_opened`: one sort) rather than walking every cut node up the tree (`open_nodes`,
  kept for cuts of any origin and as the tests' oracle).
- Cap (`merge_clusters`): with more than `max_clusters` clusters, repeatedly close the open node
  whose two children are both clusters and whose combined weight (the children's V, Eqs. 25–26,
  before the floor) is smallest: it becomes one cluster. Lights are never dropped.
- Weights (`cluster_weights`, Eqs. 25–26): w_{i,m} = node_importance(cluster i at rep point m)
  ** importance_power, v_{i,m} = w_{i,m} / Σ_j w_{j,m}, V_i = mean of v_{i,m} over the rep points
  with a hit and a positive total; then the floor V ← (1 − floor) V + floor / C (C the pixel's
  cluster count), so that every cluster, including one whose importance is 0 at every rep point but
  which still lights part of the pixel footprint, keeps a share ≥ floor / C (floor = 0 keeps the
  paper's weights, which are biased wherever such a cluster exists). If no rep point has a hit or
  a positive importance, V is uniform.

Node ids are padded with -1 in every output; internally the sentinel is K = tree.num_nodes (it
sorts last).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..lights._importance import node_importance
from ..lights._tree import pmf as tree_pmf
from ..lights._tree_build import LightTree

__all__ = ["Clusters", "rep_offsets", "max_open", "max_clusters_bound", "open_nodes", "frontier", "pixel_clusters",
           "partition", "partition_from_opened", "merge_clusters", "cluster_weights", "covers_once",
           "cluster_of", "mixture_pmf"]


class Clusters(NamedTuple):
    """One pixel's clusters: ``nodes`` (C,) tree nodes in tree order (padded -1), ``count`` (),
    ``V`` (C,) weights after the floor (0 in the padding, Σ = 1), ``merged`` () whether the cap
    `max_clusters` had to merge, ``initial_count`` () the count before the cap."""

    nodes: Int[Array, " C"]
    count: Int[Array, ""]
    V: Float[Array, " C"]
    merged: Bool[Array, ""]
    initial_count: Int[Array, ""]


def rep_offsets(M: int) -> np.ndarray:
    """The M = k² sub-pixel centres ((i + ½)/k, (j + ½)/k), shape (M, 2), row-major in j."""
    k = math.isqrt(M) if isinstance(M, int) and M >= 1 else -1
    if k < 1 or k * k != M:
        raise ValueError(f"rep_points={M!r}; expected a perfect square >= 1 (a sqrt(M) x sqrt(M) grid)")
    g = (np.arange(k) + 0.5) / k
    x, y = np.meshgrid(g, g, indexing="xy")
    return np.stack([x.ravel(), y.ravel()], axis=-1)


def max_open(num_lights: int, rep_points: int, max_cut: int) -> int:
    """Static bound on a pixel's open nodes: min(M (max_cut − 1), N − 1), at least 1 (buffer size)."""
    return max(1, min(rep_points * (max_cut - 1), num_lights - 1))


def max_clusters_bound(num_lights: int, rep_points: int, max_cut: int) -> int:
    """Worst-case clusters per pixel: min(M (max_cut − 1) + 1, N)."""
    return min(rep_points * (max_cut - 1) + 1, num_lights)


def _dedupe(x: Int[Array, " L"], size: int, fill: int) -> Int[Array, " size"]:
    """Sorted distinct values of x (which may contain ``fill``, the largest value), padded with
    ``fill`` to ``size``: one sort, then the first of each run moved to its rank (a scatter, where
    a second sort would cost as much again on the CPU).

    The caller guarantees at most ``size`` distinct values below ``fill``.
    """
    s = jnp.sort(x)
    first = jnp.concatenate([jnp.ones((1,), bool), s[1:] != s[:-1]]) & (s != fill)
    rank = jnp.where(first, jnp.cumsum(first) - 1, size)
    return jnp.full((size,), fill, s.dtype).at[rank].set(s, mode="drop")


def open_nodes(tree: LightTree, cut_nodes: Int[Array, " L"], size: int) -> Int[Array, " size"]:
    """The strict ancestors of every node in ``cut_nodes`` (-1 = none), sorted, padded with K.

    Walks all L parent chains in lockstep (a while_loop over the depth), merging each level into
    a sorted buffer of ``size`` (≥ the number of open nodes, e.g. `max_open`).
    """
    K = tree.num_nodes
    c = jnp.asarray(cut_nodes, jnp.int32)
    a = jnp.where(c >= 0, tree.parent[jnp.maximum(c, 0)], -1)

    def more(state):
        return jnp.any(state[0] >= 0)

    def step(state):
        a, buf = state
        buf = _dedupe(jnp.concatenate([buf, jnp.where(a >= 0, a, K)]), size, K)
        return jnp.where(a >= 0, tree.parent[jnp.maximum(a, 0)], -1), buf

    _, buf = jax.lax.while_loop(more, step, (a, jnp.full((size,), K, jnp.int32)))
    return buf


def frontier(tree: LightTree, open_sorted: Int[Array, " O"], size: int) -> tuple[Int[Array, " size"], Int[Array, ""]]:
    """The children of open nodes that are not open (the root if none is open), in tree order:
    (nodes padded -1, count). ``open_sorted`` is sorted and padded with K; ``size`` ≥ |O| + 1.

    No sort: the open nodes and the frontier are the interior nodes and the leaves of a full binary
    tree, and in depth-first order the nodes before a leaf f are its depth(f) ancestors and whole
    subtrees left of its path, one per step of that path to a second child (each with one leaf
    more than interior nodes). So f's rank among the leaves is #(open nodes < f) − depth(f) +
    right_turns(f), all from the light tree but the count, a binary search in ``open_sorted``.
    """
    K, O = tree.num_nodes, open_sorted.shape[0]
    live = open_sorted < K
    o = jnp.minimum(open_sorted, K - 1)
    live2 = jnp.concatenate([live, live])
    kids = jnp.where(live2, jnp.concatenate([o + 1, tree.second_or_light[o]]), 0)
    # #(open nodes < kid): j + 1 for the first child of open_sorted[j] (nothing lies between a node
    # and node + 1), a binary search for the second.
    j = jnp.arange(O, dtype=jnp.int32)
    before = jnp.concatenate([j + 1, jnp.searchsorted(open_sorted, kids[O:]).astype(jnp.int32)])
    is_open = open_sorted[jnp.minimum(before, O - 1)] == kids
    rank = before - tree.depth[kids] + tree.right_turns[kids]
    rank = jnp.where(live2 & ~is_open, rank, size)
    n_open = jnp.sum(live).astype(jnp.int32)
    nodes = jnp.full((size,), -1, jnp.int32).at[rank].set(kids.astype(jnp.int32), mode="drop")
    root_only = n_open == 0
    return jnp.where(root_only, jnp.full((size,), -1, jnp.int32).at[0].set(0), nodes), n_open + 1


def partition(tree: LightTree, cut_nodes: Int[Array, "M C"], hit: Bool[Array, " M"],
              open_size: int, size: int) -> tuple[Int[Array, " O"], Int[Array, " size"], Int[Array, ""]]:
    """Common refinement of the cuts of the rep points with a hit: (open nodes, clusters, count)."""
    c = jnp.where(hit[:, None], cut_nodes, -1).reshape(-1)
    O = open_nodes(tree, c, open_size)
    nodes, count = frontier(tree, O, size)
    return O, nodes, count


def partition_from_opened(tree: LightTree, opened: Int[Array, "M L"], hit: Bool[Array, " M"],
                          open_size: int, size: int) -> tuple[Int[Array, " O"], Int[Array, " size"], Int[Array, ""]]:
    """`partition` from the cuts' split nodes (`Cut.opened`, padded -1) instead of their nodes.

    A cut's split nodes are exactly the strict ancestors of its nodes, so the open set O is their
    union over the rep points with a hit: one sorted de-duplication, no walk up the tree (the walk
    in `open_nodes` dominated the cost of the whole MCV cluster pass). Same result as `partition`
    on the same cuts (tests/test_clusters.py)."""
    K = tree.num_nodes
    o = jnp.where(hit[:, None] & (opened >= 0), opened, K).reshape(-1)
    O = _dedupe(o.astype(jnp.int32), open_size, K)
    nodes, count = frontier(tree, O, size)
    return O, nodes, count


def _weights(tree, nodes, p, n, hit, power):
    """Eqs. 25–26 before the floor: (V (C,), uniform (C,)) from the rep points' normalised
    importances; uniform over the valid nodes where no rep point carries information."""
    valid = nodes >= 0
    w = jax.vmap(lambda pm, nm: jax.vmap(lambda k: node_importance(tree, k, pm, nm))(jnp.maximum(nodes, 0)))(p, n)
    ok = valid[None, :] & (w > 0) & jnp.isfinite(w)                        # (M, C)
    logw = jnp.log(jnp.where(ok, w, 1.0)) * power                          # w ** power, in logs
    top = jnp.max(jnp.where(ok, logw, -jnp.inf), axis=1, keepdims=True)
    top = jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))
    e = jnp.where(ok, jnp.exp(jnp.where(ok, logw - top, 0.0)), 0.0)
    tot = jnp.sum(e, axis=1, keepdims=True)
    row = hit & (tot[:, 0] > 0)
    v = jnp.where(row[:, None], e / jnp.where(tot > 0, tot, 1.0), 0.0)   # Eq. 25
    nrow = jnp.sum(row)
    uniform = valid / jnp.maximum(jnp.sum(valid), 1).astype(v.dtype)
    V = jnp.where(nrow > 0, jnp.sum(v, axis=0) / jnp.maximum(nrow, 1).astype(v.dtype), uniform)  # Eq. 26
    return jnp.where(valid, V, 0.0), uniform


def cluster_weights(tree: LightTree, nodes: Int[Array, " C"], p: Float[Array, "M 3"], n: Float[Array, "M 3"],
                    hit: Bool[Array, " M"], power=1.0, floor=0.0) -> Float[Array, " C"]:
    """V_i (Eqs. 25–26, module doc) for clusters ``nodes`` (padded -1) at the M rep points, floored.

    ``power`` (importance exponent) and ``floor`` may be traced; V is differentiable in both.
    """
    V, uniform = _weights(tree, nodes, p, n, hit, power)
    return (1.0 - floor) * V + floor * uniform


def merge_clusters(tree: LightTree, open_sorted: Int[Array, " O"], weight_of, max_clusters: int
                   ) -> tuple[Int[Array, " max_clusters"], Int[Array, ""]]:
    """Close open nodes (module doc) until at most ``max_clusters`` clusters remain.

    ``weight_of(nodes (L,)) -> (L,)`` gives the weight of an initial (uncapped) cluster; a closed
    node's weight is the sum of its children's. Returns (clusters padded -1, count).
    """
    K = tree.num_nodes
    O = open_sorted
    live = O < K
    o = jnp.minimum(O, K - 1)
    a, b = o + 1, tree.second_or_light[o]

    def slot(x):
        i = jnp.clip(jnp.searchsorted(O, x), 0, O.shape[0] - 1)
        return jnp.where(live & (O[i] == x), i, -1)

    sa, sb = slot(a), slot(b)
    wa0 = jax.lax.stop_gradient(weight_of(a))
    wb0 = jax.lax.stop_gradient(weight_of(b))

    def more(state):
        alive, _ = state
        return jnp.sum(alive) + 1 > max_clusters

    def step(state):
        alive, mw = state
        a_cl = (sa < 0) | ~alive[jnp.maximum(sa, 0)]
        b_cl = (sb < 0) | ~alive[jnp.maximum(sb, 0)]
        wa = jnp.where(sa < 0, wa0, mw[jnp.maximum(sa, 0)])
        wb = jnp.where(sb < 0, wb0, mw[jnp.maximum(sb, 0)])
        cost = jnp.where(alive & a_cl & b_cl, wa + wb, jnp.inf)
        k = jnp.argmin(cost)
        return alive.at[k].set(False), mw.at[k].set(wa[k] + wb[k])

    alive, _ = jax.lax.while_loop(more, step, (live, jnp.zeros(O.shape, wa0.dtype)))
    O2 = jnp.sort(jnp.where(alive, O, K))
    return frontier(tree, O2, max_clusters)


def covers_once(tree: LightTree, nodes: Int[Array, " C"]) -> Bool[Array, ""]:
    """Whether the nodes (padded -1) cover every light exactly once (via their begin/end ranges)."""
    N = tree.num_lights
    valid = nodes >= 0
    k = jnp.maximum(nodes, 0)
    pos = jnp.arange(N)
    inside = valid[:, None] & (tree.begin[k][:, None] <= pos) & (pos < tree.end[k][:, None])
    return jnp.all(jnp.sum(inside, axis=0) == 1)


def cluster_of(tree: LightTree, nodes: Int[Array, " C"], light: Int[Array, ""]) -> Int[Array, ""]:
    """The slot of the cluster (``nodes``: a partition, padded -1) that holds ``light`` (an
    ORIGINAL light index), by its position in tree order; -1 if no slot does."""
    pos = tree.inv_perm[light]
    k = jnp.maximum(nodes, 0)
    inside = (nodes >= 0) & (tree.begin[k] <= pos) & (pos < tree.end[k])
    i = jnp.argmax(inside).astype(jnp.int32)
    return jnp.where(inside[i], i, -1)


def mixture_pmf(tree: LightTree, nodes: Int[Array, " C"], V: Float[Array, " C"], p: Float[Array, "3"],
                n: Float[Array, "3"], light: Int[Array, ""]) -> Float[Array, ""]:
    """P(light) when a cluster is chosen with probabilities V and the tree is descended inside it
    at (p, n): V_c p(light | c) for the one cluster c that holds the light (0 if none). Summed over
    all lights it is Σ V = 1 (tests/test_clusters.py)."""
    k = cluster_of(tree, nodes, light)
    kc = jnp.maximum(k, 0)
    return jnp.where(k >= 0, V[kc] * tree_pmf(tree, p, n, light, jnp.maximum(nodes[kc], 0)), 0.0)


def pixel_clusters(tree: LightTree, cut_nodes: Int[Array, "P M L"], hit: Bool[Array, "P M"],
                   p: Float[Array, "P M 3"], n: Float[Array, "P M 3"], max_clusters: int | None,
                   power=1.0, floor=0.0, opened: Int[Array, "P M O"] | None = None) -> Clusters:
    """The clusters of a batch of P pixels from their rep points' cuts (``cut_nodes`` padded -1).

    ``opened``: the cuts' split nodes (`Cut.opened`), if known: the same clusters, much faster
    (`partition_from_opened`).

    Static shapes: M and L from the inputs; the output has C = min(max_clusters, bound) slots
    (bound = `max_clusters_bound`; None: the bound). The per-pixel kernels are vmapped; the merge
    (and the weights of the uncapped clusters it needs) runs only if some pixel of the batch
    exceeds C (a `lax.cond` on the whole batch, so a resolved cap costs nothing).
    """
    P, M, L = cut_nodes.shape
    N, K = tree.num_lights, tree.num_nodes
    open_size = max_open(N, M, L)
    bound = max_clusters_bound(N, M, L)
    C = bound if max_clusters is None else min(int(max_clusters), bound)
    if opened is None:
        O, nodes0, count0 = jax.vmap(lambda c, h: partition(tree, c, h, open_size, bound))(cut_nodes, hit)
    else:
        O, nodes0, count0 = jax.vmap(lambda o, h: partition_from_opened(tree, o, h, open_size, bound))(opened, hit)
    if C >= bound:
        nodes, count = nodes0, count0
    else:
        def merged(_):
            V0 = jax.vmap(lambda nd, pp, nn, h: _weights(tree, nd, pp, nn, h, power)[0])(nodes0, p, n, hit)

            def one(O_, nd, v):
                key = jnp.where(nd >= 0, nd, K)       # sorted, sentinel last

                def weight_of(x):
                    i = jnp.clip(jnp.searchsorted(key, x), 0, key.shape[0] - 1)
                    return jnp.where(key[i] == x, v[i], 0.0)

                return merge_clusters(tree, O_, weight_of, C)

            return jax.vmap(one)(O, nodes0, V0)

        def unmerged(_):
            return nodes0[:, :C], count0

        nodes, count = jax.lax.cond(jnp.any(count0 > C), merged, unmerged, None)
    V = jax.vmap(lambda nd, pp, nn, h: cluster_weights(tree, nd, pp, nn, h, power, floor))(nodes, p, n, hit)
    return Clusters(nodes=nodes, count=count, V=V, merged=count0 > C, initial_count=count0)
