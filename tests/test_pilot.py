"""The pilot-pass rule that chooses MCV's polynomial order per scene (jaxmcv.estimators._pilot)."""

from __future__ import annotations

import math

import jax
import pytest

import jaxmcv
from jaxmcv.pilot import PilotRow, choose_order, pick


def test_pick_lowest_cost_and_ties_go_to_the_lower_order():
    rows = [PilotRow(0, 1.0, 1.0, 1.0), PilotRow(1, 0.5, 1.5, 0.75), PilotRow(2, 0.4, 1.8, 0.72)]
    assert pick(rows, tolerance=0.0) == 2
    assert pick(rows, tolerance=0.05) == 1      # 0.75 <= 0.72 * 1.05: the cheaper model wins the tie
    assert pick(rows[:1]) == 0


def test_choose_order_measures_every_candidate():
    scene = jaxmcv.load_scene("lit-plane:lights=2", resolution=(4, 4))  # per-light regime: cheap to compile
    order, rows = choose_order(scene, jaxmcv.MCV(sampler="independent"), key=jax.random.key(1), pilot_spp=32, orders=(0, 1))
    assert [r.order for r in rows] == [0, 1]
    assert all(math.isfinite(r.relvar) and r.relvar > 0 and r.seconds > 0 for r in rows)
    assert all(r.cost == pytest.approx(r.relvar * r.seconds) for r in rows)
    assert order == pick(rows)


@pytest.mark.parametrize("orders", [(), (7,), (1.5,), (True,)])
def test_bad_orders(orders):
    scene = jaxmcv.load_scene("lit-plane:lights=2", resolution=(2, 2))
    with pytest.raises(ValueError, match="orders"):
        choose_order(scene, jaxmcv.MCV(sampler="independent"), key=jax.random.key(0), orders=orders)


def test_one_cluster_pre_pass_serves_every_order(monkeypatch):
    """The clusters do not depend on the order, so the pilot prepares the MCV once (one pre-pass)
    and every candidate renders with its cap and cluster cache. The renders are stubbed: what is
    counted is the pre-passes and what each candidate is given."""
    import numpy as np

    import jaxmcv.estimators._mcv as mcv_module
    import jaxmcv.pilot as pilot

    scene = jaxmcv.load_scene("cornell-box:lights=40", resolution=(4, 4))   # the light-tree regime
    passes, given = [], []
    real = mcv_module.prepare_clusters
    monkeypatch.setattr(mcv_module, "prepare_clusters", lambda *a: passes.append(1) or real(*a))

    def compile_render(scene, est, spp):
        given.append(est)
        out = type("E", (), {"rgb": jax.numpy.ones((4, 4, 3)), "variance": jax.numpy.full((4, 4, 3), 0.1)})
        return (lambda key: out), 0.0

    monkeypatch.setattr(pilot, "compile_render", compile_render)
    _, rows = choose_order(scene, jaxmcv.MCV(sampler="independent"), key=jax.random.key(1), pilot_spp=4, orders=(0, 1, 2))
    assert len(passes) == 1 and [e.order for e in given] == [0, 1, 2]
    first = given[0]
    assert first.cache is not None and all(e.cache is first.cache and e.cross_fit for e in given)
    assert all(e.max_clusters == first.max_clusters for e in given) and np.isfinite(rows[0].relvar)
