"""Light-tree sampling and its pmf for one shading point (Conty Estevez & Kulla 2018; paper §5.3.1).

`sample` descends from a node, picking a child with probability proportional to its importance
(paper Eq. 24, `_importance.py`) and rescaling the one uniform at each level; `pmf` walks the same
path down to the light's leaf (found through its position in tree order) and multiplies the same
child probabilities, so the two agree to float precision. Both are jittable kernels for ONE point;
vmap them outside.

Child choice (`first_child_prob`), in order of precedence:
  1. importances I_a, I_b, not both 0: P(a) = I_a / (I_a + I_b), formed after dividing both by the
     larger so that it survives overflow and underflow;
  2. both 0 but some power: P(a) = φ_a / (φ_a + φ_b);
  3. no power either: P(a) = (#lights under a) / (#lights under the node), i.e. uniform over lights.
A light whose path has a zero-probability step has pmf 0 and is never sampled (consistent).

The returned light index is in the ORIGINAL light order (index ``scene.lights`` with it).

Resolution: the rescaled uniform loses no accuracy beyond float rounding (each level's error maps
back to ~ε · P(node) in the original u), but one float32 uniform from `jax.random.uniform` holds 23
bits, so a light of pmf q owns only about q · 2²³ of its values (≈ 84 at q = 1e-5): the realised
frequencies match the pmf to ~1/(q · 2²³) relative, as for any single-uniform inverse CDF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ..sampling import one_minus_epsilon
from ._importance import node_importance
from ._tree_build import LightTree


def _ratio(a, b):
    """a / (a + b) for a, b ≥ 0 with max(a, b) > 0, robust to overflow (NaN-free otherwise too)."""
    m = jnp.maximum(a, b)
    m = jnp.where(m > 0, m, 1.0)
    a, b = a / m, b / m
    return a / jnp.where(a + b > 0, a + b, 1.0)


def first_child_prob(tree: LightTree, node: Int[Array, ""], p: Float[Array, "3"],
                     n: Float[Array, "3"]) -> Float[Array, ""]:
    """Probability of descending from interior ``node`` into its first child (module docstring)."""
    a, b = node + 1, tree.second_or_light[node]
    Ia, Ib = jax.vmap(lambda k: node_importance(tree, k, p, n))(jnp.stack([a, b]))  # one copy of the code
    pa, pb = tree.phi[a], tree.phi[b]
    ca = (tree.end[a] - tree.begin[a]).astype(Ia.dtype)
    cb = (tree.end[b] - tree.begin[b]).astype(Ia.dtype)
    return jnp.where(Ia + Ib > 0, _ratio(Ia, Ib), jnp.where(pa + pb > 0, _ratio(pa, pb), ca / (ca + cb)))


def _descend(tree: LightTree, step, state):
    """``tree.max_depth`` steps of a descent whose step leaves a leaf as it is: a fixed trip count,
    so that vmapped over points the loop does not select between its old and new state at every
    step, as a while loop with a per-point condition does (about half the cost on the CPU)."""
    return jax.lax.fori_loop(0, tree.max_depth, step, state)


def sample(tree: LightTree, p: Float[Array, "3"], n: Float[Array, "3"], u: Float[Array, ""],
           from_node: Int[Array, ""] | int = 0) -> tuple[Int[Array, ""], Float[Array, ""]]:
    """Sample a light under ``from_node`` (default: the root) at point p with normal n (0: none).

    u is one uniform in [0, 1). Returns (light, pmf): the ORIGINAL light index and its probability
    P(light | from_node, p, n), equal to ``pmf(tree, p, n, light, from_node)``.
    """
    dt = jnp.result_type(tree.phi, p, n)  # the tree's and the point's widest (float64 under x64)
    top = one_minus_epsilon(dt)
    u = jnp.clip(jnp.asarray(u, dt), 0.0, top)

    def step(_, state):
        node, u, prob = state
        inner = tree.end[node] - tree.begin[node] > 1   # a leaf stays as it is
        pa = first_child_prob(tree, jnp.where(inner, node, 0), p, n)   # (a leaf's children: none)
        first = u < pa
        # Rescale u to [0, 1) inside the chosen interval (denominators are > 0 on the taken side).
        u2 = jnp.where(first, u / jnp.where(first, pa, 1.0), (u - pa) / jnp.where(first, 1.0, 1.0 - pa))
        u = jnp.where(inner, jnp.clip(u2, 0.0, top), u)
        prob = jnp.where(inner, prob * jnp.where(first, pa, 1.0 - pa), prob)
        return jnp.where(inner, jnp.where(first, node + 1, tree.second_or_light[node]), node), u, prob

    node0 = jnp.asarray(from_node, jnp.int32)
    node, _, prob = _descend(tree, step, (node0, u, jnp.ones((), dt)))
    return tree.second_or_light[node], prob


def pmf(tree: LightTree, p: Float[Array, "3"], n: Float[Array, "3"], light: Int[Array, ""],
        from_node: Int[Array, ""] | int = 0) -> Float[Array, ""]:
    """P(light | from_node, p, n) of `sample`; 0 for a light outside ``from_node``'s range.

    ``light`` is an ORIGINAL light index.
    """
    dt = jnp.result_type(tree.phi, p, n)
    pos = tree.inv_perm[light]
    node0 = jnp.asarray(from_node, jnp.int32)
    inside = (tree.begin[node0] <= pos) & (pos < tree.end[node0])

    def step(_, state):
        node, prob = state
        inner = tree.end[node] - tree.begin[node] > 1
        node_in = jnp.where(inner, node, 0)          # (a leaf's children: none)
        pa = first_child_prob(tree, node_in, p, n)
        first = pos < tree.end[node_in + 1]
        prob = jnp.where(inner, prob * jnp.where(first, pa, 1.0 - pa), prob)
        return jnp.where(inner, jnp.where(first, node + 1, tree.second_or_light[node]), node), prob

    _, prob = _descend(tree, step, (node0, jnp.ones((), dt)))
    return jnp.where(inside, prob, 0.0)
