"""Light cuts at one shading point (paper §5.3.1 "light cut construction"; Walter et al. 2005 in
spirit, with Conty Estevez & Kulla 2018's importance, paper Eq. 24).

Start from the root and repeatedly split the cut node with the largest **error bound**

    e(C) = I(C) · (1 − ρ(C)),   ρ(C) = (d₋ / d₊)² · (c_e₋ / c_e₊) · (c_i₋ / c_i₊),

where I(C) is the node's importance and ρ ∈ [0, 1] is the ratio of a lower to an upper bound of
its geometric factor over the node's bounds, seen from x: distances d∓ = max(d ∓ r, 0) (d to the
box centre, r the bounding-sphere radius), the emitter cosine c_e∓ = cos(θ_w ± (θ_o + θ_b)) (upper:
clamped at angle 0, lower: at 0 cosine) and the receiver cosine c_i∓ = cos(θ_i ± θ_b) likewise (1
without a normal). So e(C) is the width of the interval the cluster's unoccluded contribution can
lie in, relative to its importance: 0 for a distant, compact, parallel cluster, I(C) for one that
holds x or whose normal cone reaches past 90° (e.g. sphere emitters, θ_o = π). Lightcuts splits on
the analogous upper-bound error.

The cut stops when max e(C) ≤ threshold · Σ_cut I(C) (threshold > 0), or when it has ``max_cut``
nodes, or when only leaves remain (a leaf is never split). threshold = 0 means "split as long as
something can be split". ``max_cut`` (shape) and ``threshold`` are static configuration knobs.
Every cut is a partition of all lights (nodes are only ever replaced by their two children).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._importance import NodeGeometry, cos_sub_clamped, importance_from_cones, tree_geometry
from ._tree_build import LightTree


class Cut(eqx.Module):
    """A light cut: ``nodes`` (max_cut,) node ids padded with -1, ``size`` (), each node's
    ``importance`` and ``error`` (see module doc) at the shading point (0 in the padding), and
    ``opened`` (max(max_cut − 1, 1),): the nodes that were split, in split order, padded with -1.
    A cut of size s made s − 1 splits, and its split nodes are exactly the strict ancestors of its
    nodes (MCV's cluster merge needs that set, `_clusters.partition_from_opened`)."""

    nodes: Int[Array, " C"]
    size: Int[Array, ""]
    importance: Float[Array, " C"]
    error: Float[Array, " C"]
    opened: Int[Array, " O"]


def _cos_add_clamped(sin_a, cos_a, sin_b, cos_b):
    """max(cos(min(a + b, π)), 0) for a, b in [0, π], from their cosines and sines (a + b ≥ π
    exactly when cos a ≤ −cos b, and then the result is 0)."""
    return jnp.where(cos_a <= -cos_b, 0.0, jnp.maximum(cos_a * cos_b - sin_a * sin_b, 0.0))


def error_from_geometry(g: NodeGeometry, cos_o: Float[Array, ""], sin_o: Float[Array, ""],
                        imp: Float[Array, ""]) -> Float[Array, ""]:
    """Error bound e = I · (1 − ρ) (module doc) from a node's `node_geometry`, its cone's cos θ_o,
    sin θ_o and its importance. Angles as (cos, sin) pairs (no arctan or cos per node and point):
    the spread θ_o + θ_b is clamped at π first (θ_w − π ≤ 0 and θ_w + π ≥ π leave both bounds as
    they are); a sum of two angles in [0, π] reaches π exactly when cos a ≤ −cos b."""
    d, r = jnp.sqrt(g.d2_true), jnp.sqrt(g.r2)
    rho_d = jnp.where(d + r > 0, (jnp.maximum(d - r, 0.0) / jnp.where(d + r > 0, d + r, 1.0)) ** 2, 0.0)
    wide = cos_o <= -g.cos_b                                       # θ_o + θ_b ≥ π: spread = π
    c_sp = jnp.where(wide, -1.0, cos_o * g.cos_b - sin_o * g.sin_b)   # spread = min(θ_o + θ_b, π)
    s_sp = jnp.where(wide, 0.0, jnp.maximum(sin_o * g.cos_b + cos_o * g.sin_b, 0.0))
    ce_hi = cos_sub_clamped(g.sin_w, g.cos_w, s_sp, c_sp)            # cos(max(θ_w − spread, 0))
    ce_lo = _cos_add_clamped(g.sin_w, g.cos_w, s_sp, c_sp)           # max(cos(min(θ_w + spread, π)), 0)
    ci_hi = cos_sub_clamped(g.sin_i, g.cos_i, g.sin_b, g.cos_b)
    ci_lo = _cos_add_clamped(g.sin_i, g.cos_i, g.sin_b, g.cos_b)
    rho_e = jnp.where(ce_hi > 0, ce_lo / jnp.where(ce_hi > 0, ce_hi, 1.0), 1.0)
    rho_i = jnp.where(g.has_n, jnp.where(ci_hi > 0, ci_lo / jnp.where(ci_hi > 0, ci_hi, 1.0), 1.0), 1.0)
    rho = jnp.clip(rho_d * rho_e * rho_i, 0.0, 1.0)
    return imp * (1.0 - rho)


def node_stats(tree: LightTree, node: Int[Array, ""], p: Float[Array, "3"],
               n: Float[Array, "3"]) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(importance, error bound) of ``node`` at p, n, sharing one `node_geometry`."""
    g = tree_geometry(tree, node, p, n)
    imp = importance_from_cones(g, tree.cos_o[node], tree.sin_o[node], tree.cos_e[node], tree.phi[node])
    return imp, error_from_geometry(g, tree.cos_o[node], tree.sin_o[node], imp)


def node_error(tree: LightTree, node: Int[Array, ""], p: Float[Array, "3"], n: Float[Array, "3"]) -> Float[Array, ""]:
    """Error bound of ``node`` at p, n (module doc)."""
    return node_stats(tree, node, p, n)[1]


def light_cut(tree: LightTree, p: Float[Array, "3"], n: Float[Array, "3"], max_cut: int,
              threshold: float | Float[Array, ""]) -> Cut:
    """The light cut at point p with normal n (0: none); see the module docstring.

    max_cut (≥ 1; fixes the shapes) and threshold (≥ 0, relative to the cut's total importance) are
    static knobs: under ``jax.jit`` pass them through ``static_argnames`` or a closure. threshold
    may also be a traced scalar, so that sweeping it does not recompile.
    """
    max_cut = int(max_cut)
    if max_cut < 1:
        raise ValueError(f"light_cut: max_cut must be >= 1, got {max_cut}")
    if isinstance(threshold, (int, float, np.number)):
        threshold = float(threshold)
        if not threshold >= 0:
            raise ValueError(f"light_cut: threshold must be >= 0, got {threshold}")
    dt = jnp.result_type(tree.phi, p, n)

    def stats(node):
        imp, err = node_stats(tree, node, p, n)
        return imp, err, jnp.where(tree.end[node] - tree.begin[node] > 1, err, -1.0)  # key: -1 = leaf

    imp0, err0, key0 = stats(jnp.int32(0))
    nodes = jnp.full((max_cut,), -1, jnp.int32).at[0].set(0)
    imps = jnp.zeros((max_cut,), dt).at[0].set(imp0)
    errs = jnp.zeros((max_cut,), dt).at[0].set(err0)
    keys = jnp.full((max_cut,), -1.0, dt).at[0].set(key0)
    opened = jnp.full((max(max_cut - 1, 1),), -1, jnp.int32)

    def split(_, state):
        # Written for vmap over points on the CPU: max_cut − 1 steps, where a step after the stop
        # changes nothing (a while loop with a per-point condition, once vmapped, selects between
        # its whole old and new state at every step), and in-place scatters of the two new entries
        # (a select over each carried array would rewrite all of it).
        nodes, imps, errs, keys, opened, size = state
        k = jnp.argmax(keys)
        best = keys[k]
        total = jnp.sum(imps)
        stop = (size >= max_cut) | (best < 0) | ((threshold > 0) & (best <= threshold * total))
        node = jnp.where(stop, 0, nodes[k])
        a, b = node + 1, tree.second_or_light[node]
        (ia, ib), (ea, eb), (ka, kb) = jax.vmap(stats)(jnp.stack([a, b]))
        i, j = jnp.where(stop, max_cut, k), jnp.where(stop, max_cut, size)   # max_cut: dropped

        def put(arr, va, vb):
            return arr.at[i].set(va, mode="drop").at[j].set(vb, mode="drop")

        opened = opened.at[jnp.where(stop, opened.shape[0], size - 1)].set(node, mode="drop")
        return (put(nodes, a, b), put(imps, ia, ib), put(errs, ea, eb), put(keys, ka, kb), opened,
                jnp.where(stop, size, size + 1))

    state = (nodes, imps, errs, keys, opened, jnp.int32(1))
    nodes, imps, errs, _, opened, size = jax.lax.fori_loop(0, max_cut - 1, split, state)
    return Cut(nodes=nodes, size=size, importance=imps, error=errs, opened=opened)


def cut_slot(tree: LightTree, cut: Cut, light: Int[Array, ""]) -> Int[Array, ""]:
    """Index into ``cut.nodes`` of the cut node that holds ORIGINAL light ``light``."""
    pos = tree.inv_perm[light]
    node = jnp.maximum(cut.nodes, 0)
    hit = (cut.nodes >= 0) & (tree.begin[node] <= pos) & (pos < tree.end[node])
    return jnp.argmax(hit).astype(jnp.int32)
