"""Light-tree sampling and its pmf for one shading point (Conty Estevez & Kulla 2018; paper §5.3.1).

`sample` descends from a node, picking a child with probability proportional to its importance
(paper Eq. 24, `_importance.py`) and rescaling the one uniform at each level; `pmf` walks the same
path down to the light's leaf (found through its position in tree order) and multiplies the same
child probabilities, so the two agree to float precision. Both are jittable kernels for ONE point;
vmap them outside.

Child choice (`first_child_prob`), in order of precedence:
  1. importances I_a, I_b, not both 0: P(a) = I_a / (I_a + I_b), formed after dividing both by the
     larger so that it survives overflow and underflow, and, when both are > 0, clamped to
     [δ, 1 − δ], δ = `MIN_CHILD_PROB` = 2⁻¹⁶: a child that may contribute keeps a probability that
     1 − P(a) represents (in float32 1 − P(a) is 0 once I_b / I_a < 6e-8, which would give such
     a light pmf 0) and that a float32 uniform resolves (≥ 2⁷ of its 2²³ values at the first
     level); it costs at most depth · δ (about 3e-4) of the samples;
  2. both 0 but some power: P(a) = φ_a / (φ_a + φ_b);
  3. no power either: P(a) = (#lights under a) / (#lights under the node), i.e. uniform over lights.
A light whose path has a zero-probability step has tree pmf 0.

Defensive mixture: a descent from the root (node 0, also an MCV cluster that is the whole tree)
descends by the counts of lights with power below each child (`_count_prob`: uniform over those
lights; a light without power under a powered subtree shares its count) with probability γ = `UNIFORM_MIX` = 1/32 and descends by importance otherwise, so
P(l) = (1 − γ) P_tree(l) + γ P_uniform(l) with P_uniform(l) ≥ 1 / N for every light with power: no
such light has a pmf below γ / N, and no sample weighs more than N / γ times the mean (uniform
selection's bound N, times 32), whatever the importance gets wrong. The importance is a heuristic,
not a bound: from inside a node's bounding sphere its cosine factors are all 1 and d² is r², so a
near node whose emitters face away from x or are edge-on to it can outweigh the lights that do
reach x by any factor (benchmarks/RESULTS.md, "Light-tree selection against an exact oracle"). The
share costs at most a factor 1 / (1 − γ) ≈ 1.03 in the second moment where the importance is right.
Descents from any other node (MCV's clusters below the root) have no uniform share.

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


UNIFORM_MIX = 2.0 ** -5
"""γ: the share of a descent from the root that picks a light uniformly (see the module doc)."""
MIN_CHILD_PROB = 2.0 ** -16
"""Floor of a child's probability when both children have importance > 0 (see the module doc)."""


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
    pI = jnp.where((Ia > 0) & (Ib > 0), jnp.clip(_ratio(Ia, Ib), MIN_CHILD_PROB, 1.0 - MIN_CHILD_PROB), _ratio(Ia, Ib))
    return jnp.where(Ia + Ib > 0, pI, jnp.where(pa + pb > 0, _ratio(pa, pb), ca / (ca + cb)))


def _descend(tree: LightTree, step, state):
    """``tree.max_depth`` steps of a descent whose step leaves a leaf as it is: a fixed trip count,
    so that vmapped over points the loop does not select between its old and new state at every
    step, as a while loop with a per-point condition does (about half the cost on the CPU)."""
    return jax.lax.fori_loop(0, tree.max_depth, step, state)


def _count_prob(tree: LightTree, node: Int[Array, ""]) -> Float[Array, ""]:
    """P(first child) of the uniform share: in proportion to the children's numbers of lights, a
    child without power counting 0 (both without: plain counts). Along the path of a light with
    power each step is ≥ n_child / n_node, so the product is ≥ 1 / (lights under the start)."""
    a, b = node + 1, tree.second_or_light[node]
    ca = (tree.end[a] - tree.begin[a]).astype(tree.phi.dtype)
    cb = (tree.end[b] - tree.begin[b]).astype(tree.phi.dtype)
    ka, kb = jnp.where(tree.phi[a] > 0, ca, 0.0), jnp.where(tree.phi[b] > 0, cb, 0.0)
    return jnp.where(ka + kb > 0, ka / jnp.where(ka + kb > 0, ka + kb, 1.0), ca / (ca + cb))


def _gamma(node0, dt):
    """γ of a descent from ``node0``: `UNIFORM_MIX` from the root, 0 from any other node."""
    return jnp.where(node0 == 0, UNIFORM_MIX, 0.0).astype(dt)


def sample(tree: LightTree, p: Float[Array, "3"], n: Float[Array, "3"], u: Float[Array, ""],
           from_node: Int[Array, ""] | int = 0) -> tuple[Int[Array, ""], Float[Array, ""]]:
    """Sample a light under ``from_node`` (default: the root) at point p with normal n (0: none).

    u is one uniform in [0, 1). Returns (light, pmf): the ORIGINAL light index and its probability
    P(light | from_node, p, n), equal to ``pmf(tree, p, n, light, from_node)``. From the root, u < γ
    (`UNIFORM_MIX`) descends by `_count_prob` (uniform over the lights with power), the rest of
    [0, 1) by importance; both products are formed along the one path, and
    pmf = (1 − γ) · P_tree + γ · P_uniform.
    """
    dt = jnp.result_type(tree.phi, p, n)  # the tree's and the point's widest (float64 under x64)
    top = one_minus_epsilon(dt)
    u = jnp.clip(jnp.asarray(u, dt), 0.0, top)
    node0 = jnp.asarray(from_node, jnp.int32)
    gam = _gamma(node0, dt)
    uni = u < gam
    u = jnp.where(uni, u / jnp.where(uni, gam, 1.0), (u - gam) / (1.0 - gam))
    u = jnp.clip(u, 0.0, top)

    def step(_, state):
        node, u, pt, pu = state
        inner = tree.end[node] - tree.begin[node] > 1   # a leaf stays as it is
        node_in = jnp.where(inner, node, 0)              # (a leaf's children: none)
        pa = first_child_prob(tree, node_in, p, n)
        pc = _count_prob(tree, node_in)
        q = jnp.where(uni, pc, pa)                       # the branch's own child probability
        first = u < q
        # Rescale u to [0, 1) inside the chosen interval (denominators are > 0 on the taken side).
        u2 = jnp.where(first, u / jnp.where(first, q, 1.0), (u - q) / jnp.where(first, 1.0, 1.0 - q))
        u = jnp.where(inner, jnp.clip(u2, 0.0, top), u)
        pt = jnp.where(inner, pt * jnp.where(first, pa, 1.0 - pa), pt)
        pu = jnp.where(inner, pu * jnp.where(first, pc, 1.0 - pc), pu)
        return jnp.where(inner, jnp.where(first, node + 1, tree.second_or_light[node]), node), u, pt, pu

    one = jnp.ones((), dt)
    node, _, pt, pu = _descend(tree, step, (node0, u, one, one))
    return tree.second_or_light[node], (1.0 - gam) * pt + gam * pu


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
        node, pt, pu = state
        inner = tree.end[node] - tree.begin[node] > 1
        node_in = jnp.where(inner, node, 0)          # (a leaf's children: none)
        pa = first_child_prob(tree, node_in, p, n)
        pc = _count_prob(tree, node_in)
        first = pos < tree.end[node_in + 1]
        pt = jnp.where(inner, pt * jnp.where(first, pa, 1.0 - pa), pt)
        pu = jnp.where(inner, pu * jnp.where(first, pc, 1.0 - pc), pu)
        return jnp.where(inner, jnp.where(first, node + 1, tree.second_or_light[node]), node), pt, pu

    one = jnp.ones((), dt)
    _, pt, pu = _descend(tree, step, (node0, one, one))
    gam = _gamma(node0, dt)
    return jnp.where(inside, (1.0 - gam) * pt + gam * pu, 0.0)
