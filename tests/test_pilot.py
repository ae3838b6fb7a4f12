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
    order, rows = choose_order(scene, jaxmcv.MCV(), key=jax.random.key(1), pilot_spp=32, orders=(0, 1))
    assert [r.order for r in rows] == [0, 1]
    assert all(math.isfinite(r.relvar) and r.relvar > 0 and r.seconds > 0 for r in rows)
    assert all(r.cost == pytest.approx(r.relvar * r.seconds) for r in rows)
    assert order == pick(rows)


@pytest.mark.parametrize("orders", [(), (7,), (1.5,), (True,)])
def test_bad_orders(orders):
    scene = jaxmcv.load_scene("lit-plane:lights=2", resolution=(2, 2))
    with pytest.raises(ValueError, match="orders"):
        choose_order(scene, jaxmcv.MCV(), key=jax.random.key(0), orders=orders)
