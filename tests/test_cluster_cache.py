"""MCV's cluster cache (`_prepass.ClusterCache`, kept by `MCV.prepare`): a render that takes its
clusters from the pre-pass gives exactly the image of one that cuts the light tree again; it is
read only while it is current (same threshold, rep-point hits and light tree), and `replace`
keeps it only for changes that cannot alter the clusters.

Oracle: the same estimator with its cache dropped (the render's own cuts, as before the cache). A
cache "poisoned" with one root cluster per pixel shows which path a render took: its pixels
report one cluster when the cache is read, their own counts when it is not.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import MCV

SPP = 16
KEY = jax.random.key(7)


@pytest.fixture(scope="module")
def scene():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=2", resolution=(8, 8))


@pytest.fixture(scope="module")
def mcv(scene):
    return MCV(sampler="independent").prepare(scene)


def uncached(est):
    out = est.replace(prepared_for=est.prepared_for)   # a given prepared_for drops the cache
    assert out.cache is None and out.max_clusters == est.max_clusters
    return out


def poisoned(est):
    """The cache with every pixel's clusters replaced by the root alone (still a partition)."""
    nodes = jnp.full_like(est.cache.nodes, -1).at[:, 0].set(0)
    return eqx.tree_at(lambda e: e.cache.nodes, est, nodes)


def render(scene, est):
    return jaxmcv.render(scene, est, spp=SPP, key=KEY)


def same(a, b):
    np.testing.assert_array_equal(np.asarray(a.rgb), np.asarray(b.rgb))
    np.testing.assert_array_equal(np.asarray(a.variance), np.asarray(b.variance))
    for k in a.stats:
        np.testing.assert_array_equal(np.asarray(a.stats[k]), np.asarray(b.stats[k]), err_msg=k)


def test_prepare_keeps_the_image_clusters(scene, mcv):
    W, H = scene.resolution
    assert mcv.cache is not None and mcv.cache.nodes.shape == (W * H, mcv.max_clusters)
    counts = np.sum(np.asarray(mcv.cache.nodes) >= 0, axis=1)
    assert counts.max() == mcv.max_clusters and counts.min() >= 1


@pytest.mark.parametrize("kw", [{}, dict(allocation="random", solver="ls", cross_fit=True)])   # the clusters feed
# the allocation and the fits alike: one default and one far from it (each is two programs to compile)
def test_cached_render_is_the_uncached_one(scene, kw):
    est = MCV(**{"sampler": "independent", **kw}).prepare(scene)
    same(render(scene, est), render(scene, uncached(est)))


def test_the_cache_is_read_while_current(scene, mcv):
    got = render(scene, poisoned(mcv))
    assert np.all(np.asarray(got.stats["num_clusters"]) == 1)


def test_a_changed_threshold_recomputes(scene, mcv):
    th = jnp.asarray(0.1, mcv.threshold.dtype)
    want = render(scene, eqx.tree_at(lambda e: e.threshold, uncached(mcv), th))
    got = render(scene, eqx.tree_at(lambda e: e.threshold, poisoned(mcv), th))
    same(got, want)
    assert np.asarray(got.stats["num_clusters"]).max() > 1


def test_a_moved_camera_recomputes(scene, mcv):
    """A scene changed behind its identity (same source, resolution and lights): the rep points hit
    elsewhere, so the poisoned cache is not read."""
    moved = eqx.tree_at(lambda s: s.camera.camera_to_world, scene,
                        scene.camera.camera_to_world.at[0, 3].add(0.05))
    same(render(moved, poisoned(mcv)), render(moved, uncached(mcv)))


def test_changed_lights_recompute(scene, mcv):
    dimmed = eqx.tree_at(lambda s: s.light_tree.phi, scene, scene.light_tree.phi.at[3].mul(0.5))
    same(render(dimmed, poisoned(mcv)), render(dimmed, uncached(mcv)))


def test_replace_keeps_the_cache_only_where_clusters_cannot_change(scene, mcv):
    assert mcv.replace(floor=0.1, importance_power=2.0, lr=0.05, sampler="stratified").cache is mcv.cache
    for change in (dict(max_cut=8), dict(rep_points=4), dict(max_clusters=3), dict(per_light_max=100)):
        assert mcv.replace(**change).cache is None, change
    assert mcv.with_max_clusters(None).cache is None


def test_no_cache_where_pixels_merge(scene, mcv):
    capped = MCV(sampler="independent").prepare(scene, spp=12)     # budget_clusters(12) = 4 < the image's need
    assert capped.max_clusters < mcv.max_clusters and capped.cache is None
    assert MCV(per_light_max=64, sampler="independent").prepare(scene).cache is None     # per-light regime: no cuts


def test_gradients_match_without_the_cache(scene, mcv):
    """d/d(floor, importance_power) of the cluster weights as `jaxmcv.tune` differentiates them
    (`progressive._init_image` unrefused; a render refuses these gradients): the weights are
    computed from the rep points either way, so the cache leaves the gradient unchanged."""
    from jaxmcv.progressive import _init_image

    W, H = scene.resolution

    def loss(x, est):
        e = eqx.tree_at(lambda m: (m.floor, m.importance_power), est, (x[0], x[1]))
        V = _init_image(scene, e, W * H, refuse=False)["V_eff"]
        return jnp.sum(V * jnp.arange(V.size, dtype=V.dtype).reshape(V.shape))   # a weighting: Σ V = 1 per pixel

    x = jnp.asarray([0.05, 1.0], jnp.float32)
    g = jax.jit(jax.grad(loss))(x, mcv)
    g0 = jax.jit(jax.grad(loss))(x, uncached(mcv))
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g) != 0)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(g0))


def test_a_sweep_keeps_the_cache_where_clusters_cannot_change(scene, mcv):
    """`jaxmcv.sweep` over static arguments: a combination that cannot change the clusters renders
    with the prepared cap and cache; one that can gets the cap and cache of its own pre-pass; a
    cap sized to a budget (pixels merge) gets no cache."""
    from jaxmcv._sweeping import _resolve, rebuild

    table = jaxmcv.sweep(scene, mcv, spp=4, keys=jax.random.split(KEY, 2), static={"order": [0]}, progress=False)
    est = table[0].estimator
    assert est.order == 0 and est.max_clusters == mcv.max_clusters and est.cache is mcv.cache
    reshaped = _resolve(scene, rebuild(mcv, keep_cap=True, max_cut=8), None, 4, False)
    want = MCV(max_cut=8, sampler="independent").prepare(scene)
    assert reshaped.max_clusters == want.max_clusters
    np.testing.assert_array_equal(np.asarray(reshaped.cache.nodes), np.asarray(want.cache.nodes))
    capped = MCV(sampler="independent").prepare(scene, spp=12)
    again = _resolve(scene, rebuild(capped, keep_cap=False, order=0), None, 12, True)
    want = MCV(order=0, sampler="independent").prepare(scene, spp=12)
    assert again.max_clusters == want.max_clusters < mcv.max_clusters and again.cache is None
