"""Ray casting: BVH traversal == brute force exactly; watertightness; shapes; offsets; hoisting.

Every BVH is padded to one fixed size so that each jitted function compiles once for the module.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxmcv.geometry import (brute_occluded, brute_trace, build_bvh, occluded, spawn_ray,
                             spawn_ray_to, surface_point, trace)
from jaxmcv.geometry._bvh import BVH, EMPTY, NO_PRIM
from jaxmcv.geometry._traverse import hit_barycentrics, traverse
from jaxmcv.scene import RawCamera, RawDisk, RawMaterial, RawMesh, RawScene, RawSphere, build_scene, look_at

T_MAX, NODES, N_RAYS, STACK = 96, 64, 128, 64
SETTINGS = settings(max_examples=50, deadline=None, derandomize=True)


def padded(V: np.ndarray):
    """(BVH, vertices) padded to the module's fixed sizes (NaN triangles never hit)."""
    T = V.shape[0]
    b = build_bvh(V)
    n = b.boxes.shape[0]
    assert T <= T_MAX and n <= NODES and b.stack <= STACK
    boxes = np.zeros((NODES, 6, 4), np.float32)
    boxes[:, :3], boxes[:, 3:] = np.inf, -np.inf
    boxes[:n] = b.boxes
    child = np.full((NODES, 4), EMPTY, np.int32)
    child[:n] = b.child
    tri = np.full((T_MAX, 9, 4), np.nan, np.float32)  # at most one tile per triangle
    tri[:b.tri.shape[0]] = b.tri
    prim = np.full((T_MAX, 4), NO_PRIM, np.int32)
    prim[:b.prim.shape[0]] = b.prim
    Vp = np.full((T_MAX, 3, 3), np.nan, np.float32)
    Vp[:T] = V
    bvh = BVH(jnp.asarray(boxes), jnp.asarray(child), jnp.asarray(tri), jnp.asarray(prim), b.root, b.scale,
              stack=STACK, num_triangles=T_MAX)
    return bvh, jnp.asarray(Vp)


def _bvh_all(bvh, V, o, d, tmax, batching):
    t, p = traverse(bvh, o, d, batching=batching)
    b1, b2 = hit_barycentrics(V, o, d, p)
    return t, p, b1, b2, traverse(bvh, o, d, tmax, any_hit=True, batching=batching)


_bvh_fns = {m: jax.jit(lambda b, V, o, d, t, m=m: _bvh_all(b, V, o, d, t, m)) for m in ("loop", "vmap")}
_brute_all = jax.jit(lambda V, o, d, t: (*brute_trace(V, o, d), brute_occluded(V, o, d, t)))


def soup(kind: str, rng) -> np.ndarray:
    T = int(rng.integers(1, 40))
    if kind == "random":
        V = rng.random((T, 3, 3))
    elif kind == "grid":  # integer coordinates: many shared edges, vertices and exact ties
        V = rng.integers(0, 3, (T, 3, 3)).astype(float)
    elif kind == "fan":  # triangles around one shared vertex, rings sharing edges
        n = T
        a = np.sort(rng.random(n)) * 2 * np.pi
        ring = np.stack([np.cos(a), np.sin(a), 0.3 * rng.random(n)], 1)
        V = np.stack([np.zeros((n, 3)), ring, np.roll(ring, -1, 0)], 1)
    elif kind == "degenerate":
        V = rng.random((T, 3, 3))
        m = rng.integers(0, 4, T)
        V[m == 1, 1] = V[m == 1, 0]  # repeated vertex
        V[m == 2, 2] = 0.5 * (V[m == 2, 0] + V[m == 2, 1])  # collinear
        V[m == 3] = V[m == 3, :1]  # a point
    elif kind == "sliver":
        V = rng.random((T, 3, 3))
        V[:, 2] = V[:, 0] + 1e-6 * rng.standard_normal((T, 3)) + (V[:, 1] - V[:, 0]) * rng.random((T, 1))
    else:  # "coincident": duplicates and reversed windings of a few triangles
        base = rng.random((int(rng.integers(1, 4)), 3, 3))
        V = base[rng.integers(0, len(base), T)]
        flip = rng.random(T) < 0.5
        V[flip] = V[flip][:, ::-1]
    return (V * rng.choice([1.0, 10.0, 1e-3]) + rng.choice([0.0, 1.0, -100.0])).astype(np.float32)


def rays(V: np.ndarray, rng):
    """Rays aimed at vertices, edge midpoints and centroids, axis-parallel ones, random ones."""
    T = V.shape[0]
    lo, hi = V.reshape(-1, 3).min(0), V.reshape(-1, 3).max(0)
    ext = np.maximum(hi - lo, 1e-3)
    i = rng.integers(0, T, N_RAYS)
    a, b = rng.integers(0, 3, N_RAYS), rng.integers(0, 3, N_RAYS)
    kind = rng.integers(0, 3, N_RAYS)
    target = np.where((kind == 0)[:, None], V[i, a], np.where((kind == 1)[:, None],
                      0.5 * (V[i, a] + V[i, b]), V[i].mean(1)))
    o = lo - ext + 3 * ext * rng.random((N_RAYS, 3))
    d = target - o
    q = N_RAYS // 4  # axis-parallel rays through targets (zero direction components)
    ax, sgn = rng.integers(0, 3, q), rng.choice([-1.0, 1.0], q)
    e = np.eye(3)[ax] * sgn[:, None]
    o[:q], d[:q] = target[:q] - 2 * ext * e, e * rng.choice([1.0, 0.25], q)[:, None]
    r = N_RAYS // 8  # random rays
    d[q:q + r] = rng.standard_normal((r, 3))
    return jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)


def check_exact(V, o, d, tmax):
    """Both traversal drivers == brute force, bitwise: t, primitive, barycentrics, occlusion."""
    bvh, Vp = padded(V)
    expect = _brute_all(Vp, o, d, tmax)
    for m in ("loop", "vmap"):
        for name, a, b in zip(("t", "prim", "b1", "b2", "occluded"), _bvh_fns[m](bvh, Vp, o, d, tmax), expect):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{m}: {name}")
    return expect[0], expect[1]


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1),
       kind=st.sampled_from(["random", "grid", "fan", "degenerate", "sliver", "coincident"]))
def test_bvh_equals_brute_force(seed, kind):
    rng = np.random.default_rng(seed)
    V = soup(kind, rng)
    o, d = rays(V, rng)
    # tmax: random, exactly at the closest hit (that hit must not count), and just past it
    bt = np.asarray(_brute_all(padded(V)[1], o, d, jnp.ones(N_RAYS))[0])
    choice = rng.integers(0, 3, N_RAYS)
    tmax = np.where(choice == 0, 3 * rng.random(N_RAYS), np.where(choice == 1, bt,
                    np.nextafter(bt, np.float32(np.inf))))
    tmax = np.where(np.isfinite(tmax), tmax, 2.0).astype(np.float32)
    check_exact(V, o, d, jnp.asarray(tmax))


def _rotation(rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q


@pytest.mark.parametrize("seed", range(3))
def test_watertight_closed_mesh(seed):
    """From inside a closed mesh, rays aimed exactly at every vertex and edge midpoint all hit."""
    import trimesh

    rng = np.random.default_rng(seed)
    m = trimesh.creation.icosphere(subdivisions=1)
    R = _rotation(rng)
    V = ((m.vertices @ R.T)[m.faces] * 3 + rng.random(3)).astype(np.float32)
    tv = np.concatenate([V.reshape(-1, 3), 0.5 * (V + np.roll(V, 1, 1)).reshape(-1, 3)])
    tv = tv[rng.integers(0, len(tv), N_RAYS)]
    o = (V.reshape(-1, 3).mean(0) + 0.5 * rng.standard_normal((N_RAYS, 3))).astype(np.float32)
    o, d = jnp.asarray(o), jnp.asarray(tv - o)
    bt, bp = check_exact(V, o, d, jnp.full(N_RAYS, 0.5, jnp.float32))
    assert np.all(np.asarray(bp) != NO_PRIM), "a ray slipped through a shared edge or vertex"


@pytest.mark.parametrize("seed", range(3))
def test_watertight_grid(seed):
    """A rotated planar grid: rays through its vertices and edge midpoints, axis-parallel too."""
    rng = np.random.default_rng(seed)
    n = 6
    g = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).astype(float)
    g = np.concatenate([g, np.zeros((n + 1, n + 1, 1))], -1)
    q00, q10, q01, q11 = g[:-1, :-1], g[1:, :-1], g[:-1, 1:], g[1:, 1:]
    V = np.concatenate([np.stack([q00, q10, q11], 2), np.stack([q00, q11, q01], 2)]).reshape(-1, 3, 3)
    # targets: interior vertices and midpoints of interior edges (shared by 2 or more triangles)
    i, j = rng.integers(1, n, (2, N_RAYS)).astype(float)
    step = np.array([[0, 0], [0.5, 0], [0, 0.5], [0.5, 0.5], [-0.5, 0], [0, -0.5]])[rng.integers(0, 6, N_RAYS)]
    tgt = np.stack([i + step[:, 0], j + step[:, 1], np.zeros(N_RAYS)], 1)
    R, shift = (_rotation(rng), rng.random(3) * 10) if seed else (np.eye(3), np.zeros(3))
    V, tgt = (V @ R.T + shift).astype(np.float32), tgt @ R.T + shift  # seed 0: axis-aligned
    nrm = R[:, 2]
    o = tgt + (2 + rng.random((N_RAYS, 1))) * nrm + 0.3 * rng.standard_normal((N_RAYS, 3))
    if not seed:  # axis-parallel rays straight down through the shared vertices and edges
        o[: N_RAYS // 2] = tgt[: N_RAYS // 2] + [0, 0, 3]
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(tgt - o, jnp.float32)
    bt, bp = check_exact(V, o, d, jnp.full(N_RAYS, 0.5, jnp.float32))
    assert np.all(np.asarray(bp) != NO_PRIM), "a ray slipped through a shared edge or vertex"


def test_empty_and_tiny():
    for T in (0, 1, 3):
        V = np.random.default_rng(T).random((T, 3, 3)).astype(np.float32)
        o = jnp.asarray(np.random.default_rng(9).random((N_RAYS, 3)), jnp.float32) - 0.5
        d = jnp.asarray(V.reshape(-1, 3).mean(0) if T else np.ones(3), jnp.float32) - o
        check_exact(V, o, d, jnp.full(N_RAYS, 10.0, jnp.float32))


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU loop hoisting")
def test_cpu_loops_are_native_loops():
    """Both traversal loops (closest, any hit) stay under XLA:CPU's 1 KiB small-loop limit (see
    _traverse.py); if this fails, the tracer still works but runs 3-8x slower."""
    bvh, Vp = padded(np.random.default_rng(0).random((20, 3, 3)).astype(np.float32))
    o = jnp.zeros((N_RAYS, 3))
    hlo = _bvh_fns["loop"].lower(bvh, Vp, o, o, jnp.ones(N_RAYS)).compile().as_text()
    assert hlo.count('xla_cpu_small_call="true"') == 2


# ---------------------------------------------------------------- scenes: shapes, API, offsets


def _scene(meshes, spheres=(), disks=(), tracer="jax"):
    raw = RawScene(meshes=list(meshes), materials=[RawMaterial(kind="diffuse"), RawMaterial(kind="diffuse")],
                   camera=RawCamera(look_at([0, 0, 10], [0, 0, 0], [0, 1, 0]), 40, (4, 4)),
                   spheres=list(spheres), disks=list(disks))
    sc = build_scene(raw, tracer=tracer)
    # the static info (name, bounds) would force a compilation per scene; the JAX tracer ignores it
    return sc if tracer == "embree" else dataclasses.replace(sc, info=None)


def _quad(z, s=1.0, flip=False, mat=0, c=(0.0, 0.0)):
    P = np.array([[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]]) + [c[0], c[1], 0]
    F = np.array([[0, 1, 2], [0, 2, 3]])
    return RawMesh(positions=P, indices=F[:, ::-1] if flip else F, material=mat)


_trace, _occluded = jax.jit(trace), jax.jit(occluded)
# probe rays (straight down, from z = 5 unless noted), then random ones; one (2, 3, 40) batch
PROBES = np.array([[0, 0, 5.0], [2, 0, 5], [-2, 0, 5], [3, 3, 5], [3.5, 3.0, 5], [9, 9, 5], [0, 0, 2]])


SHAPES_SCENE = dict(
    meshes=[_quad(0.0, 4.0), _quad(1.0, 0.2, mat=1, c=(3.0, 3.0))],
    spheres=[RawSphere((0, 0, 2), 0.5, 1), RawSphere((2, 0, 2), 0.5, 0, flip_normal=True)],
    disks=[RawDisk((-2, 0, 1), (0, 0, 1), 0.5, 1), RawDisk((3, 3, 1), (0, 0, 1), 0.2, 0)])
TMAX = jnp.asarray(np.random.default_rng(4).uniform(0, 8, (2, 3, 40)), jnp.float32)


@pytest.fixture(scope="module")
def shapes_case():
    sc = _scene(**SHAPES_SCENE)
    rng = np.random.default_rng(3)
    o = rng.uniform(-4, 4, (240, 3)) + [0, 0, 4]
    d = rng.standard_normal((240, 3))
    o[:7], d[:7] = PROBES, [0, 0, -2.0]
    o, d = jnp.asarray(o.reshape(2, 3, 40, 3), jnp.float32), jnp.asarray(d.reshape(2, 3, 40, 3), jnp.float32)
    return sc, o, d, _trace(sc, o, d)


def test_shapes_numbering_normals_materials(shapes_case):
    sc, _, _, hit = shapes_case
    T = sc.num_triangles
    h = jax.tree.map(lambda x: np.asarray(x).reshape((240,) + x.shape[3:])[:7], hit)
    np.testing.assert_allclose(h.t[:4], [1.25, 1.25, 2.0, 2.0], rtol=1e-6)
    prim, mat, n = h.primitive, h.material, h.normal
    assert list(prim[:3]) == [T, T + 1, T + 2]
    assert prim[3] < T and mat[3] == 1  # the small quad ties with the disk at z = 1: triangle wins
    assert prim[4] < T and prim[5] == -1 and mat[5] == -1 and np.isinf(h.t[5])
    assert prim[6] == T and abs(float(h.t[6]) - 0.25) < 1e-6  # from the sphere's centre, outward
    np.testing.assert_allclose(n[0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(n[1], [0, 0, -1], atol=1e-6)  # flipped sphere: inward normal
    np.testing.assert_allclose(n[2], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(n[6], [0, 0, -1], atol=1e-6)
    np.testing.assert_array_equal(n[5], 0)
    assert list(mat[:3]) == [1, 0, 1]
    np.testing.assert_array_equal(h.barycentrics[:3], 0)
    assert np.all(h.barycentrics[4] > 0)


def test_occluded_matches_trace_and_batch_shapes(shapes_case):
    sc, o, d, h = shapes_case
    assert h.t.shape == (2, 3, 40) and h.normal.shape == (2, 3, 40, 3)
    np.testing.assert_array_equal(np.asarray(_occluded(sc, o, d, TMAX)), np.asarray(h.t < TMAX))
    hv = jax.jit(jax.vmap(lambda o, d: trace(sc, o, d)))(o.reshape(6, 40, 3), d.reshape(6, 40, 3))
    np.testing.assert_array_equal(np.asarray(hv.primitive).reshape(2, 3, 40), np.asarray(h.primitive))


def test_inside_shard_map(shapes_case):
    """Works inside shard_map (the way to use several XLA host devices on CPU)."""
    from jax.sharding import Mesh, PartitionSpec as P

    sc, o, d, h = shapes_case
    mesh = Mesh(np.array(jax.devices()[:1]), ("x",))
    f = jax.jit(jax.shard_map(lambda o, d: trace(sc, o, d).t, mesh=mesh, in_specs=(P("x"), P("x")),
                              out_specs=P("x")))
    np.testing.assert_array_equal(np.asarray(f(o, d)), np.asarray(h.t))


def test_embree_dispatch_agrees(shapes_case):
    """tracer="embree": the triangles go to Embree, the shapes are merged the same way."""
    pytest.importorskip("embreex")
    sc, o, d, h = shapes_case
    se = _scene(tracer="embree", **SHAPES_SCENE)
    he = _trace(se, o, d)
    np.testing.assert_array_equal(np.asarray(he.primitive), np.asarray(h.primitive))
    np.testing.assert_allclose(np.asarray(he.t), np.asarray(h.t), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(he.normal), np.asarray(h.normal), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(he.material), np.asarray(h.material))
    np.testing.assert_array_equal(np.asarray(_occluded(se, o, d, TMAX)), np.asarray(_occluded(sc, o, d, TMAX)))


@pytest.mark.parametrize("scale,shift", [(10.0, 1e3), (1e-3, 0.0)])
def test_spawned_rays_never_rehit_their_triangle(scale, shift):
    """1e3 units from the origin and at millimetre scale: spawned rays never hit their own
    triangle (without the offset about half of them do)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3)
    ground = _quad(-1.5, 3.0)
    ground.positions = ground.positions * scale + shift
    sc = _scene([RawMesh(positions=m.vertices * scale + shift, indices=m.faces, material=0), ground])
    rng = np.random.default_rng(5)
    n = 2000
    c = np.full(3, shift)
    o = c + scale * 3 * rng.standard_normal((n, 3)) / np.sqrt(3)
    d = c + scale * 0.9 * rng.uniform(-1, 1, (n, 3)) - o
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    h = _trace(sc, o, d)
    hit = np.asarray(h.primitive) >= 0
    p, s = surface_point(sc, h, o, d)
    w = jnp.asarray(rng.standard_normal((n, 3)), jnp.float32)  # both hemispheres
    o2, d2 = spawn_ray(p, h.normal, w, s)
    again = (np.asarray(_trace(sc, o2, d2).primitive) == np.asarray(h.primitive)) & hit
    assert hit.sum() > n // 2 and not again.any(), f"{again.sum()} self-intersections"
    naive = np.asarray(_trace(sc, p, w).primitive) == np.asarray(h.primitive)  # without the offset
    assert (naive & hit).sum() > hit.sum() // 4


def test_shadow_rays_reach_the_light():
    """Shadow rays to points on an emitter are not blocked by the emitter (nor by the floor)."""
    light = _quad(2.0, 0.5, flip=True, mat=1)
    free = _scene([_quad(0.0, 3.0), light, _quad(50.0, 0.25)])  # the third quad is out of the way
    blocked = _scene([_quad(0.0, 3.0), light, _quad(1.0, 0.25)])  # ... here it blocks, at z = 1
    rng = np.random.default_rng(6)
    n = 2000
    p = jnp.asarray(np.c_[rng.uniform(-3, 3, (n, 2)), np.zeros(n)], jnp.float32)
    lv = free.vertices[2:4]  # the light's two triangles
    su, v = np.sqrt(rng.random(n)), rng.random(n)
    b = np.stack([1 - su, su * (1 - v), su * v], 1)
    q = jnp.einsum("nk,nkc->nc", jnp.asarray(b, jnp.float32), lv[rng.integers(0, 2, n)])
    ng = jnp.broadcast_to(jnp.array([0, 0, 1.0]), p.shape)
    nq = jnp.broadcast_to(jnp.array([0, 0, -1.0]), p.shape)
    o, d, tmax = spawn_ray_to(p, ng, q, nq)
    assert not np.asarray(_occluded(free, o, d, tmax)).any()
    occ = np.asarray(_occluded(blocked, o, d, tmax))
    mid = np.abs(np.asarray(p + 0.5 * (q - p))[:, :2])  # the segment crosses z = 1 at its midpoint
    through, clear = np.all(mid < 0.24, 1), np.all(mid > 0.26, 1)
    assert through.any() and occ[through].all() and not occ[clear].any()


@pytest.mark.parametrize("jit", [False, True])
def test_bad_ray_shapes_name_the_argument_and_both_shapes(shapes_case, jit):
    """Shapes are static, so the checks run under jit too; (N, 1) origins used to broadcast."""
    sc = shapes_case[0]
    tr, oc = (_trace, _occluded) if jit else (trace, occluded)
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    for o, d, msg in [(z(5, 1), z(5, 3), "origins has shape (5, 1); expected (..., 3)"),
                      (z(5, 2), z(5, 2), "origins has shape (5, 2); expected (..., 3)"),
                      (z(5, 3), z(3), "directions has shape (3,); expected (5, 3)"),
                      (z(5, 3), z(1, 3), "directions has shape (1, 3); expected (5, 3)")]:
        with pytest.raises(ValueError, match=re.escape(f"trace: {msg}")):
            tr(sc, o, d)
        with pytest.raises(ValueError, match=re.escape(f"occluded: {msg}")):
            oc(sc, o, d, 1.0)
    for tmax in (z(4), z(5, 1), z(2, 5)):
        with pytest.raises(ValueError, match=re.escape(f"occluded: tmax has shape {tmax.shape}; expected (5,)")):
            oc(sc, z(5, 3), z(5, 3), tmax)
    assert oc(sc, z(5, 3), z(5, 3), z(1)).shape == (5,)  # a tmax that broadcasts is still fine
