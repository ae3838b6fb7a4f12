"""Host BVH build: structure invariants on edge cases (empty, single, degenerate, coincident)."""

from __future__ import annotations

import numpy as np
import pytest

from jaxmcv.geometry._bvh import EMPTY, L, NO_PRIM, W, _binary_sah, build_bvh


def _leaves(bvh):
    """(start, count) of every leaf reachable from the root, and the wide depth."""
    child = np.asarray(bvh.child)
    root = int(bvh.root)
    out, depth, frontier = [], 0, [root]
    while frontier:
        depth += 1
        nxt = []
        for c in frontier:
            if c >= 0:
                nxt += [int(k) for k in child[c]]
            elif c != EMPTY:
                out.append(((-(c + 1)) >> 4, (-(c + 1)) & 15))
        frontier = nxt
    return out, depth


def _check(bvh, V):
    T = V.shape[0]
    leaves, _ = _leaves(bvh)
    tri, prim = np.asarray(bvh.tri), np.asarray(bvh.prim)  # (NL, 9, 4), (NL, 4)
    assert sorted(j for j, _ in leaves) == list(range(tri.shape[0])), "one tile per leaf"
    assert all(1 <= n <= L for _, n in leaves)
    ids = np.concatenate([prim[j, :n] for j, n in leaves]) if leaves else np.zeros(0, int)
    assert sorted(ids.tolist()) == list(range(T)), "every triangle in exactly one leaf"
    for j, n in leaves:
        np.testing.assert_array_equal(tri[j, :, :n].T.reshape(n, 3, 3), V[prim[j, :n]])
        assert np.all(np.isnan(tri[j, :, n:])) and np.all(prim[j, n:] == NO_PRIM)
    # every child box contains its subtree's triangles (boxes are padded outwards)
    boxes, child = np.asarray(bvh.boxes), np.asarray(bvh.child)

    def span(c):  # vertex columns (tile, lane) of a subtree, as (k, 9) rows
        if c >= 0:
            return np.concatenate([span(int(k)) for k in child[c] if k != EMPTY])
        j, n = (-(c + 1)) >> 4, (-(c + 1)) & 15
        return tri[j, :, :n].T

    for i in range(boxes.shape[0]):
        for j in range(W):
            c = int(child[i, j])
            if c == EMPTY:
                assert np.all(boxes[i, :3, j] == np.inf) and np.all(boxes[i, 3:, j] == -np.inf)
                continue
            pts = span(c).reshape(-1, 3)
            assert np.all(boxes[i, :3, j] <= pts.min(0)) and np.all(boxes[i, 3:, j] >= pts.max(0))


def test_empty_and_single():
    b0 = build_bvh(np.zeros((0, 3, 3), np.float32))
    assert b0.num_triangles == 0 and int(b0.root) == EMPTY
    V = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32)
    b1 = build_bvh(V)
    assert int(b1.root) < 0  # a single leaf
    _check(b1, V)


@pytest.mark.parametrize("T", [2, 4, 5, 17, 300])
def test_random_soups(T):
    V = np.random.default_rng(T).random((T, 3, 3)).astype(np.float32)
    b = build_bvh(V)
    _check(b, V)
    assert b.stack >= (W - 1) * (_leaves(b)[1] - 1) + W


def test_degenerate_and_coincident():
    rng = np.random.default_rng(0)
    same = np.repeat(rng.random((1, 3, 3)), 40, 0)  # 40 copies: coincident centroids
    point = np.zeros((9, 3, 3))  # zero-area points
    line = np.stack([np.zeros(3), np.ones(3), 2 * np.ones(3)])[None].repeat(7, 0)  # collinear
    flat = rng.random((30, 3, 3))
    flat[..., 2] = 0.5  # all in one plane: zero extent along z
    V = np.concatenate([same, point, line, flat]).astype(np.float32)
    b = build_bvh(V)
    _check(b, V)
    _check(build_bvh(same.astype(np.float32)), same.astype(np.float32))


def test_sah_prefers_separating_split():
    # two far-apart clusters: the root split separates them
    rng = np.random.default_rng(1)
    a, b = rng.random((50, 3, 3)), rng.random((50, 3, 3)) + 100
    V = np.concatenate([a, b])
    lo, hi = V.min(1), V.max(1)
    nlo, nhi, left, right, start, count, perm = _binary_sah(lo, hi, 4)
    kids = perm[start[left[0]]:start[left[0]] + 50]
    assert np.all(kids < 50) or np.all(kids >= 50)


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        build_bvh(np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError):
        build_bvh(np.full((2, 3, 3), np.nan, np.float32))
