"""Importance of a light-tree node at a shading point (Conty Estevez & Kulla 2018; paper Eq. 24).

    I(x) = φ · cos θ′ / d² · cos θ′_i,   θ′ = max(0, θ_w − θ_o − θ_b),   θ′_i = max(0, θ_i − θ_b),

and I = 0 when θ′ ≥ θ_e (x lies outside every direction the node can emit into). θ_w is the angle
between the cone axis w and the direction from the node's centre to x (|cos θ_w| for two-sided
nodes), θ_b the half-angle of the bounding sphere of the box seen from x (π when x is inside it),
θ_i the angle between the receiver normal n and the direction to the node. The receiver is
two-sided (|cos θ_i|, as in pbrt-v4); pass n = 0 for "no normal" (the receiver factor is then 1).
The BSDF factor f_x of Eq. 24 is taken as 1.

All angles are handled through (cos, sin) pairs, never arccos, so small angles keep float32
precision. Numerics: the result is finite and ≥ 0 for every finite input (see `_d2`, the end
clamp), so the ratios the sampler forms from it never produce NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._tree_build import LightTree


class NodeGeometry(NamedTuple):
    """What a node looks like from x: clamped d², and (cos, sin) of θ_w, θ_b, θ_i; has_n."""

    d2: Float[Array, ""]
    cos_w: Float[Array, ""]
    sin_w: Float[Array, ""]
    cos_b: Float[Array, ""]
    sin_b: Float[Array, ""]
    cos_i: Float[Array, ""]
    sin_i: Float[Array, ""]
    has_n: Bool[Array, ""]
    r2: Float[Array, ""]
    d2_true: Float[Array, ""]


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, 0.0))


def cos_sub_clamped(sin_a, cos_a, sin_b, cos_b):
    """cos(max(0, a − b)) for a, b in [0, π], from their cosines and sines."""
    return jnp.where(cos_a >= cos_b, 1.0, cos_a * cos_b + sin_a * sin_b)


def sin_sub_clamped(sin_a, cos_a, sin_b, cos_b):
    """sin(max(0, a − b)) for a, b in [0, π]."""
    return jnp.where(cos_a >= cos_b, 0.0, sin_a * cos_b - cos_a * sin_b)


def sphere_geometry(c, r2: Float[Array, ""], w, two_sided: Bool[Array, ""], p, n) -> NodeGeometry:
    """Distance and angles of a node (bounding sphere: centre c, squared radius r2; cone axis w)
    seen from the point p with normal n. c, w, p and n are any 3-sequences (arrays (3,) or tuples
    of scalars), read component by component: vmapped over points and nodes, every step is then an
    operation on (N,) arrays that XLA fuses into one loop with the node's scalar gathers
    (`tree_geometry`)."""
    dt = jnp.result_type(p[0], c[0])
    tiny = jnp.sqrt(jnp.finfo(dt).tiny)  # ~1e-19 in float32: φ / tiny stays finite for φ < 3e19
    v = [p[i] - c[i] for i in range(3)]
    d2_true = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    # The d² clamp compares squared lengths with squared lengths: d² ≥ r² (pbrt-v4 compares d²
    # with the unsquared half-diagonal, which under-clamps small nodes and over-clamps large ones).
    # The `tiny` floor keeps a point-sized node at x finite.
    d2 = jnp.maximum(jnp.maximum(d2_true, r2), tiny)
    inv_d = jax.lax.rsqrt(jnp.maximum(d2_true, tiny))  # wi = v / d: node centre -> p (0 when p = c)
    cos_w = (w[0] * v[0] + w[1] * v[1] + w[2] * v[2]) * inv_d
    cos_w = jnp.clip(jnp.where(two_sided, jnp.abs(cos_w), cos_w), -1.0, 1.0)
    sin_w = _safe_sqrt(1.0 - cos_w * cos_w)
    inside = d2_true <= r2
    sin2_b = jnp.minimum(r2 * inv_d * inv_d, 1.0)
    cos_b = jnp.where(inside, -1.0, _safe_sqrt(1.0 - sin2_b))
    sin_b = jnp.where(inside, 0.0, jnp.sqrt(sin2_b))
    nn = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]
    has_n = nn > 0
    n_dot_v = n[0] * v[0] + n[1] * v[1] + n[2] * v[2]
    cos_i = jnp.clip(jnp.abs(n_dot_v) * inv_d * jax.lax.rsqrt(jnp.where(has_n, nn, 1.0)), 0.0, 1.0)
    sin_i = _safe_sqrt(1.0 - cos_i * cos_i)
    return NodeGeometry(d2, cos_w, sin_w, cos_b, sin_b, cos_i, sin_i, has_n, r2, d2_true)


def node_geometry(lo: Float[Array, "3"], hi: Float[Array, "3"], w: Float[Array, "3"], two_sided: Bool[Array, ""],
                  p: Float[Array, "3"], n: Float[Array, "3"]) -> NodeGeometry:
    """`sphere_geometry` of a node given by its box lo/hi (its bounding sphere)."""
    e = hi - lo
    return sphere_geometry(0.5 * (lo + hi), 0.25 * jnp.sum(e * e), w, two_sided, p, n)


def tree_geometry(tree: LightTree, node: Int[Array, ""], p, n) -> NodeGeometry:
    """`sphere_geometry` of node ``node`` of ``tree``, its fields read as scalars: ``centre`` and
    ``axis`` are stored (3, K) and read as ``centre[i][node]`` (a 1-D gather per component), which
    XLA on the CPU fuses into the arithmetic; row gathers ``lo[node]`` from (K, 3), and
    ``centre[i, node]`` too, it emits as scalar code that the whole fused loop then runs in."""
    c = tuple(tree.centre[i][node] for i in range(3))
    w = tuple(tree.axis[i][node] for i in range(3))
    return sphere_geometry(c, tree.radius2[node], w, tree.two_sided[node], p, n)


def importance_from_geometry(g: NodeGeometry, theta_o: Float[Array, ""], theta_e: Float[Array, ""],
                             phi: Float[Array, ""]) -> Float[Array, ""]:
    """`importance` from a precomputed `node_geometry`."""
    return importance_from_cones(g, jnp.cos(theta_o), jnp.sin(theta_o), jnp.cos(theta_e), phi)


def importance_from_cones(g: NodeGeometry, cos_o: Float[Array, ""], sin_o: Float[Array, ""],
                          cos_e: Float[Array, ""], phi: Float[Array, ""]) -> Float[Array, ""]:
    """`importance_from_geometry` with the cone's cos θ_o, sin θ_o and cos θ_e given (`LightTree`
    stores them: no trigonometry per node and sample)."""
    # θ_x = max(0, θ_w − θ_o), then θ′ = max(0, θ_x − θ_b).
    cos_x = cos_sub_clamped(g.sin_w, g.cos_w, sin_o, cos_o)
    sin_x = sin_sub_clamped(g.sin_w, g.cos_w, sin_o, cos_o)
    cos_p = cos_sub_clamped(sin_x, cos_x, g.sin_b, g.cos_b)
    emit = jnp.where(cos_p > cos_e, cos_p, 0.0)
    recv = jnp.where(g.has_n, cos_sub_clamped(g.sin_i, g.cos_i, g.sin_b, g.cos_b), 1.0)
    big = jnp.finfo(g.d2.dtype).max
    imp = jnp.minimum(jnp.maximum(phi, 0.0) * emit * jnp.maximum(recv, 0.0) / g.d2, big)
    return jnp.where(phi > 0, imp, 0.0)


def importance(lo: Float[Array, "3"], hi: Float[Array, "3"], w: Float[Array, "3"], theta_o: Float[Array, ""],
               theta_e: Float[Array, ""], phi: Float[Array, ""], two_sided: Bool[Array, ""],
               p: Float[Array, "3"], n: Float[Array, "3"]) -> Float[Array, ""]:
    """Importance (paper Eq. 24 with f_x = 1) of a node with the given bounds, cone and power at p, n.

    Returns a finite value ≥ 0; 0 for zero-power nodes and for points outside the emission cone.
    """
    return importance_from_geometry(node_geometry(lo, hi, w, two_sided, p, n), theta_o, theta_e, phi)


def node_importance(tree: LightTree, node: Int[Array, ""], p: Float[Array, "3"],
                    n: Float[Array, "3"]) -> Float[Array, ""]:
    """`importance` of node ``node`` of ``tree`` at p, n."""
    g = tree_geometry(tree, node, p, n)
    return importance_from_cones(g, tree.cos_o[node], tree.sin_o[node], tree.cos_e[node], tree.phi[node])
