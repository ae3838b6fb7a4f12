"""Uniform and power selection (exhaustive pmf sums, sample/pmf agreement, chi-square) and light
cuts (partition of the lights, limits, error bound)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_light_tree import chi2_pvalue, make_lights, random_points, random_triangles, uniforms

from jaxmcv.lights import (build_light_tree, cut_slot, light_cut, node_importance, power_pmf, power_sample,
                           power_table, uniform_pmf, uniform_sample)


# ---------------------------------------------------------------- uniform

@pytest.mark.parametrize("num", [1, 7, 1000])
def test_uniform(num):
    u = uniforms(0, (50_000,))
    ls, ps = jax.jit(jax.vmap(lambda x: uniform_sample(num, x)))(u)
    assert ((np.asarray(ls) >= 0) & (np.asarray(ls) < num)).all()
    np.testing.assert_allclose(np.asarray(ps), 1 / num, rtol=1e-6)
    pm = jax.vmap(lambda l: uniform_pmf(num, l))(jnp.arange(-1, num + 1))
    np.testing.assert_allclose(float(pm[1:-1].sum()), 1.0, rtol=1e-5)
    assert float(pm[0]) == float(pm[-1]) == 0.0
    assert int(uniform_sample(num, jnp.float32(1.0 - 2**-24))[0]) == num - 1
    if num > 1:
        assert chi2_pvalue(np.bincount(np.asarray(ls), minlength=num), np.full(num, len(u) / num)) > 1e-3


# ---------------------------------------------------------------- power

@pytest.fixture(scope="module")
def powers():
    phi = np.random.default_rng(2).uniform(0.0, 3.0, 40)
    phi[[0, 7, 8, 39]] = 0.0  # zero-power lights, including the first and the last
    phi[3] = 1e-3
    return phi


def test_power_table_pmf(powers):
    table = power_table(jnp.asarray(powers, jnp.float32))
    pm = np.asarray(jax.vmap(lambda l: power_pmf(table, l))(jnp.arange(40)))
    np.testing.assert_allclose(pm.sum(), 1.0, atol=1e-6)
    np.testing.assert_allclose(pm, powers / powers.sum(), rtol=1e-4, atol=1e-7)
    assert (pm[powers == 0] == 0).all()
    assert float(power_pmf(table, -1)) == float(power_pmf(table, 40)) == 0.0


def test_power_sample_chi_square(powers):
    table = power_table(make_lights(random_triangles(3)).power)  # a Lights table works too
    assert table.num_lights == 3
    table = power_table(jnp.asarray(powers, jnp.float32))
    u = uniforms(1, (200_000,))
    ls, ps = jax.jit(jax.vmap(lambda x: power_sample(table, x)))(u)
    ls = np.asarray(ls)
    np.testing.assert_array_equal(np.asarray(ps), np.asarray(table.pmf)[ls])
    counts = np.bincount(ls, minlength=40)
    assert counts[powers == 0].sum() == 0
    assert chi2_pvalue(counts, np.asarray(table.pmf, np.float64) * len(u)) > 1e-3
    # The ends of [0, 1) land on positive-power lights.
    for x in (0.0, 1.0 - 2**-24, 1.0):
        l, p = power_sample(table, jnp.float32(x))
        assert powers[int(l)] > 0 and float(p) > 0


def test_power_all_zero_is_uniform():
    table = power_table(jnp.zeros(5))
    np.testing.assert_allclose(np.asarray(table.pmf), 0.2, rtol=1e-6)
    ls, ps = jax.vmap(lambda x: power_sample(table, x))(jnp.linspace(0, 0.999, 100))
    assert set(np.asarray(ls).tolist()) == set(range(5))
    np.testing.assert_allclose(np.asarray(ps), 0.2, rtol=1e-6)
    with pytest.raises(ValueError):
        power_table(jnp.zeros(0))


# ---------------------------------------------------------------- light cuts

@pytest.fixture(scope="module")
def cut_tree():
    lights = make_lights(random_triangles(300, seed=8, size=0.05, spread=2.0))
    return lights, build_light_tree(lights)


@functools.partial(jax.jit, static_argnames="max_cut")
def _cuts_jit(tree, P, Nn, max_cut, threshold):
    return jax.vmap(lambda p, n: light_cut(tree, p, n, max_cut, threshold))(P, Nn)


def _cuts(tree, P, Nn, max_cut, threshold):
    """Cuts at every point; threshold is traced here, so sweeping it shares one compilation."""
    return _cuts_jit(tree, P, Nn, max_cut, jnp.float32(threshold))


@jax.jit
def _importances(tree, nodes, p, n):
    return jax.vmap(lambda k: node_importance(tree, k, p, n))(nodes)


def _check_partition(tree, nodes, size):
    begin, end = np.asarray(tree.begin), np.asarray(tree.end)
    nodes = np.asarray(nodes)
    size = int(size)
    assert (nodes[:size] >= 0).all() and (nodes[size:] == -1).all()
    cover = np.zeros(tree.num_lights, np.int64)
    for k in nodes[:size]:
        cover[begin[k]:end[k]] += 1
    assert (cover == 1).all()


@pytest.mark.parametrize("max_cut,threshold", [(1, 0.0), (16, 0.0), (16, 0.003), (16, 0.03), (16, 0.2)])
def test_cut_is_partition(cut_tree, max_cut, threshold):
    _, tree = cut_tree
    P, Nn = random_points(3, 32, lo=-3.0, hi=3.0)
    cuts = _cuts(tree, P, Nn, max_cut, threshold)
    sizes = np.asarray(cuts.size)
    assert ((sizes >= 1) & (sizes <= max_cut)).all()
    parent, opened = np.asarray(tree.parent), np.asarray(cuts.opened)
    for j in range(len(P)):
        _check_partition(tree, cuts.nodes[j], sizes[j])
        # the split nodes: exactly the strict ancestors of the cut's nodes (NumPy walk), s − 1 of them
        anc = set()
        for k in np.asarray(cuts.nodes[j])[: sizes[j]]:
            while parent[k] >= 0:
                k = parent[k]
                anc.add(int(k))
        got = opened[j][opened[j] >= 0]
        assert len(got) == sizes[j] - 1 and set(got.tolist()) == anc
    imp, err = np.asarray(cuts.importance), np.asarray(cuts.error)
    assert np.isfinite(imp).all() and np.isfinite(err).all()
    assert ((err >= 0) & (err <= imp * (1 + 1e-6))).all()
    # Stored importances are the nodes' importances at that point.
    j = 0
    ref = _importances(tree, jnp.maximum(cuts.nodes[j], 0), P[j], Nn[j])
    np.testing.assert_allclose(imp[j, :sizes[j]], np.asarray(ref)[:sizes[j]], rtol=1e-6)
    if max_cut == 1:
        assert (np.asarray(cuts.nodes)[:, 0] == 0).all() and (sizes == 1).all()
    elif threshold == 0.0:
        assert (sizes == max_cut).all()  # 300 lights: always something left to split
    else:
        # Stopped early only once every error is within threshold · total importance.
        early = sizes < max_cut
        inner = np.asarray(tree.end - tree.begin)[np.maximum(np.asarray(cuts.nodes), 0)] > 1
        worst = np.where(inner & (np.asarray(cuts.nodes) >= 0), err, 0).max(1)
        assert (worst[early] <= threshold * imp.sum(1)[early] * (1 + 1e-5)).all()


def test_cut_threshold_monotone(cut_tree):
    _, tree = cut_tree
    P, Nn = random_points(4, 32, lo=-3.0, hi=3.0)
    sizes = [np.asarray(_cuts(tree, P, Nn, 16, t).size) for t in (0.3, 0.03, 0.003)]
    assert (sizes[0] <= sizes[1]).all() and (sizes[1] <= sizes[2]).all()


def test_unlimited_cut_gives_leaves():
    lights = make_lights(random_triangles(9, seed=1))
    tree = build_light_tree(lights)
    P, Nn = random_points(5, 32)
    cuts = _cuts(tree, P, Nn, 16, 0.0)
    leaves = set(np.flatnonzero(np.asarray(tree.end - tree.begin) == 1).tolist())
    for j in range(32):
        assert int(cuts.size[j]) == 9
        assert set(np.asarray(cuts.nodes[j, :9]).tolist()) == leaves
        assert (np.asarray(cuts.nodes[j, 9:]) == -1).all()


def test_cut_slot(cut_tree):
    _, tree = cut_tree
    P, Nn = random_points(6, 32, lo=-3.0, hi=3.0)
    cut = jax.tree_util.tree_map(lambda x: x[0], _cuts(tree, P, Nn, 16, 0.0))
    slots = np.asarray(jax.jit(jax.vmap(cut_slot, in_axes=(None, None, 0)))(tree, cut, jnp.arange(tree.num_lights)))
    begin, end = np.asarray(tree.begin), np.asarray(tree.end)
    pos = np.asarray(tree.inv_perm)
    nodes = np.asarray(cut.nodes)[slots]
    assert ((begin[nodes] <= pos) & (pos < end[nodes])).all()


def test_cut_single_light_and_bad_args():
    tree = build_light_tree(make_lights(random_triangles(1)))
    cut = light_cut(tree, jnp.ones(3), jnp.zeros(3), 4, 0.0)
    assert int(cut.size) == 1 and np.asarray(cut.nodes).tolist() == [0, -1, -1, -1]
    with pytest.raises(ValueError):
        light_cut(tree, jnp.ones(3), jnp.zeros(3), 0, 0.0)
    with pytest.raises(ValueError):
        light_cut(tree, jnp.ones(3), jnp.zeros(3), 4, -1.0)


def test_cut_extremes_finite():
    tri = np.concatenate([np.repeat(random_triangles(1, seed=3), 4, axis=0), random_triangles(5, seed=4)])
    for L in (1e-8, 1e8):
        tree = build_light_tree(make_lights(tri, L=L))
        P = jnp.concatenate([random_points(7, 30)[0], jnp.asarray(tri[:2, 0], jnp.float32)])
        cuts = _cuts(tree, P, jnp.zeros_like(P), 16, 0.01)
        assert np.isfinite(np.asarray(cuts.importance)).all() and np.isfinite(np.asarray(cuts.error)).all()
        for j in range(len(P)):
            _check_partition(tree, cuts.nodes[j], cuts.size[j])


def _error_bound_np(t_w, t_b, t_i, t_o, d2, r2, has_n):
    """The module doc's error bound with explicit angles (float64 NumPy), for imp = 1."""
    d, r = np.sqrt(d2), np.sqrt(r2)
    rho_d = (np.maximum(d - r, 0.0) / (d + r)) ** 2
    spread = t_o + t_b
    ce_hi, ce_lo = np.cos(np.maximum(t_w - spread, 0)), np.maximum(np.cos(np.minimum(t_w + spread, np.pi)), 0)
    ci_hi, ci_lo = np.cos(np.maximum(t_i - t_b, 0)), np.maximum(np.cos(np.minimum(t_i + t_b, np.pi)), 0)
    rho_e = np.where(ce_hi > 0, ce_lo / np.where(ce_hi > 0, ce_hi, 1), 1)
    rho_i = np.where(has_n, np.where(ci_hi > 0, ci_lo / np.where(ci_hi > 0, ci_hi, 1), 1), 1)
    return 1 - np.clip(rho_d * rho_e * rho_i, 0, 1)


def test_error_bound_matches_the_angle_formula():
    """`error_from_geometry` works on (cos, sin) pairs; against the angles of the module doc, over
    random geometry with the edge cases: x inside the bounding sphere (θ_b = π), sphere and
    two-sided cones (θ_o = π), axis-aligned and opposite directions (θ_w = 0, π), no normal.
    float32 pairs against float64 angles: 1e-5 absolute covers the inputs' rounding (measured
    max 1.1e-6)."""
    from jaxmcv.lights._cut import error_from_geometry
    from jaxmcv.lights._importance import NodeGeometry

    rng = np.random.default_rng(3)
    n = 50000
    t_w = np.where(rng.uniform(size=n) < 0.1, rng.choice([0.0, np.pi], n), rng.uniform(0, np.pi, n))
    t_b = np.where(rng.uniform(size=n) < 0.1, np.pi, rng.uniform(0, np.pi / 2, n))
    t_i = rng.uniform(0, np.pi / 2, n)
    t_o = rng.choice([0.0, 0.3, 1.0, np.pi / 2, 2.5, np.pi], n)
    d2, r2 = rng.uniform(0.01, 4, n), rng.uniform(0, 1, n)
    has_n = rng.uniform(size=n) < 0.9
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    g = NodeGeometry(f(np.maximum(d2, r2)), f(np.cos(t_w)), f(np.sin(t_w)), f(np.cos(t_b)), f(np.sin(t_b)),
                     f(np.cos(t_i)), f(np.sin(t_i)), jnp.asarray(has_n), f(r2), f(d2))
    got = np.asarray(jax.jit(error_from_geometry)(g, f(np.cos(t_o)), f(np.sin(t_o)), jnp.ones(n, jnp.float32)))
    # 1e-5: float32 inputs against float64 angles (measured max 1.1e-6; a wrong clamp is off by O(1))
    np.testing.assert_allclose(got, _error_bound_np(t_w, t_b, t_i, t_o, d2, r2, has_n), rtol=0, atol=1e-5)


def test_points_on_the_light_kinds_present_only():
    """`Lights.kinds` (set by the scene builder) makes `sample_point` compute only the kinds the
    table holds; the points and normals equal those of the all-kinds code (kinds=None) exactly,
    on a triangle-only scene and on one lit by spheres."""
    import dataclasses

    from jaxmcv import load_scene
    from jaxmcv.lights._points import sample_point
    from jaxmcv.model import SPHERE, TRIANGLE

    for lights, want in [(load_scene("cornell-box:lights=40", resolution=(4, 4)).lights, (TRIANGLE,)),
                         (load_scene("veach-mis", resolution=(4, 4)).lights, (SPHERE,))]:
        assert lights.kinds == want
        u = jax.random.uniform(jax.random.key(3), (512, 2))
        idx = jnp.arange(512, dtype=jnp.int32) % lights.kind.shape[0]
        run = jax.jit(jax.vmap(sample_point, in_axes=(None, 0, 0)))
        got, ref = run(lights, idx, u), run(dataclasses.replace(lights, kinds=None), idx, u)
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(r))
