"""The Embree backend (jaxmcv.geometry._embree) against a float64 brute-force oracle.

Oracle: Möller–Trumbore in float64 over every ray-triangle pair, hits with t in (0, inf) for
closest and (0, tmax) for occlusion. Rays whose line passes within 1e-5 (world units) of an edge
of a triangle they cross, whose two nearest hits are within 1e-5 relative, or whose hit lies within
1e-5 relative of tmax are "ambiguous" and left out of the comparisons; of the rest, >= 99.9% must
pick the same triangle, with t within 1e-5 relative. The inputs are float32, so Embree's t carries
an absolute error of a few ulps of the coordinates (~1e-7 world units, more at grazing angles)
whatever t is: near the origin the bound is 1e-5 of the scene's extent instead, i.e.
|Δt|·|d| <= 1e-5 · max(t·|d|, extent).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmcv.geometry import _embree
from jaxmcv.scene import SceneInfo

requires_embree = pytest.mark.skipif(
    not _embree.available(), reason="embreex is not installed (pip install 'jaxmcv[embree]')")

EDGE_EPS = 1e-5
T_REL = 1e-5


class SoupScene(eqx.Module):
    """What the backend reads from a Scene: the triangles and the static info (with its handle)."""

    vertices: jax.Array
    info: SceneInfo = eqx.field(static=True)


def make_scene(vertices, register=True) -> SoupScene:
    v = np.asarray(vertices, np.float32).reshape(-1, 3, 3)
    handle = _embree.register(v) if register else -1
    info = SceneInfo(name="soup", source="test", warnings=(), bounds=((0.0,) * 3, (0.0,) * 3), handle=handle)
    return SoupScene(jnp.asarray(v), info)


def random_soup(rng, T, size=0.4):
    c = rng.uniform(-1, 1, (T, 1, 3))
    return (c + size * rng.normal(size=(T, 3, 3))).astype(np.float32)


def random_rays(rng, N):
    o = rng.uniform(-1.5, 1.5, (N, 3)).astype(np.float32)
    d = rng.normal(size=(N, 3)) * rng.uniform(0.1, 10.0, (N, 1))  # not unit length: t scales with 1/|d|
    return o, d.astype(np.float32)


def oracle(V, O, D, chunk=256):
    """All plane crossings: t (N, T), barycentrics b1, b2 (N, T), inside (N, T), edge distance (N, T)."""
    V = V.astype(np.float64)
    p0, e1, e2 = V[:, 0], V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]
    area2 = np.linalg.norm(np.cross(e1, e2), axis=-1)  # 2 · area
    edge_len = np.stack([np.linalg.norm(V[:, 2] - V[:, 1], axis=-1), np.linalg.norm(e2, axis=-1),
                         np.linalg.norm(e1, axis=-1)], -1)  # edge opposite vertex 0, 1, 2
    height = area2[:, None] / np.maximum(edge_len, 1e-300)
    outs = []
    for lo in range(0, O.shape[0], chunk):
        o = O[lo:lo + chunk, None].astype(np.float64)
        d = D[lo:lo + chunk, None].astype(np.float64)
        pvec = np.cross(d, e2)
        det = np.sum(e1 * pvec, -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = o - p0
            b1 = np.sum(tvec * pvec, -1) * inv
            qvec = np.cross(tvec, e1)
            b2 = np.sum(d * qvec, -1) * inv
            t = np.sum(e2 * qvec, -1) * inv
        b0 = 1 - b1 - b2
        bary = np.stack([b0, b1, b2], -1)
        ok = np.isfinite(t) & (np.abs(det) > 0)
        inside = ok & (bary >= 0).all(-1) & (t > 0)
        edge = np.min(np.abs(bary) * height[None], -1)  # in-plane distance to the nearest edge line
        outs.append((np.where(ok, t, np.nan), b1, b2, inside, np.where(ok & (t > 0), edge, np.inf)))
    return [np.concatenate(x) for x in zip(*outs)]


def oracle_closest(V, O, D):
    t, b1, b2, inside, edge = oracle(V, O, D)
    tt = np.where(inside, t, np.inf)
    prim = np.where(inside.any(1), np.argmin(tt, 1), -1)
    t_best = tt.min(1) if tt.shape[1] else np.full(O.shape[0], np.inf)
    srt = np.sort(tt, 1)
    with np.errstate(invalid="ignore"):
        tie = (srt[:, 1] - srt[:, 0] <= T_REL * srt[:, 0]) if tt.shape[1] > 1 else np.zeros(O.shape[0], bool)
    # ambiguous: near an edge of a triangle in front of the ray, or two hits at (almost) the same t
    near_edge = (edge < EDGE_EPS).any(1) if tt.shape[1] else np.zeros(O.shape[0], bool)
    rows = np.arange(O.shape[0])
    pb1 = np.where(prim >= 0, b1[rows, np.maximum(prim, 0)] if tt.shape[1] else 0, 0)
    pb2 = np.where(prim >= 0, b2[rows, np.maximum(prim, 0)] if tt.shape[1] else 0, 0)
    return dict(t=t_best, prim=prim, b1=pb1, b2=pb2, ambiguous=near_edge | tie, t_all=tt)


# --------------------------------------------------------------------------------------------


@requires_embree
@pytest.mark.parametrize("seed,T", [(0, 50), (1, 400)])
def test_closest_matches_oracle(seed, T):
    rng = np.random.default_rng(seed)
    V = random_soup(rng, T)
    O, D = random_rays(rng, 20000)
    scene = make_scene(V)
    t, prim, b1, b2 = jax.jit(_embree.closest)(scene, O, D)
    t, prim, b1, b2 = map(np.asarray, (t, prim, b1, b2))
    ref = oracle_closest(V, O, D)
    keep = ~ref["ambiguous"]
    assert keep.mean() > 0.9
    hits = keep & (ref["prim"] >= 0)
    assert hits.sum() > 2000 and (keep & (ref["prim"] < 0)).sum() > 1000
    same = prim[keep] == ref["prim"][keep]
    assert same.mean() >= 0.999, f"{(~same).sum()} of {keep.sum()} rays chose another triangle"
    both = keep & (prim == ref["prim"]) & (prim >= 0)
    dn = np.linalg.norm(D[both], axis=-1)
    err = np.abs(t[both] - ref["t"][both]) * dn
    bound = T_REL * np.maximum(ref["t"][both] * dn, np.abs(V).max())
    assert np.all(err <= bound), f"t off by {np.max(err / bound):.3g} x the bound"
    np.testing.assert_allclose(b1[both], ref["b1"][both], atol=1e-4)
    np.testing.assert_allclose(b2[both], ref["b2"][both], atol=1e-4)
    miss = prim < 0
    assert np.all(np.isinf(t[miss]) & (t[miss] > 0)) and np.all(b1[miss] == 0) and np.all(b2[miss] == 0)
    assert t.dtype == np.float32 and prim.dtype == np.int32
    # the barycentric convention: p = (1 - b1 - b2) p0 + b1 p1 + b2 p2 is the point o + t d
    p = V[prim[both]]
    pt = (1 - b1[both] - b2[both])[:, None] * p[:, 0] + b1[both, None] * p[:, 1] + b2[both, None] * p[:, 2]
    np.testing.assert_allclose(pt, O[both] + t[both, None] * D[both], atol=1e-4)


@requires_embree
def test_any_hit_matches_oracle():
    rng = np.random.default_rng(2)
    V = random_soup(rng, 300)
    O, D = random_rays(rng, 20000)
    N = O.shape[0]
    tmax = rng.uniform(0, 1.5, N).astype(np.float32)
    tmax[:500] = np.inf
    tmax[500:600] = 0
    tmax[600:700] = -1
    tmax[700:710] = np.nan
    scene = make_scene(V)
    occ = np.asarray(jax.jit(_embree.any_hit)(scene, O, D, tmax))
    ref = oracle_closest(V, O, D)
    tt = ref["t_all"]
    with np.errstate(invalid="ignore"):
        expect = (tt < tmax[:, None]).any(1)
        near_tmax = (np.abs(tt - tmax[:, None]) <= T_REL * np.abs(tmax[:, None])).any(1)
    keep = ~ref["ambiguous"] & ~near_tmax
    assert 0.2 < expect[keep].mean() < 0.8
    np.testing.assert_array_equal(occ[keep], expect[keep])
    assert not occ[500:710].any()  # tmax = 0, < 0 or NaN: never occluded
    assert occ.dtype == np.bool_
    # occlusion is the closest hit being nearer than tmax
    t, prim, _, _ = _embree.closest(scene, O, D)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(occ[keep], (np.asarray(t) < tmax)[keep])


@requires_embree
def test_jit_and_vmap():
    rng = np.random.default_rng(3)
    V = random_soup(rng, 100)
    O, D = random_rays(rng, 3 * 512)
    tmax = rng.uniform(0, 2, 3 * 512).astype(np.float32)
    scene = make_scene(V)
    flat = jax.jit(_embree.closest)(scene, O, D)
    occ_flat = np.asarray(jax.jit(_embree.any_hit)(scene, O, D, tmax))
    # rays batched by vmap (and jit), one host call for the whole batch
    Ob, Db, tb = O.reshape(3, 512, 3), D.reshape(3, 512, 3), tmax.reshape(3, 512)
    vm = jax.jit(jax.vmap(_embree.closest, in_axes=(None, 0, 0)))(scene, Ob, Db)
    for a, b in zip(vm, flat):
        np.testing.assert_array_equal(np.asarray(a).reshape(-1), np.asarray(b))
    occ_vm = jax.jit(jax.vmap(_embree.any_hit, in_axes=(None, 0, 0, 0)))(scene, Ob, Db, tb)
    np.testing.assert_array_equal(np.asarray(occ_vm).reshape(-1), occ_flat)
    # a single ray per call, vmapped; directions shared (unbatched) across the batch
    one = jax.vmap(lambda o, d: _embree.closest(scene, o, d))(O[:64], D[:64])
    np.testing.assert_array_equal(np.asarray(one[1]), np.asarray(flat[1])[:64])
    shared = jax.vmap(lambda o: _embree.closest(scene, o, D[:64]), in_axes=0)(O[:3, None].repeat(64, 1))
    ref = _embree.closest(scene, np.repeat(O[:3, None], 64, 1), np.broadcast_to(D[:64], (3, 64, 3)))
    np.testing.assert_array_equal(np.asarray(shared[1]), np.asarray(ref[1]))
    # nested vmap and a batch shape (..., 3)
    nested = jax.vmap(jax.vmap(_embree.any_hit, in_axes=(None, 0, 0, 0)), in_axes=(None, 0, 0, 0))(
        scene, O.reshape(3, 2, 256, 3), D.reshape(3, 2, 256, 3), tmax.reshape(3, 2, 256))
    np.testing.assert_array_equal(np.asarray(nested).reshape(-1), occ_flat)
    shaped = _embree.closest(scene, O.reshape(3, 512, 3), D.reshape(3, 512, 3))
    assert shaped[0].shape == (3, 512)
    np.testing.assert_array_equal(np.asarray(shaped[1]).reshape(-1), np.asarray(flat[1]))


@requires_embree
def test_vmap_over_scenes():
    """A batch of scenes shares one static handle: each must still be traced against its own triangles."""
    rng = np.random.default_rng(4)
    Vs = np.stack([random_soup(rng, 60) for _ in range(3)])
    O, D = random_rays(rng, 1000)
    base = make_scene(Vs[0])
    batch = eqx.tree_at(lambda s: s.vertices, base, jnp.asarray(Vs))
    in_axes = (jax.tree_util.tree_map(lambda _: 0, batch), None, None)
    got = jax.jit(jax.vmap(_embree.closest, in_axes=in_axes))(batch, O, D)
    for i in range(3):
        want = _embree.closest(make_scene(Vs[i], register=False), O, D)
        np.testing.assert_array_equal(np.asarray(got[1][i]), np.asarray(want[1]))
        np.testing.assert_array_equal(np.asarray(got[0][i]), np.asarray(want[0]))


@requires_embree
def test_empty_and_single_triangle():
    O = np.array([[0.2, 0.3, 0.0], [0.2, 0.3, 0.0], [2.0, 2.0, 0.0], [0.2, 0.3, 2.0], [0.2, 0.3, 0.0]], np.float32)
    D = np.array([[0, 0, 1], [0, 0, 4], [0, 0, 1], [0, 0, 1], [0, 0, 1]], np.float32)
    empty = make_scene(np.zeros((0, 3, 3), np.float32))
    t, prim, b1, b2 = jax.jit(_embree.closest)(empty, O, D)
    assert np.all(np.isinf(np.asarray(t))) and np.all(np.asarray(prim) == -1)
    assert not np.asarray(jax.jit(_embree.any_hit)(empty, O, D, np.full(5, np.inf))).any()
    one = make_scene(np.array([[[0, 0, 1], [1, 0, 1], [0, 1, 1]]], np.float32))
    t, prim, b1, b2 = map(np.asarray, jax.jit(_embree.closest)(one, O, D))
    np.testing.assert_array_equal(prim, [0, 0, -1, -1, 0])
    np.testing.assert_allclose(t[[0, 1, 4]], [1.0, 0.25, 1.0], rtol=1e-6)  # t in units of |d|
    np.testing.assert_allclose(b1[[0, 1]], [0.2, 0.2], rtol=1e-6)
    np.testing.assert_allclose(b2[[0, 1]], [0.3, 0.3], rtol=1e-6)
    occ = np.asarray(_embree.any_hit(one, O, D, np.array([1.5, 0.2, 10, 10, 1.0], np.float32)))
    np.testing.assert_array_equal(occ, [True, False, False, False, False])  # t = tmax is not a hit
    # zero rays
    assert _embree.closest(one, np.zeros((0, 3)), np.zeros((0, 3)))[0].shape == (0,)


@requires_embree
def test_origin_on_surface_is_not_a_hit():
    """Embree's interval starts at t = 0 inclusive; ours is t > 0 (origins on axis-aligned walls)."""
    floor = [[-1, 0, -1], [1, 0, -1], [1, 0, 1]], [[-1, 0, -1], [1, 0, 1], [-1, 0, 1]]
    ceiling = [[-1, 2, -1], [1, 2, 1], [1, 2, -1]], [[-1, 2, -1], [-1, 2, 1], [1, 2, 1]]
    scene = make_scene(np.array(floor + ceiling, np.float32))
    rng = np.random.default_rng(5)
    O = np.concatenate([rng.uniform(-0.8, 0.8, (256, 1)), np.zeros((256, 1)), rng.uniform(-0.8, 0.8, (256, 1))], 1)
    O = O.astype(np.float32)
    D = np.concatenate([rng.uniform(-0.05, 0.05, (256, 1)), np.ones((256, 1)), rng.uniform(-0.05, 0.05, (256, 1))], 1)
    D = D.astype(np.float32)
    t, prim, _, _ = map(np.asarray, _embree.closest(scene, O, D))
    assert np.all(prim >= 2), "a ray leaving the floor must hit the ceiling, not the floor at t = 0"
    np.testing.assert_allclose(t, 2.0, rtol=1e-5)
    occ = np.asarray(_embree.any_hit(scene, O, D, np.full(256, 1.9, np.float32)))
    assert not occ.any()
    assert np.asarray(_embree.any_hit(scene, O, D, np.full(256, 2.1, np.float32))).all()
    # and downwards from the floor: the floor at t = 0 does not count either
    assert np.all(np.asarray(_embree.closest(scene, O, -D)[1]) == -1)


@requires_embree
def test_degenerate_rays_miss():
    scene = make_scene(np.array([[[0, 0, 1], [1, 0, 1], [0, 1, 1]]], np.float32))
    O = np.array([[0.2, 0.3, 0], [np.nan, 0.3, 0], [0.2, 0.3, 0], [np.inf, 0, 0]], np.float32)
    D = np.array([[0, 0, 0], [0, 0, 1], [0, 0, np.nan], [0, 0, 1]], np.float32)
    t, prim, b1, b2 = map(np.asarray, _embree.closest(scene, O, D))
    assert np.all(prim == -1) and np.all(np.isinf(t))
    assert not np.asarray(_embree.any_hit(scene, O, D, np.full(4, np.inf))).any()


@requires_embree
def test_handles_and_lazy_registration():
    rng = np.random.default_rng(6)
    V = random_soup(rng, 80)
    O, D = random_rays(rng, 2000)
    h = _embree.register(V)
    assert h == _embree.register(V.copy()) and h >= 0 and isinstance(h, int)
    assert h != _embree.register(V[:-1])
    scene = make_scene(V)
    want = [np.asarray(x) for x in _embree.closest(scene, O, D)]
    # a scene built in another process: its handle is unknown here, its vertices come with the call
    _embree.clear()
    got = [np.asarray(x) for x in jax.jit(_embree.closest)(scene, O, D)]
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    # vertices edited behind a stale handle are noticed (the handle's fingerprint does not match)
    moved = eqx.tree_at(lambda s: s.vertices, scene, scene.vertices + 5.0)
    t_moved = np.asarray(_embree.closest(moved, O, D)[0])
    ref = oracle_closest(V + 5.0, O, D)
    keep = ~ref["ambiguous"]
    np.testing.assert_array_equal(np.isfinite(t_moved)[keep], (ref["prim"] >= 0)[keep])
    _embree.release(h)


@requires_embree
def test_threads_agree_and_grad_is_constant():
    rng = np.random.default_rng(7)
    V = random_soup(rng, 200)
    O, D = random_rays(rng, 40000)
    scene = make_scene(V)
    try:
        _embree.set_num_threads(1)
        one = [np.asarray(x) for x in _embree.closest(scene, O, D)]
        _embree.set_num_threads(2)
        two = [np.asarray(x) for x in _embree.closest(scene, O, D)]
    finally:
        _embree.set_num_threads(None)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        _embree.set_num_threads(0)
    # constants for autodiff: a gradient through the origins does not fail (and is zero)
    g = jax.grad(lambda o: jnp.sum(jnp.where(jnp.isfinite(t := _embree.closest(scene, o, D[:10])[0]), t, 0.0)))(
        jnp.asarray(O[:10]))
    assert np.all(np.asarray(g) == 0)


def test_missing_embreex_is_a_clear_error():
    """Without embreex: `import jaxmcv` works, and asking for the Embree backend names the extra."""
    code = textwrap.dedent("""
        import sys
        sys.modules["embreex"] = None  # makes `import embreex` raise ImportError
        import numpy as np
        import jaxmcv
        from jaxmcv.errors import RenderError
        from jaxmcv.geometry import _embree
        assert not _embree.available()
        try:
            _embree.register(np.zeros((1, 3, 3), np.float32))
        except ImportError as e:
            assert isinstance(e, RenderError), type(e)
            assert "pip install 'jaxmcv[embree]'" in str(e), str(e)
            print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_import_does_not_load_embreex():
    code = "import sys, jaxmcv, jaxmcv.geometry._embree; print('embreex' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@requires_embree
def test_known_scene_skips_the_vertex_copy(monkeypatch):
    """A registered scene takes the fast path (rays only); a released one is rebuilt from its vertices."""
    rng = np.random.default_rng(8)
    V = random_soup(rng, 40)
    O, D = random_rays(rng, 500)
    scene = make_scene(V)
    calls = []
    slow = _embree._closest_host
    monkeypatch.setattr(_embree, "_closest_host", lambda *a: calls.append(1) or slow(*a))
    f = jax.jit(_embree.closest)
    want = np.asarray(f(scene, O, D)[1])
    assert calls == []
    _embree.release(scene.info.handle)
    np.testing.assert_array_equal(np.asarray(f(scene, O, D)[1]), want)
    assert calls == [1]  # re-registered lazily from the vertices, under the same digest
    np.testing.assert_array_equal(np.asarray(f(scene, O, D)[1]), want)
    assert calls == [1]


@requires_embree
def test_public_trace_with_embree_matches_brute_trace():
    """Through a real Scene (build_scene(tracer="embree")) and `jaxmcv.trace`/`occluded`."""
    from jaxmcv.geometry import brute_occluded, brute_trace, occluded, trace
    from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, build_scene, look_at

    rng = np.random.default_rng(9)
    V = random_soup(rng, 150)
    raw = RawScene(meshes=[RawMesh(V.reshape(-1, 3).astype(np.float64), np.arange(3 * len(V)).reshape(-1, 3), 0)],
                   materials=[RawMaterial("diffuse")],
                   camera=RawCamera(look_at((0, 0, -4), (0, 0, 0), (0, 1, 0)), 40.0, (8, 8)), source="soup")
    scene = build_scene(raw, tracer="embree")
    assert scene.tracer == "embree" and scene.info.handle == _embree.register(np.asarray(scene.vertices))
    O, D = random_rays(rng, 1500)
    tmax = rng.uniform(0, 2, 1500).astype(np.float32)
    hit = jax.jit(trace)(scene, O, D)
    t_ref, p_ref, _, _ = map(np.asarray, brute_trace(scene.vertices, jnp.asarray(O), jnp.asarray(D)))
    p_ref = np.where(np.isfinite(t_ref), p_ref, -1)
    ref = oracle_closest(np.asarray(scene.vertices), O, D)
    keep = ~ref["ambiguous"]
    np.testing.assert_array_equal(np.asarray(hit.primitive)[keep], p_ref[keep])
    both = keep & (p_ref >= 0)
    np.testing.assert_allclose(np.asarray(hit.t)[both], t_ref[both], rtol=1e-5, atol=1e-6)  # both float32
    occ = np.asarray(jax.jit(occluded)(scene, O, D, tmax))
    occ_ref = np.asarray(brute_occluded(scene.vertices, jnp.asarray(O), jnp.asarray(D), jnp.asarray(tmax)))
    with np.errstate(invalid="ignore"):
        near = (np.abs(ref["t_all"] - tmax[:, None]) <= T_REL * tmax[:, None]).any(1)
    np.testing.assert_array_equal(occ[keep & ~near], occ_ref[keep & ~near])
