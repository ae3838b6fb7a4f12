"""MCV clusters (jaxmcv.estimators._clusters): the merge of rep-point cuts into a partition, the
cap on the cluster count, the weights V (Eqs. 25–26) and `resolve_max_clusters`.

Oracles: every light covered exactly once (begin/end ranges), a NumPy common refinement ("for each
light, the deepest chosen node that holds it", docs/design.md §2) of random hand-made cuts, and the merge
rule checked step by step on a hand-made case.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv.estimators import _clusters as cl
from jaxmcv.estimators import MCV, resolve_max_clusters
from jaxmcv.integrand import primary
from jaxmcv.lights._tree import pmf as tree_pmf


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(6, 6))


@pytest.fixture(scope="module")
def tree(scene):
    return scene.light_tree


def _tree_np(tree):
    return {k: np.asarray(getattr(tree, k)) for k in ("parent", "second_or_light", "begin", "end")}


def _random_cut(t, rng, size):
    """A cut made the way light_cut makes one: split random interior nodes, starting at the root."""
    cut = [0]
    while len(cut) < size:
        inner = [k for k in cut if t["end"][k] - t["begin"][k] > 1]
        if not inner:
            break
        k = inner[rng.integers(len(inner))]
        cut.remove(k)
        cut += [k + 1, int(t["second_or_light"][k])]
    return cut


def _refinement(t, cuts):
    """NumPy oracle: for each light (tree position), the deepest chosen node that holds it."""
    N = t["end"][0]
    chosen = sorted({k for c in cuts for k in c})
    best = {}
    for pos in range(N):
        holders = [k for k in chosen if t["begin"][k] <= pos < t["end"][k]]
        best[pos] = min(holders, key=lambda k: t["end"][k] - t["begin"][k])
    return sorted(set(best.values()))


@functools.partial(jax.jit, static_argnames=("open_size", "size"))
def _partition(tree, cuts, hit, open_size, size):
    return cl.partition(tree, cuts, hit, open_size, size)


_covers_all = jax.jit(jax.vmap(cl.covers_once, in_axes=(None, 0)))


def _covers(tree, nodes):
    """Whether the nodes (padded -1) cover every light once; nodes (..., C), any leading shape."""
    nodes = np.asarray(nodes)
    width = 1 << max(int(nodes.shape[-1]) - 1, 0).bit_length()      # few distinct shapes
    padded = np.full(nodes.shape[:-1] + (width,), -1, np.int32)
    padded[..., : nodes.shape[-1]] = nodes
    return bool(np.all(np.asarray(_covers_all(tree, jnp.asarray(padded.reshape(-1, width))))))


def test_nested_cuts_are_refined_not_double_counted(tree):
    """Rep point 0 chose node 1, rep point 1 chose node 1's children: the clusters are the children
    (plus the rest), covering each light once; de-duplicating node ids would count node 1 twice."""
    t = _tree_np(tree)
    b = int(t["second_or_light"][0])          # the root's second child
    a1, a2 = 2, int(t["second_or_light"][1])  # node 1's children
    cuts = np.full((3, 4), -1, np.int32)
    cuts[0, :2] = [1, b]
    cuts[1, :3] = [a1, a2, b]
    cuts[2, :1] = [0]                         # a rep point whose cut is the root alone
    O, nodes, count = _partition(tree, jnp.asarray(cuts), jnp.ones(3, bool), 9, 10)
    assert sorted(np.asarray(nodes)[: int(count)].tolist()) == sorted([a1, a2, b])
    assert int(count) == 3 and _covers(tree, nodes)
    assert sorted(np.asarray(O)[np.asarray(O) < tree.num_nodes].tolist()) == [0, 1]
    assert not _covers(tree, jnp.array([1, a1, a2, b]))  # the plain de-duplication
    # rep points without a hit are ignored; none with a hit: the root alone
    _, nodes, count = _partition(tree, jnp.asarray(cuts), jnp.array([False, False, True]), 9, 10)
    assert int(count) == 1 and int(nodes[0]) == 0 and _covers(tree, nodes)
    _, nodes, count = _partition(tree, jnp.asarray(cuts), jnp.zeros(3, bool), 9, 10)
    assert int(count) == 1 and int(nodes[0]) == 0


def test_random_cuts_match_the_common_refinement(tree):
    """16 random cuts of size ≤ 8 per pixel, 12 pixels: the partition equals the NumPy oracle."""
    t = _tree_np(tree)
    rng = np.random.default_rng(0)
    M, L, N = 16, 8, tree.num_lights
    cuts = np.full((12, M, L), -1, np.int32)
    for p in range(12):
        for m in range(M):
            c = _random_cut(t, rng, int(rng.integers(1, L + 1)))
            cuts[p, m, : len(c)] = c
    size = cl.max_clusters_bound(N, M, L)
    O, nodes, count = jax.vmap(lambda c: _partition(tree, c, jnp.ones(M, bool), cl.max_open(N, M, L), size))(
        jnp.asarray(cuts))
    assert _covers(tree, nodes)
    for p in range(12):
        got = sorted(np.asarray(nodes[p])[: int(count[p])].tolist())
        assert got == _refinement(t, [c[c >= 0].tolist() for c in cuts[p]])
        assert int(count[p]) == int(np.sum(np.asarray(O[p]) < tree.num_nodes)) + 1


def test_merge_closes_the_lightest_pair(tree):
    """The cap closes, one at a time, the open node with both children clusters and the smallest
    combined weight; lights are never dropped."""
    t = _tree_np(tree)
    b = int(t["second_or_light"][0])
    a1, a2 = 2, int(t["second_or_light"][1])
    b1, b2 = b + 1, int(t["second_or_light"][b])
    cuts = jnp.asarray([[a1, a2, b1, b2]], jnp.int32)
    O, nodes, count = _partition(tree, cuts, jnp.ones(1, bool), 3, 4)
    assert int(count) == 4
    weights = {a1: 0.1, a2: 0.2, b1: 0.3, b2: 0.05}   # pair (a1, a2): 0.3 < pair (b1, b2): 0.35

    def weight_of(x):
        return sum(jnp.where(x == k, w, 0.0) for k, w in weights.items())

    merge = jax.jit(lambda cap: cl.merge_clusters(tree, O, weight_of, cap), static_argnums=0)
    nodes3, c3 = merge(3)
    assert int(c3) == 3 and sorted(np.asarray(nodes3).tolist()) == sorted([1, b1, b2])
    nodes2, c2 = merge(2)
    assert int(c2) == 2 and sorted(np.asarray(nodes2).tolist()) == [1, b]
    nodes1, c1 = merge(1)
    assert int(c1) == 1 and np.asarray(nodes1).tolist() == [0]
    for nd in (nodes3, nodes2, nodes1):
        assert _covers(tree, nd)


@functools.partial(jax.jit, static_argnames=("max_clusters",))
def _clusters_from_cuts(tree, cuts, hit, p, n, power, floor, max_clusters):
    return cl.pixel_clusters(tree, cuts, hit, p, n, max_clusters, power, floor)


@pytest.fixture(scope="module")
def rep_cuts(scene):
    """Rep points and cuts of every pixel of the 6x6 cornell box (one compile)."""
    mcv = MCV(sampler="independent")
    pixels = jnp.arange(36, dtype=jnp.int32)
    f = jax.jit(lambda s, m: m.rep_cuts(s, primary(s, m.rep_raster(s, pixels))))
    return f(scene, mcv)


def test_scene_pixels_partition_and_weights(scene, tree, rep_cuts):
    """Every pixel's clusters cover every light once, including pixels whose rep points chose
    different cuts; V sums to 1 with the floor's share; the cap merges without dropping lights."""
    nodes_mc, _, hit, p, n, size = rep_cuts
    nodes_mc = np.asarray(nodes_mc)
    differ = [q for q in range(36) if len({tuple(sorted(c[c >= 0])) for c in nodes_mc[q]}) > 1]
    dedupe = np.full((36, nodes_mc[0].size), -1, np.int32)   # plain de-duplication by node id
    for q in range(36):
        u = np.unique(nodes_mc[q][nodes_mc[q] >= 0])
        dedupe[q, : len(u)] = u
    ok = np.asarray(_covers_all(tree, jnp.asarray(dedupe)))
    nested = [q for q in differ if not ok[q]]
    assert len(differ) > 0 and len(nested) > 0, "want pixels whose rep points see different, nested cuts"
    floor = 0.02
    full = _clusters_from_cuts(tree, jnp.asarray(nodes_mc), hit, p, n, 1.0, floor, None)
    assert _covers(tree, full.nodes)
    V, count = np.asarray(full.V), np.asarray(full.count)
    np.testing.assert_allclose(V.sum(axis=1), 1.0, rtol=1e-5)
    valid = np.asarray(full.nodes) >= 0
    assert np.all(valid.sum(axis=1) == count)
    assert np.all(V[valid] >= floor / np.repeat(count, valid.sum(axis=1)) * (1 - 1e-5))
    assert np.all(V[~valid] == 0)
    assert not np.any(np.asarray(full.merged))
    capped = _clusters_from_cuts(tree, jnp.asarray(nodes_mc), hit, p, n, 1.0, floor, 3)
    assert capped.nodes.shape == (36, 3)
    assert np.all(np.asarray(capped.count) <= 3)
    assert _covers(tree, capped.nodes)
    assert np.array_equal(np.asarray(capped.merged), count > 3)
    np.testing.assert_allclose(np.asarray(capped.V).sum(axis=1), 1.0, rtol=1e-5)
    # importance_power = 0: every cluster with positive importance at some rep point weighs alike
    flat = _clusters_from_cuts(tree, jnp.asarray(nodes_mc), hit, p, n, 0.0, 0.0, None)
    assert np.all(np.isfinite(np.asarray(flat.V)))
    print(f"\nclusters per pixel (6x6 cornell-box, 40 lights, M=16, max_cut=16): min {count.min()}, "
          f"mean {count.mean():.1f}, max {count.max()}; pixels with differing cuts {len(differ)}, "
          f"with nested cuts {len(nested)}")


def test_partition_from_split_nodes_matches_walk(tree, rep_cuts):
    """The fast merge from the cuts' split nodes (what MCV runs) equals the walk up the tree from
    the cut nodes, on every pixel of the 6x6 cornell box, with some rep points masked out."""
    nodes_mc, opened, hit, *_ = rep_cuts
    N, (_, M, L) = tree.num_lights, nodes_mc.shape
    osz, size = cl.max_open(N, M, L), cl.max_clusters_bound(N, M, L)
    hit = np.asarray(hit).copy()
    hit[::5, ::3] = False
    hit[7] = False                                            # a pixel with no hit at all
    hit = jnp.asarray(hit)
    walk = jax.vmap(lambda c, h: cl.partition(tree, c, h, osz, size))(nodes_mc, hit)
    fast = jax.vmap(lambda o, h: cl.partition_from_opened(tree, o, h, osz, size))(opened, hit)
    for a, b in zip(walk, fast):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(walk[2]).max() > 1 and int(walk[2][7]) == 1


def test_mixture_pmf_sums_to_one_and_finds_each_lights_cluster(scene, tree, rep_cuts):
    """MCV's MIS pdf: over all 40 lights, Σ_l V_c(l) p(l | c(l)) = Σ_c V_c = 1 at 3 of the 16 rep
    points of every pixel (a wrong cluster gives p(l | c) = 0, a missing V_c a sum of C); `cluster_of` agrees
    with a NumPy search of the nodes' light ranges, and each term with V_c times the tree pmf."""
    nodes_mc, opened, hit, p, n, _ = rep_cuts
    full = cl.pixel_clusters(tree, nodes_mc, hit, p, n, None, 1.0, 0.02, opened=opened)
    lights = jnp.arange(scene.num_lights)
    f = jax.jit(jax.vmap(jax.vmap(lambda nd, V, pp, nn, l: (cl.mixture_pmf(tree, nd, V, pp, nn, l),
                                                            cl.cluster_of(tree, nd, l)),
                                  in_axes=(None, None, None, None, 0)),
                         in_axes=(0, 0, 0, 0, None)))
    t, pos, nodes = _tree_np(tree), np.asarray(tree.inv_perm), np.asarray(full.nodes)
    k_np = np.array([[np.flatnonzero((nodes[px] >= 0) & (t["begin"][np.maximum(nodes[px], 0)] <= pos[l])
                                     & (pos[l] < t["end"][np.maximum(nodes[px], 0)]))[0] for l in range(40)]
                     for px in range(36)])                                   # (36, 40): one holder each
    direct = jax.jit(jax.vmap(jax.vmap(lambda V, pp, nn, l, nd: V * tree_pmf(tree, pp, nn, l, nd),
                                       in_axes=(0, None, None, 0, 0)), in_axes=(0, 0, 0, None, 0)))
    for m in (0, 5, 15):
        q, k = (np.asarray(a) for a in f(full.nodes, full.V, p[:, m], n[:, m], lights))
        # 1e-5: float32 sums of 40 products of ~11 child probabilities each (a bug is off by ≥ 1/C)
        np.testing.assert_allclose(q.sum(axis=1), 1.0, rtol=1e-5)
        np.testing.assert_array_equal(k, k_np)
        want = direct(np.take_along_axis(np.asarray(full.V), k_np, 1), p[:, m], n[:, m], lights,
                      np.take_along_axis(nodes, k_np, 1))
        # the same float32 products in another program (fusion may reorder them); atol for pmf 0
        np.testing.assert_allclose(q, np.asarray(want), rtol=1e-5, atol=1e-12)
    assert np.asarray(full.count).max() > 4


def test_resolve_max_clusters_and_memory(scene, rep_cuts):
    """`resolve_max_clusters` is the largest count over the image; `prepare` sets it (and keeps an
    explicit cap); the per-light regime needs N. Prints the coefficient memory it saves."""
    nodes_mc, _, hit, p, n, _ = rep_cuts
    full = _clusters_from_cuts(scene.light_tree, nodes_mc, hit, p, n, 1.0, 0.02, None)
    mcv = MCV(sampler="independent")
    got = resolve_max_clusters(scene, mcv)
    assert got == int(np.asarray(full.count).max())
    assert mcv.prepare(scene).max_clusters == got
    assert MCV(max_clusters=5, sampler="independent").prepare(scene).max_clusters == 5
    assert resolve_max_clusters(scene, MCV(per_light_max=64, sampler="independent")) == scene.num_lights
    assert MCV(per_light_max=64, sampler="independent").prepare(scene).max_clusters is None
    bound = cl.max_clusters_bound(scene.num_lights, 16, 16)
    K = mcv.basis.num_coeffs
    W, H = scene.resolution
    print(f"\nmax_clusters resolved {got} vs bound {bound}: coefficients {got * K * W * H} vs "
          f"{bound * K * W * H} floats ({got * K * 4} vs {bound * K * 4} B per pixel)")


def test_rep_offsets_and_bounds():
    off = cl.rep_offsets(16)
    assert off.shape == (16, 2) and np.allclose(np.sort(np.unique(off[:, 0])), (np.arange(4) + 0.5) / 4)
    for bad in (0, 2, 15, -4):
        with pytest.raises(ValueError, match="perfect square"):
            cl.rep_offsets(bad)
    assert cl.max_clusters_bound(1494, 16, 16) == 241 and cl.max_clusters_bound(40, 16, 16) == 40
    assert cl.max_open(1, 16, 16) == 1
