"""JAX traversal of the 4-wide BVH: closest hit and any hit, jittable, for one flat batch of rays.

One node visit (`_visit`) is shared by two drivers with identical results:

- ``"loop"`` (the CPU default): ONE ``lax.while_loop`` over all rays of the batch. Each iteration
  pops one stack entry of the current ray (inner node: slab-test its 4 children and push the hit
  ones far-to-near; leaf: watertight-test its <= 4 triangles; culled entry: skip) and, when the
  ray's stack is empty, moves on to the next ray. XLA:CPU compiles a while loop into one native
  function only if one iteration touches < 1 KiB ("small while loop" hoisting, threshold 1024 bytes
  of HloCostAnalysis bytes-accessed); otherwise every HLO op becomes a separately dispatched thunk,
  ~50-100 ns each, and the traversal runs 3-8x slower. The layout (W = L = 4), the packed stack,
  the divide-last triangle test, the (t, id) pair reduction, reading the ray's constants inside
  the branches and keeping the stack out of `lax.switch` (which would copy it every iteration)
  are what keep the body under that limit; tests/test_trace.py checks that it still is. One loop
  for all rays (rather than ``lax.map`` of a per-ray loop) also removes the per-ray thunk overhead
  of an outer loop, which is not small. Rays/s against Embree: benchmarks/raycast.py and
  benchmarks/_traverse_dev.py (benchmarks/RESULTS.md, "Ray casting").
- ``"vmap"`` (the GPU default): a per-ray while loop, vmapped; lanes step together.

Vmapped (e.g. a render vmapped over keys), the loop driver does not batch its while loop: vmap's
generic rule for a while loop with a batched carry runs every lane until the longest is done and
turns every update of the carry into a select over the whole carried array, here the (N + 1,)
outputs at each ray step, i.e. O(N) work per node visit instead of O(1), and a body past the
hoisting limit. Since rays are independent, `_loop_flat` carries a `jax.custom_batching.custom_vmap`
rule instead: the B batched batches of N rays are traversed as one flat batch of B · N rays (the
same hits, ray by ray), at the cost of one loop over B · N rays. A batched BVH (vmap over scenes)
keeps the generic rule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float, Int

from ._bvh import BVH, NO_PRIM, W
from ._shapes import CULL_SCALE, FAR_SCALE, pack_ray, prepare_ray, triangles, unpack_ray

_L = 4


def _i32(start):
    """Start indices as int32, so that they agree under jax_enable_x64 (where Python ints become
    int64 and the traced ones stay int32); the same program without x64."""
    return tuple(jnp.asarray(s, jnp.int32) for s in start)


def _ds(x, start, size):
    return lax.dynamic_slice(x, _i32(start), size, allow_negative_indices=False)


def _dus(x, update, start):
    return lax.dynamic_update_slice(x, update, _i32(start), allow_negative_indices=False)


def _sort_desc(key, payload):
    """Sort 4 (key, payload) pairs by decreasing key: a 5-exchange network, all in registers."""
    ks = [key[i] for i in range(W)]
    ps = [payload[i] for i in range(W)]
    for a, b in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        sw = ks[a] < ks[b]
        ks[a], ks[b] = jnp.where(sw, ks[b], ks[a]), jnp.where(sw, ks[a], ks[b])
        ps[a], ps[b] = jnp.where(sw, ps[b], ps[a]), jnp.where(sw, ps[a], ps[b])
    return jnp.stack(ks), jnp.stack(ps)


def _pair_min(a, b):
    (ta, pa), (tb, pb) = a, b
    take = (tb < ta) | ((tb == ta) & (pb < pa))
    return jnp.where(take, tb, ta), jnp.where(take, pb, pa)


def _visit(bvh: BVH, ray, code, tb, pb, any_hit: bool, pos, zi):
    """Process one popped node: returns (push (W, 2) int32, count, tb, pb).

    ``push`` rows are (child code, bitcast entry distance), sorted far to near; the first
    ``count`` are pushed at the popped slot. For any-hit, a hit leaf returns count = -pos, which
    empties the stack (the ray is done) and sets pb to the triangle hit. ``zi`` is an int32 zero
    that depends on the rays (see `_zero`).
    """

    def inner(tb, pb):
        o0, o1, inv, neg = ray.o_near, ray.o_far, ray.inv, ray.neg
        tn = jnp.zeros(W, jnp.float32)
        tf = jnp.full(W, jnp.inf, jnp.float32)
        for a in range(3):  # slab test; near plane chosen by the ray's direction sign
            near = _ds(bvh.boxes, (code, a + 3 * neg[a], 0), (1, 1, W))[0, 0]
            far = _ds(bvh.boxes, (code, a + 3 - 3 * neg[a], 0), (1, 1, W))[0, 0]
            t0 = (near - o0[a]) * inv[a]
            t1 = (far - o1[a]) * inv[a]
            tn = jnp.where(t0 > tn, t0, tn)  # a NaN (0 * inf, ray in the slab's plane) is ignored
            tf = jnp.where(t1 < tf, t1, tf)
        hit = (tn <= tf * FAR_SCALE) & (tn <= tb * CULL_SCALE)
        key, kids = _sort_desc(jnp.where(hit, tn, -jnp.inf), _ds(bvh.child, (code, 0), (1, W))[0])
        push = jnp.stack([kids, lax.bitcast_convert_type(key, jnp.int32)], 1)
        return push, jnp.sum(key > -jnp.inf, dtype=jnp.int32), tb, pb

    def leaf(tb, pb):
        c = -(code + 1)
        tile, count = c >> 4, c & 15
        t = triangles(ray, lambda r: _ds(bvh.tri, (tile, r, 0), (1, 1, _L))[0, 0],
                      valid=jnp.arange(_L) < count)
        prim = _ds(bvh.prim, (tile, 0), (1, _L))[0]
        empty = jnp.zeros((W, 2), jnp.int32) + zi
        if any_hit:
            t = jnp.where(t < tb, t, jnp.inf)
            found = jnp.min(t) < jnp.inf
            return empty, jnp.where(found, -pos, 0), tb, jnp.where(found, 0, pb)
        tmin, pmin = lax.reduce((t, prim), (jnp.float32(jnp.inf), jnp.int32(NO_PRIM)), _pair_min, (0,))
        better = (tmin < tb) | ((tmin == tb) & (pmin < pb) & (tmin < jnp.inf))
        return empty, zi, jnp.where(better, tmin, tb), jnp.where(better, pmin, pb)

    def skip(tb, pb):
        return jnp.zeros((W, 2), jnp.int32) + zi, zi, tb, pb

    return inner, leaf, skip


def _zero(x):
    """An int32 0 computed from ``x``. XLA folds it away (x & 0), but to JAX it varies with x, so
    constants built from it type-check against ray-dependent values inside `shard_map`."""
    return lax.bitcast_convert_type(x.reshape(-1)[0], jnp.int32) & 0


def _branch(code, tn, tb):
    return jnp.where(tn <= tb * CULL_SCALE, jnp.where(code >= 0, 0, 1), 2)


def _loop(bvh: BVH, rows: Float[Array, "N 27"], any_hit: bool):
    """The flat CPU driver: one while loop over all N rays (see the module docstring)."""
    N = rows.shape[0]
    ray_of = lambda rr: unpack_ray(lambda a, b: _ds(rows, (rr, a), (1, b - a))[0])  # noqa: E731

    def body(s):
        r, sp, stack, tb, pb, out_t, out_p = s
        new = sp == 0  # the current ray is done: start the next one at its root
        r = r + new.astype(jnp.int32)
        rr = jnp.minimum(r, N - 1)
        tb = jnp.where(new, ray_of(rr).tmax if any_hit else jnp.inf, tb)
        pb = jnp.where(new, NO_PRIM, pb)
        pos = jnp.maximum(sp - 1, 0)
        top = _ds(stack, (pos, 0), (1, 2))[0]
        code = jnp.where(new, bvh.root, top[0])
        tn = jnp.where(new, 0.0, lax.bitcast_convert_type(top[1], jnp.float32))
        branches = _visit(bvh, ray_of(rr), code, tb, pb, any_hit, pos, zi)
        push, cnt, tb, pb = lax.switch(_branch(code, tn, tb), branches, tb, pb)
        stack = _dus(stack, push, (pos, 0))
        out_t = _dus(out_t, tb[None], (r,))
        out_p = _dus(out_p, pb[None], (r,))
        return r, pos + cnt, stack, tb, pb, out_t, out_p

    zi = _zero(rows)
    zf = lax.bitcast_convert_type(zi, jnp.float32)
    s0 = (zi - 1, zi, jnp.zeros((bvh.stack, 2), jnp.int32) + zi, zf + jnp.inf, zi + NO_PRIM,
          jnp.full(N + 1, jnp.inf, jnp.float32) + zf, jnp.full(N + 1, NO_PRIM, jnp.int32) + zi)
    s = lax.while_loop(lambda s: s[0] < N, body, s0)
    return s[5][:N], s[6][:N]


def _make_loop_flat(any_hit: bool):
    """`_loop` with a batching rule that folds vmapped axes into the ray axis (module doc)."""

    @jax.custom_batching.custom_vmap
    def flat(bvh: BVH, rows):
        return _loop(bvh, rows, any_hit)

    @flat.def_vmap
    def _rule(axis_size, in_batched, bvh, rows):
        bvh_batched, rows_batched = in_batched
        if any(jax.tree_util.tree_leaves(bvh_batched)) or not rows_batched:  # the generic rule
            axes = (jax.tree_util.tree_map(lambda b: 0 if b else None, bvh_batched), 0 if rows_batched else None)
            return jax.vmap(lambda b, r: _loop(b, r, any_hit), in_axes=axes)(bvh, rows), (True, True)
        B, N = rows.shape[:2]
        t, p = flat(bvh, rows.reshape((B * N,) + rows.shape[2:]))  # the wrapped one: nested vmaps fold too
        return (t.reshape(B, N), p.reshape(B, N)), (True, True)

    return flat


_loop_flat = {False: _make_loop_flat(False), True: _make_loop_flat(True)}


def _one(bvh: BVH, row: Float[Array, "27"], any_hit: bool):
    """The vmap driver's per-ray loop (same node visits as `_loop`)."""
    ray = unpack_ray(lambda a, b: row[a:b])
    zi = _zero(row)
    tb0 = ray.tmax if any_hit else lax.bitcast_convert_type(zi, jnp.float32) + jnp.inf

    def body(s):
        sp, stack, tb, pb = s
        pos = sp - 1
        top = _ds(stack, (pos, 0), (1, 2))[0]
        code, tn = top[0], lax.bitcast_convert_type(top[1], jnp.float32)
        branches = _visit(bvh, ray, code, tb, pb, any_hit, pos, zi)
        push, cnt, tb, pb = lax.switch(_branch(code, tn, tb), branches, tb, pb)
        return pos + cnt, _dus(stack, push, (pos, 0)), tb, pb

    stack = (jnp.zeros((bvh.stack, 2), jnp.int32) + zi).at[0, 0].set(bvh.root)
    s = lax.while_loop(lambda s: s[0] > 0, body, (zi + 1, stack, tb0, zi + NO_PRIM))
    return s[2], s[3]


def default_batching() -> str:
    return "loop" if jax.default_backend() == "cpu" else "vmap"


def traverse(bvh: BVH, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmax=None, *,
             any_hit: bool = False, batching: str | None = None):
    """Triangles only. Closest hit: (t (N,), prim (N,)) with prim = NO_PRIM and t = inf on a miss
    (ties in t go to the lowest triangle id). Any hit: occluded (N,) bool, hits with t in (0, tmax).
    """
    N = o.shape[0]
    # The BVH is float32 (boxes and leaves, the packed ray rows): wider rays are rounded for the
    # search (`_trace` recomputes a found hit in their dtype); a no-op in float32.
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    bvh, o, d = lax.stop_gradient((bvh, o, d))  # hits are constants for autodiff
    tm = jnp.full((N,), jnp.inf, jnp.float32) if tmax is None else jnp.broadcast_to(tmax, (N,))
    tm = lax.stop_gradient(tm)
    rows = jax.vmap(lambda o, d, t: pack_ray(prepare_ray(o, d, t, bvh.scale)))(o, d, tm.astype(jnp.float32))
    batching = batching or default_batching()
    if N == 0:
        t, p = jnp.zeros((0,), jnp.float32), jnp.zeros((0,), jnp.int32)
    elif batching == "loop":
        t, p = _loop_flat[any_hit](bvh, rows)
    elif batching == "vmap":
        t, p = jax.vmap(lambda r: _one(bvh, r, any_hit))(rows)
    else:
        raise ValueError(f"batching must be 'loop' or 'vmap', got {batching!r}")
    return (p != NO_PRIM) if any_hit else (t, p)


def scene_scale(vertices) -> Float[Array, ""]:
    """Largest |coordinate| of the (finite) vertices: what `build_bvh` stores as ``BVH.scale``."""
    return jnp.nanmax(jnp.abs(vertices)) if vertices.shape[0] else jnp.float32(0)


def hit_barycentrics(vertices: Float[Array, "T 3 3"], o, d, prim: Int[Array, " N"], with_t: bool = False):
    """(b1, b2) of each ray's hit triangle ``prim`` (NO_PRIM: zeros), by the same watertight test
    (the edge functions do not depend on the box margin, so none is needed here), in the dtype of
    the inputs; ``with_t``: (t, b1, b2), t = inf where the test rejects (and for NO_PRIM)."""
    T = vertices.shape[0]

    def one(o, d, p):
        v = vertices[jnp.clip(p, 0, T - 1)].reshape(9, 1)
        t, b1, b2 = triangles(prepare_ray(o, d), lambda r: _ds(v, (r, 0), (1, 1))[0], barycentrics=True)
        ok = p != NO_PRIM
        return jnp.where(ok, t[0], jnp.inf), jnp.where(ok, b1[0], 0.0), jnp.where(ok, b2[0], 0.0)

    t, b1, b2 = jax.vmap(one)(o, d, prim)
    return (t, b1, b2) if with_t else (b1, b2)


