"""Light tree: host build invariants, importance numerics, sample/pmf agreement, chi-square.

Oracles: exhaustive sums of the pmf over every light, the tree's own invariants (ranges, bounds,
cones, power), and chi-square tests of the sampled histograms (fixed keys, p > 1e-3).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.special import gammaincc

from jaxmcv.lights import build_light_tree, importance, node_importance, pmf, sample
from jaxmcv.lights._tree import MIN_CHILD_PROB, UNIFORM_MIX
from jaxmcv.model import SPHERE, TRIANGLE, Lights


# ---------------------------------------------------------------- helpers (also used by test_light_select)

def make_lights(tri, L=1.0, two_sided=False, spheres=()) -> Lights:
    """A light table with the conventions of scene._build: triangles (N, 3, 3), then spheres (c, r)."""
    tri = np.asarray(tri, np.float64).reshape(-1, 3, 3)
    T, S = len(tri), len(spheres)
    N = T + S
    L = np.broadcast_to(np.asarray(L, np.float64), (N, 3)) if np.ndim(L) else np.full((N, 3), float(L))
    two = np.broadcast_to(np.asarray(two_sided, bool), (N,)).copy()
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nn = np.linalg.norm(cr, axis=1)
    p = np.zeros((N, 3, 3))
    p[:T] = tri
    axis = np.tile([0.0, 0.0, 1.0], (N, 1))
    axis[:T] = cr / np.where(nn > 0, nn, 1.0)[:, None]
    area = np.zeros(N)
    area[:T] = 0.5 * nn
    lo, hi, radius = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros(N)
    lo[:T], hi[:T] = tri.min(axis=1), tri.max(axis=1)
    for j, (c, r) in enumerate(spheres):
        p[T + j, 0], radius[T + j], area[T + j] = c, r, 4 * np.pi * r * r
        lo[T + j], hi[T + j] = np.asarray(c) - r, np.asarray(c) + r
    kind = np.r_[np.full(T, TRIANGLE), np.full(S, SPHERE)]
    theta_o = np.where(two | (kind == SPHERE), np.pi, 0.0)
    power = np.pi * L.mean(axis=1) * area * np.where(two, 2.0, 1.0)
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Lights(kind=jnp.asarray(kind, jnp.int32), p=f(p), radius=f(radius), area=f(area), L=f(L),
                  power=f(power), axis=f(axis), theta_o=f(theta_o), theta_e=f(np.full(N, np.pi / 2)),
                  two_sided=jnp.asarray(two), lo=f(lo), hi=f(hi), primitive=jnp.arange(N, dtype=jnp.int32))


def random_triangles(n, seed=0, size=0.1, spread=1.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-spread, spread, (n, 1, 3)) + size * rng.normal(size=(n, 3, 3))


def chi2_pvalue(observed, expected, min_expected=5.0):
    """Pearson chi-square p-value; bins with expected < min_expected are pooled."""
    observed, expected = np.asarray(observed, np.float64), np.asarray(expected, np.float64)
    small = expected < min_expected
    o = np.r_[observed[~small], observed[small].sum()] if small.any() else observed
    e = np.r_[expected[~small], expected[small].sum()] if small.any() else expected
    if small.any() and e[-1] == 0:
        o, e = o[:-1], e[:-1]
    stat = np.sum((o - e) ** 2 / np.where(e > 0, e, 1.0))
    dof = max(len(e) - 1, 1)
    return float(gammaincc(dof / 2.0, stat / 2.0))


def uniforms(seed, shape):
    """Fixed-seed float32 uniforms in [0, 1) (NumPy: no per-shape compilation)."""
    return jnp.asarray(np.random.default_rng(seed).random(shape, dtype=np.float32))


def random_points(seed, m, lo=-1.5, hi=1.5, frac_no_normal=0.25):
    """m shading points in [lo, hi]³ with unit normals, a share of them without a normal (n = 0)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(lo, hi, (m, 3))
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(rng.random((m, 1)) < frac_no_normal, 0.0, n)
    return jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32)


@jax.jit
def _all_pmfs(tree, P, Nn, from_node):
    lights = jnp.arange(tree.num_lights)
    return jax.vmap(lambda p, n: jax.vmap(lambda l: pmf(tree, p, n, l, from_node))(lights))(P, Nn)


@jax.jit
def _sampled(tree, P, Nn, U, from_node):
    return jax.vmap(lambda p, n, u: jax.vmap(lambda ui: sample(tree, p, n, ui, from_node))(u))(P, Nn, U)


@jax.jit
def _pmf_of(tree, P, Nn, L):
    return jax.vmap(lambda p, n, l: jax.vmap(lambda li: pmf(tree, p, n, li))(l))(P, Nn, L)


@jax.jit
def _node_importances(tree, P, Nn):
    nodes = jnp.arange(tree.num_nodes)
    return jax.vmap(lambda p, n: jax.vmap(lambda k: node_importance(tree, k, p, n))(nodes))(P, Nn)


def all_pmfs(tree, P, Nn, from_node=0):
    """(m, N) pmf of every light at every point (trees are arguments, so compilations are shared)."""
    return _all_pmfs(tree, P, Nn, jnp.int32(from_node))


def sampled(tree, P, Nn, U, from_node=0):
    """(light, pmf), each (m, k), for k uniforms per point."""
    return _sampled(tree, P, Nn, U, jnp.int32(from_node))


def check_tree(tree, lights):
    """Structural invariants of a built tree (docs/design.md §3 layout)."""
    t = {k: np.asarray(getattr(tree, k)) for k in ("lo", "hi", "w", "theta_o", "phi", "begin", "end",
                                                  "second_or_light", "parent", "depth", "right_turns", "perm",
                                                  "inv_perm", "leaf_of")}
    N, K = len(t["perm"]), len(t["phi"])
    assert K == 2 * N - 1
    assert (t["begin"][0], t["end"][0], t["parent"][0], t["depth"][0], t["right_turns"][0]) == (0, N, -1, 0, 0)
    assert (np.sort(t["perm"]) == np.arange(N)).all() and (t["inv_perm"][t["perm"]] == np.arange(N)).all()
    power = np.asarray(lights.power, np.float64)
    leaf = t["end"] - t["begin"] == 1
    assert leaf.sum() == N
    assert (t["second_or_light"][leaf] == t["perm"][t["begin"][leaf]]).all()
    assert (t["leaf_of"][t["second_or_light"][leaf]] == np.flatnonzero(leaf)).all()
    for i in np.flatnonzero(~leaf):
        b, e, a, s = t["begin"][i], t["end"][i], i + 1, t["second_or_light"][i]
        assert t["begin"][a] == b and t["end"][s] == e and t["end"][a] == t["begin"][s] and b < t["begin"][s] < e
        assert t["parent"][a] == t["parent"][s] == i and t["depth"][a] == t["depth"][s] == t["depth"][i] + 1
        assert t["right_turns"][a] == t["right_turns"][i] and t["right_turns"][s] == t["right_turns"][i] + 1
        members = t["leaf_of"][t["perm"][b:e]]
        assert (t["lo"][members] >= t["lo"][i]).all() and (t["hi"][members] <= t["hi"][i]).all()
        ang = np.arccos(np.clip(t["w"][members] @ t["w"][i], -1, 1))
        assert t["theta_o"][i] >= np.pi - 1e-5 or (ang + t["theta_o"][members] <= t["theta_o"][i] + 1e-4).all()
        np.testing.assert_allclose(t["phi"][i], power[t["perm"][b:e]].sum(), rtol=1e-4)


# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def mixed():
    """48 one-sided + 8 two-sided triangles, 4 spheres, one zero-power triangle."""
    tri = random_triangles(57, seed=3, size=0.15)
    L = np.ones((61, 3))
    L[5] = 0.0  # zero power
    L[:20] *= np.random.default_rng(1).uniform(0.1, 10.0, (20, 1))
    two = np.r_[np.zeros(48, bool), np.ones(9, bool), np.zeros(4, bool)]
    sph = [((0.5, 0.5, 0.5), 0.1), ((-0.5, 0.2, 0.1), 0.05), ((0.0, -0.7, 0.3), 0.2), ((0.9, 0.9, -0.9), 0.02)]
    lights = make_lights(tri, L, two, spheres=sph)
    return lights, build_light_tree(lights)


@pytest.fixture(scope="module")
def points():
    return random_points(7, 48)


# ---------------------------------------------------------------- build

def test_tree_invariants(mixed):
    lights, tree = mixed
    check_tree(tree, lights)


@pytest.mark.parametrize("n", [2, 3, 5, 13, 200])
def test_tree_invariants_sizes(n):
    lights = make_lights(random_triangles(n, seed=n))
    check_tree(build_light_tree(lights), lights)


def test_coincident_lights(points):
    tri = np.repeat(random_triangles(1, seed=2), 61, axis=0)  # 61 copies of one triangle
    lights = make_lights(tri)
    tree = build_light_tree(lights)
    check_tree(tree, lights)
    assert int(tree.depth.max()) <= 7  # the median split keeps it balanced (ceil(log2 61) = 6)
    P, Nn = points
    P = P.at[:3].set(jnp.asarray([tri[0, 0], tri[0].mean(0), tri[0, 1] + [0, 0, 1e-6]], jnp.float32))
    pm = np.asarray(all_pmfs(tree, P, Nn))
    assert np.isfinite(pm).all()
    np.testing.assert_allclose(pm.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(pm, 1 / 61, rtol=1e-5)  # identical lights: identical chances


def test_single_light():
    lights = make_lights(random_triangles(1))
    tree = build_light_tree(lights)
    assert tree.num_nodes == 1 and int(tree.second_or_light[0]) == 0
    l, pr = sample(tree, jnp.array([0.0, 0.0, 3.0]), jnp.array([0.0, 0.0, -1.0]), 0.7)
    assert int(l) == 0 and float(pr) == 1.0
    assert float(pmf(tree, jnp.array([0.0, 0.0, 3.0]), jnp.zeros(3), 0)) == 1.0


def test_empty_table_raises():
    with pytest.raises(ValueError, match="no lights"):
        build_light_tree(make_lights(np.zeros((0, 3, 3))))


# ---------------------------------------------------------------- importance

def test_importance_d2_clamp_is_squared():
    # A box of half-diagonal r; at its centre d² is clamped to r² (not to r), and x is inside the
    # bounds, so every cosine factor is 1: I = φ / r².
    lo, hi = jnp.array([-1.0, -1.0, -1.0]), jnp.array([1.0, 1.0, 1.0])
    r2 = 3.0
    I = importance(lo, hi, jnp.array([0.0, 0.0, 1.0]), jnp.float32(0.0), jnp.float32(np.pi / 2),
                   jnp.float32(5.0), jnp.asarray(False), jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(float(I), 5.0 / r2, rtol=1e-6)
    # Far away it is the plain inverse square law (cosines 1 on the axis).
    far = importance(lo * 1e-3, hi * 1e-3, jnp.array([0.0, 0.0, 1.0]), jnp.float32(0.0), jnp.float32(np.pi / 2),
                     jnp.float32(5.0), jnp.asarray(False), jnp.array([0.0, 0.0, 10.0]), jnp.zeros(3))
    np.testing.assert_allclose(float(far), 5.0 / 100.0, rtol=1e-3)


def test_importance_cone():
    lo, hi = jnp.array([-0.1, -0.1, 0.0]), jnp.array([0.1, 0.1, 0.0])
    args = (jnp.array([0.0, 0.0, 1.0]), jnp.float32(0.0), jnp.float32(np.pi / 2), jnp.float32(1.0))
    front = importance(lo, hi, *args, jnp.asarray(False), jnp.array([0.0, 0.0, 1.0]), jnp.zeros(3))
    back = importance(lo, hi, *args, jnp.asarray(False), jnp.array([0.0, 0.0, -1.0]), jnp.zeros(3))
    back2 = importance(lo, hi, *args, jnp.asarray(True), jnp.array([0.0, 0.0, -1.0]), jnp.zeros(3))
    assert float(front) > 0 and float(back) == 0.0 and float(back2) == pytest.approx(float(front))
    # Receiver facing away along the tangent plane: cos(θ_i − θ_b) > 0 only through θ_b.
    side = importance(lo, hi, *args, jnp.asarray(False), jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
    assert 0 < float(side) < float(front)


@pytest.mark.parametrize("radiance", [1e-8, 1.0, 1e8])
def test_extremes_finite_and_normalised(radiance):
    rng = np.random.default_rng(0)
    tri = np.concatenate([
        random_triangles(37, seed=1, size=0.05),
        np.repeat(random_triangles(1, seed=9, size=0.05), 10, axis=0),  # 10 coincident lights
        # Edge-on: flat lights in the plane z = 0.3, seen from points in that plane.
        np.array([[[x, 0.0, 0.3], [x + 0.1, 0.0, 0.3], [x, 0.1, 0.3]] for x in np.linspace(-1, 1, 10)]),
        1e-4 * rng.normal(size=(4, 3, 3)),  # tiny lights around the origin
    ])
    lights = make_lights(tri, L=radiance)
    tree = build_light_tree(lights)
    P, Nn = random_points(1, 40)
    special = jnp.array([[0.0, 0.0, 0.0], [0.5, 0.05, 0.3], [-2.0, 0.0, 0.3], [3.0, 0.0, 0.3],
                         np.asarray(tri[0, 0]), np.asarray(tri[0].mean(0)), np.asarray(tri[25].mean(0)),
                         [1e-5, 0.0, 0.0]], jnp.float32)
    P = jnp.concatenate([P, special])
    Nn = jnp.concatenate([Nn, jnp.tile(jnp.array([0.0, 0.0, 1.0]), (len(special), 1))])
    pm = all_pmfs(tree, P, Nn)
    assert np.isfinite(np.asarray(pm)).all()
    np.testing.assert_allclose(np.asarray(pm.sum(1)), 1.0, atol=2e-5)
    imps = _node_importances(tree, P, Nn)
    assert np.isfinite(np.asarray(imps)).all() and (np.asarray(imps) >= 0).all()
    U = uniforms(2, (len(P), 64))
    ls, ps = sampled(tree, P, Nn, U)
    assert np.isfinite(np.asarray(ps)).all() and (np.asarray(ps) > 0).all()
    np.testing.assert_allclose(np.asarray(ps), np.asarray(jnp.take_along_axis(pm, ls, 1)), rtol=1e-5)


def test_all_zero_importance_falls_back_to_power():
    # One-sided lights in z = 0 facing +z; x below them, outside every emission cone.
    tri = random_triangles(61, seed=4, size=0.1) * [1, 1, 0]
    tri = np.where((np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] < 0)[:, None, None],
                   tri[:, [0, 2, 1]], tri)
    lights = make_lights(tri, L=np.random.default_rng(0).uniform(0.5, 2.0, (61, 3)))
    tree = build_light_tree(lights)
    p, n = jnp.tile(jnp.array([0.1, 0.2, -10.0]), (48, 1)), jnp.tile(jnp.array([0.0, 0.0, 1.0]), (48, 1))
    assert float(node_importance(tree, 0, p[0], n[0])) == 0.0
    pm = np.asarray(all_pmfs(tree, p, n))[0]
    power = np.asarray(lights.power, np.float64)
    g = UNIFORM_MIX  # the root's uniform share
    np.testing.assert_allclose(pm, (1 - g) * power / power.sum() + g / 61, rtol=1e-4)
    dark = make_lights(tri, L=0.0)  # no power either: uniform over the lights
    np.testing.assert_allclose(np.asarray(all_pmfs(build_light_tree(dark), p, n))[0], 1 / 61, rtol=1e-5)


# ---------------------------------------------------------------- sample / pmf

def test_pmf_sums_to_one_and_matches_sample(mixed, points):
    _, tree = mixed
    P, Nn = points
    pm = all_pmfs(tree, P, Nn)
    np.testing.assert_allclose(np.asarray(pm.sum(1)), 1.0, atol=1e-5)
    assert float(pm[:, 5].max()) == 0.0  # the zero-power light is never chosen
    U = uniforms(3, (P.shape[0], 64))
    ls, ps = sampled(tree, P, Nn, U)
    np.testing.assert_allclose(np.asarray(ps), np.asarray(jnp.take_along_axis(pm, ls, 1)), rtol=1e-5)
    # u at the ends of [0, 1) stays valid.
    ends = jnp.tile(jnp.array([0.0, 1.0 - 2**-24, 1.0, 0.5]), (P.shape[0], 1))
    le, pe = sampled(tree, P, Nn, ends)
    assert (np.asarray(pe) > 0).all() and ((np.asarray(le) >= 0) & (np.asarray(le) < tree.num_lights)).all()


def test_chi_square(mixed, points):
    _, tree = mixed
    P, Nn = points
    n_samples = 100_000
    ls, _ = sampled(tree, P[:3], Nn[:3], uniforms(100, (3, n_samples)))  # three shading points
    pm = np.asarray(all_pmfs(tree, P, Nn), np.float64)
    for j in range(3):
        counts = np.bincount(np.asarray(ls[j]), minlength=tree.num_lights)
        expected = pm[j] * n_samples
        assert counts[expected == 0].sum() == 0
        assert chi2_pvalue(counts, expected) > 1e-3


def test_sample_from_subtree(mixed, points):
    _, tree = mixed
    P, Nn = points
    begin, end = np.asarray(tree.begin), np.asarray(tree.end)
    inner = np.flatnonzero(end - begin > 1)
    for node in (int(inner[1]), int(np.asarray(tree.second_or_light)[0]), int(inner[-1])):
        pm = np.asarray(all_pmfs(tree, P, Nn, from_node=node))
        inside = np.zeros(tree.num_lights, bool)
        inside[np.asarray(tree.perm)[begin[node]:end[node]]] = True
        np.testing.assert_allclose(pm[:, inside].sum(1), 1.0, atol=1e-5)
        assert pm[:, ~inside].max() == 0.0
        U = uniforms(node, (48, 64))
        ls, ps = sampled(tree, P, Nn, U, from_node=node)
        assert inside[np.asarray(ls)].all()
        np.testing.assert_allclose(np.asarray(ps), np.take_along_axis(pm, np.asarray(ls), 1), rtol=1e-5)


def test_float64_matches_float32(mixed, points):
    lights, tree = mixed
    P, Nn = points
    pm32 = np.asarray(all_pmfs(tree, P[:8], Nn[:8]))
    with jax.enable_x64(True):
        l64 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating)
                                     else x, lights)
        tree64 = build_light_tree(l64)
        assert tree64.phi.dtype == jnp.float64
        pm64 = np.asarray(all_pmfs(tree64, P[:8].astype(jnp.float64), Nn[:8].astype(jnp.float64)))
    np.testing.assert_allclose(pm64, pm32, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(pm64.sum(1), 1.0, atol=1e-12)


def test_hundred_thousand_lights():
    lights = make_lights(random_triangles(100_000, seed=5, size=0.003))
    t0 = time.perf_counter()
    tree = build_light_tree(lights)
    build_s = time.perf_counter() - t0
    assert build_s < 60, build_s  # typically 2-4 s on 2 shared cores
    assert int(tree.depth.max()) < 64
    P, Nn = random_points(4, 4)
    U = uniforms(5, (4, 8))
    ls, ps = sampled(tree, P, Nn, U)
    np.testing.assert_allclose(np.asarray(ps), np.asarray(_pmf_of(tree, P, Nn, ls)), rtol=1e-5)
    assert np.isfinite(np.asarray(ps)).all() and (np.asarray(ps) > 0).all()


# ---------------------------------------------------------------- the tree does not starve a light that contributes

def cosine_integrals(x, n, tri):
    """∫ cos⁺θ_x dω over each triangle tri (N, 3, 3) seen from x with unit normal n (float64): the
    triangle clipped to n·(y − x) ≥ 0, then Lambert's polygon formula ½ |Σ_edges Θ_e n·γ_e| (exact;
    checked against area sampling in benchmarks/tree_bound.py, which has the same oracle)."""
    U = tri - x
    s = U @ n
    pts, keep = [], []
    for i in range(3):
        a, b, sa, sb = U[:, i], U[:, (i + 1) % 3], s[:, i], s[:, (i + 1) % 3]
        t = sa / np.where(sa != sb, sa - sb, 1.0)
        pts += [a, a + t[:, None] * (b - a)]
        keep += [sa >= 0, (sa >= 0) != (sb >= 0)]
    P, M = np.stack(pts, 1), np.stack(keep, 1)
    order = np.argsort(~M, axis=1, kind="stable")
    P, M = np.take_along_axis(P, order[..., None], 1), np.take_along_axis(M, order, 1)
    last = np.maximum(M.sum(1) - 1, 0)
    P = np.where(M[..., None], P, np.take_along_axis(P, last[:, None, None], 1))
    idx = np.arange(P.shape[1])
    Q = np.where((idx == last[:, None])[..., None], P[:, :1], np.where((idx < last[:, None])[..., None],
                                                                         np.roll(P, -1, axis=1), P))
    cr = np.cross(P, Q)
    cn = np.linalg.norm(cr, axis=-1)
    th = np.arctan2(cn, np.einsum("...i,...i->...", P, Q))
    e = np.where(cn > 0, th * (cr @ n) / np.where(cn > 0, cn, 1.0), 0.0).sum(1)
    return np.where(M.sum(1) >= 3, 0.5 * np.abs(e), 0.0)


def test_cosine_oracle_against_area_sampling():
    rng = np.random.default_rng(11)
    T = rng.normal(size=(1, 3, 3))
    nl = np.cross(T[0, 1] - T[0, 0], T[0, 2] - T[0, 0])
    A = 0.5 * np.linalg.norm(nl)
    nl /= 2 * A
    for x in (rng.normal(size=3), T[0].mean(0) + 0.05 * rng.normal(size=3)):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        u = rng.random((400_000, 2))
        su = np.sqrt(u[:, 0])
        y = (1 - su)[:, None] * T[0, 0] + (u[:, 1] * su)[:, None] * T[0, 1] + (su * (1 - u[:, 1]))[:, None] * T[0, 2]
        v = y - x
        d2 = (v * v).sum(1)
        w = v / np.sqrt(d2)[:, None]
        f = np.maximum(w @ n, 0) * np.abs(w @ nl) / d2 * A
        assert abs(cosine_integrals(x, n, T)[0] - f.mean()) < 5 * f.std() / np.sqrt(len(f)) + 1e-9


def _panel_scene():
    """A lamp panel (12 x 12 quads of one-sided triangles facing down, z = 1), a wall panel
    perpendicular to it (facing +x, touching its edge), a few two-sided triangles and random
    one-sided triangles around: receivers touching, beside and in the plane of both panels."""
    g = np.linspace(-0.3, 0.3, 13)
    quads = []
    for i in range(12):
        for j in range(12):
            a, b, c, d = ([g[i], g[j], 1.0], [g[i + 1], g[j], 1.0], [g[i + 1], g[j + 1], 1.0], [g[i], g[j + 1], 1.0])
            quads += [[a, c, b], [a, d, c]]                                  # normal -z
    ceil = np.array(quads)
    wall = ceil[::4, :, [2, 0, 1]] * [1, 1, 1] + [-1.3, 0.0, 0.0]           # x = -0.3, in y-z
    wall = np.where((np.cross(wall[:, 1] - wall[:, 0], wall[:, 2] - wall[:, 0])[:, 0] < 0)[:, None, None],
                    wall[:, [0, 2, 1]], wall)                               # normal +x
    rnd = random_triangles(40, seed=21, size=0.1)
    two = np.zeros(len(ceil) + len(wall) + len(rnd) + 2, bool)
    two[-10:-2] = True
    # A bright lamp (one quad facing +z, at z = -0.6 under the panel): a point behind it or in its
    # plane is inside its bounding sphere, where the importance's cosines are all 1 (I = φ / r²).
    lamp = np.array([[[-0.2, -0.2, -0.6], [0.2, -0.2, -0.6], [0.2, 0.2, -0.6]],
                     [[-0.2, -0.2, -0.6], [0.2, 0.2, -0.6], [-0.2, 0.2, -0.6]]])
    tri = np.concatenate([ceil, wall, rnd, lamp])
    L = np.ones(len(tri))
    L[len(ceil):len(ceil) + len(wall)] = 3.0
    L[-2:] = 1000.0
    return tri, two, make_lights(tri, np.repeat(L[:, None], 3, 1), two)


def _near_points(tri, m, seed):
    """m points around the emitters: in front of / touching a triangle (h from 1e-5 to 3), beside it
    in and near its plane, behind it; normals facing it, edge-on to it and random."""
    rng = np.random.default_rng(seed)
    ax = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    X, Nn = [], []
    for k in range(m):
        j = rng.integers(len(tri))
        a = ax[j]
        y = rng.dirichlet([1, 1, 1]) @ tri[j] if k % 3 else tri[j, k % 3 + rng.integers(2)]
        t = np.cross(a, rng.normal(size=3))
        t /= np.linalg.norm(t)
        h = 10.0 ** rng.uniform(-5, 0.5)
        x = [y + h * a, y + 10.0 ** rng.uniform(-4, 0) * t + rng.choice([0.0, 1e-3 * h, h]) * a,
             y - 1e-2 * h * a + rng.uniform(0, 0.5) * t][k % 3]
        r = rng.random()
        nn = -a if r < 0.35 else np.cross(a, t) if r < 0.65 else rng.normal(size=3)
        X.append(x), Nn.append(nn / np.linalg.norm(nn))
    return np.array(X), np.array(Nn)


def test_no_light_that_contributes_is_starved():
    """For every shading point and every light with unoccluded contribution c(l) > 0 (BSDF 1:
    c(l) = L_l ∫_l cos⁺θ_x cos θ_y / r² dA, exact), p(l) · Σ_k c(k) ≥ C · c(l) with C = γ / N.

    Why C = γ / N: the root's uniform share γ (`UNIFORM_MIX`) gives every light p(l) ≥ γ / N, and
    Σ_k c(k) ≥ c(l). The importance itself gives no such bound (it is a heuristic: from inside a
    node's bounding sphere every cosine factor is 1 and d² is r², so a node whose emitters face
    away from x or are edge-on to it can outweigh one that lights x by any factor). The ratio
    R(l) = p(l) Σc / c(l) is checked against C for a one-sided receiver (cos⁺, an opaque surface)
    and a two-sided one (|cos|, as the importance assumes), and p > 0 wherever c > 0. Points: 160
    near, touching, beside and in the plane of the emitters, 32 behind and in the plane of a bright
    lamp (inside its bounding sphere, the case that starved the other lights).
    """
    tri, two, lights = _panel_scene()
    tree = build_light_tree(lights)
    N = len(tri)
    X, Nn = _near_points(tri, 160, seed=5)
    # Behind and in the plane of the lamp, inside its bounding sphere (r = 0.28): lit by the panels.
    rng = np.random.default_rng(6)
    Xl = np.c_[rng.uniform(-0.3, 0.3, (32, 2)), -0.6 - rng.choice([0.0, 1e-4, 1e-2, 0.1], 32)]
    Nl = np.c_[0.3 * rng.normal(size=(32, 2)), np.ones(32)]
    X, Nn = np.r_[X, Xl], np.r_[Nn, Nl / np.linalg.norm(Nl, axis=1, keepdims=True)]
    ax = np.asarray(lights.axis, np.float64)
    Lb = np.asarray(lights.L, np.float64).mean(1)
    pm = np.asarray(all_pmfs(tree, jnp.asarray(X, jnp.float32), jnp.asarray(Nn, jnp.float32)), np.float64)
    assert np.isfinite(pm).all()
    np.testing.assert_allclose(pm.sum(1), 1.0, atol=2e-5)
    C_bound = UNIFORM_MIX / N
    worst = {}
    for two_recv in (False, True):
        Rmin = np.inf
        for x, n, p in zip(X, Nn, pm):
            e = cosine_integrals(x, n, tri) + (cosine_integrals(x, -n, tri) if two_recv else 0.0)
            front = np.einsum("ij,ij->i", x - tri[:, 0], ax) > 0
            c = np.where(front | two, e, 0.0) * Lb
            live = c > 0
            if not live.any():
                continue
            assert (p[live] > 0).all()
            R = p[live] * c.sum() / c[live]
            assert R.min() >= C_bound * (1 - 1e-4), (R.min(), C_bound)
            Rmin = min(Rmin, R.min())
        worst[two_recv] = Rmin
    # Without the uniform share (the tree before it) the lamp's points gave min R = 7.2e-6 < C
    # (one-sided receiver); with it, 8.5e-5 here: the bound is what holds there, not the importance.
    assert np.isfinite(list(worst.values())).all()
    # Sampling agrees with the pmf at these points too (the uniform branch walks to its pick).
    U = uniforms(8, (len(X), 64))
    ls, ps = sampled(tree, jnp.asarray(X, jnp.float32), jnp.asarray(Nn, jnp.float32), U)
    np.testing.assert_allclose(np.asarray(ps), np.take_along_axis(pm, np.asarray(ls), 1), rtol=1e-5)


def test_uniform_share_and_child_floor():
    """The root mixes γ of uniform selection in, a subtree none; a child whose importance is tiny
    but > 0 keeps probability ≥ δ (in float32 1 − P(a) would round to 0)."""
    tri = np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]],      # faces x: bright and near
                    [[50.0, 0.0, 1.0], [50.0, 1e-3, 1.0], [50.001, 0.0, 1.0]]])  # tiny and far
    tri[0] = tri[0][[0, 2, 1]]                                                  # normal -z
    lights = make_lights(tri, L=np.array([[1.0] * 3, [1e-6] * 3]))
    tree = build_light_tree(lights)
    x, n = jnp.array([0.2, 0.2, 0.99]), jnp.array([0.0, 0.0, 1.0])
    Ia, Ib = (float(node_importance(tree, k, x, n)) for k in (1, 2))
    assert 0 < min(Ia, Ib) / max(Ia, Ib) < 1e-9
    pm = np.asarray(all_pmfs(tree, x[None], n[None]))[0]
    small = int(np.argmin(pm))
    np.testing.assert_allclose(pm[small], (1 - UNIFORM_MIX) * MIN_CHILD_PROB + UNIFORM_MIX / 2, rtol=1e-4)
    U = uniforms(9, (1, 20000))
    ls, ps = sampled(tree, x[None], n[None], U)
    frac = float(np.mean(np.asarray(ls) == small))
    assert abs(frac - pm[small]) < 5 * np.sqrt(pm[small] / 20000)
