"""Embree ray casting behind `jax.pure_callback`: the CPU backend of `tracer="embree"` (docs/design.md §5).

Two traceable queries over the triangles of a `Scene` (analytic shapes are merged by `_trace`):

- ``closest(scene, origins, directions) -> (t, prim, b1, b2)``: the first hit with t in (0, inf);
  t is in the parametrisation of ``directions`` (they need not be unit length), +inf and -1 on a
  miss, and p = (1 - b1 - b2) p0 + b1 p1 + b2 p2 for ``p = scene.vertices[prim]``.
- ``any_hit(scene, origins, directions, tmax) -> bool``: is there a hit with t in (0, tmax)?

Both accept rays of any batch shape ``(..., 3)``, run under `jax.jit` and `jax.vmap`
(``vmap_method="expand_dims"``: one host call per batch, not per element), and are constants
for autodiff (their operands pass through `lax.stop_gradient`).

Host side. `register(vertices)` builds an Embree scene in robust mode (`RTC_SCENE_FLAG_ROBUST`;
Embree's triangle test is watertight) and returns its *handle*: a 63-bit digest of the vertex
array, so equal triangles get equal handles in every process. The scene builder stores it in the
static `SceneInfo.handle`. Each query first sends 4096 sampled vertex coordinates and the handle
to the host (`_known`): when this process holds that scene and the sample matches, the rays alone
go to Embree. Otherwise (a scene never registered in this process: unpickled, built elsewhere,
released, vertices edited behind its handle, or a vmapped batch of scenes) a `lax.cond` takes the
path that passes ``scene.vertices`` as a callback operand and registers them on first use (a batch
of scenes is digested element by element). Copying 1M triangles to the host costs ~30 ms a call,
which the first path avoids.

Numerics. Embree's ray interval is [tnear=0, tfar] (embreex fixes tnear = 0), so:
- closest: a hit at exactly t = 0 (an origin lying exactly on a triangle's plane, common on
  axis-aligned walls) is re-cast from an origin nudged along the ray by a few ulps of the scene's
  extent, and that distance is added back: hits are t > 0 like the JAX tracer's.
- any_hit: rays start nudged by s = 2^-22 · extent / |d|_inf along d (about 2 ulps of the largest
  coordinate), so a hit counts when t is in (s, tmax (1 − 2^-20)). Embree's t carries a few ulps
  of rounding that differ by CPU (a hit at exactly t = tmax came out at tmax − 1 ulp on an AMD
  EPYC, and counted), so hits within a relative 1e-6 of tmax do not count: t = tmax itself, the
  light's own surface at the end of a shadow ray, never does.
  Rays with tmax <= 0 or NaN are not occluded.
Rays with a non-finite or zero direction, or a non-finite origin, miss.

Threads. embreex casts one ray at a time and releases the GIL around each Embree call, so the host
splits large batches over a thread pool: `set_num_threads(n)` or ``JAXMCV_EMBREE_THREADS``
(default: the cores this process may use). Embree's own TBB threads build the BVH.

embreex is optional: importing jaxmcv never imports it; `register`, `closest` and `any_hit` raise
`EmbreeUnavailableError` (an ImportError and a RenderError) naming ``pip install 'jaxmcv[embree]'``.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import RenderError

INSTALL_HINT = "pip install 'jaxmcv[embree]'"
_MIN_CHUNK = 2048  # rays per thread-pool task (an MCV tile's 7376 rep-point rays split in 2)
_MAX_LAZY = 16  # lazily registered scenes kept (LRU); registered ones stay until release()
_FINGERPRINT = 4096  # sampled vertex coordinates compared when a handle is trusted
_NUDGE = 2.0**-22  # any_hit / t = 0 re-cast offset, relative to the scene's extent


class EmbreeUnavailableError(ImportError, RenderError):
    """tracer="embree" was asked for but embreex is not installed."""


_embreex = None


def _modules():
    global _embreex
    if _embreex is None:
        try:
            from embreex import mesh_construction, rtcore_scene
        except ImportError as e:  # pragma: no cover - exercised in a subprocess test
            raise EmbreeUnavailableError(
                f"tracer='embree' needs the optional package embreex ({e}); install it with "
                f"{INSTALL_HINT}, or use tracer='jax'") from e
        _embreex = (rtcore_scene, mesh_construction)
    return _embreex


def available() -> bool:
    """Whether embreex can be imported (the "embree" tracer is usable)."""
    try:
        _modules()
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# threads

_threads = None
_pool = None
_pool_size = 0
_pool_lock = threading.Lock()


def _default_threads() -> int:
    env = os.environ.get("JAXMCV_EMBREE_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def num_threads() -> int:
    """Host threads that cast rays (see `set_num_threads`)."""
    return _threads if _threads is not None else _default_threads()


def set_num_threads(n: int | None) -> None:
    """Cast rays on ``n`` host threads (None: ``JAXMCV_EMBREE_THREADS`` or all usable cores)."""
    global _threads, _pool, _pool_size
    if n is not None and int(n) < 1:
        raise ValueError(f"set_num_threads: n={n}; expected a positive integer or None")
    with _pool_lock:
        _threads = None if n is None else int(n)
        if _pool is not None:
            _pool.shutdown(wait=False)
            _pool, _pool_size = None, 0


def _map_chunks(fn, n: int):
    """fn(lo, hi) over [0, n) in chunks, on the pool when it pays."""
    k = min(num_threads(), max(1, n // _MIN_CHUNK))
    if k <= 1:
        fn(0, n)
        return
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size != num_threads():
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool_size = num_threads()
            _pool = ThreadPoolExecutor(_pool_size, thread_name_prefix="jaxmcv-embree")
        pool = _pool
    edges = np.linspace(0, n, 2 * k + 1).astype(np.int64)  # 2 chunks per thread balance the load
    for f in [pool.submit(fn, int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]:
        f.result()


# --------------------------------------------------------------------------------------------
# host-side scene cache


def _as_triangles(vertices) -> np.ndarray:
    v = np.ascontiguousarray(np.asarray(vertices), dtype=np.float32)
    if v.ndim != 3 or v.shape[1:] != (3, 3):
        raise ValueError(f"embree: vertices have shape {v.shape}; expected (T, 3, 3)")
    return v


def _digest(v: np.ndarray) -> int:
    h = hashlib.blake2b(digest_size=8)
    h.update(np.asarray(v.shape, np.int64).tobytes())
    h.update(v.reshape(-1).view(np.uint8))
    return int.from_bytes(h.digest(), "little") & (2**63 - 1)


def _sample_index(size: int) -> np.ndarray:
    return np.unique(np.linspace(0, max(size - 1, 0), min(size, _FINGERPRINT)).astype(np.int64))


class _Entry:
    """One Embree scene and what is needed to recognise its vertices."""

    def __init__(self, v: np.ndarray):
        rtcore_scene, mesh_construction = _modules()
        self.shape = v.shape
        flat = v.reshape(-1).view(np.uint32)
        self.index = _sample_index(flat.size)
        self.sample = flat[self.index].copy()
        finite = v[np.isfinite(v).all(axis=(1, 2))]
        self.extent = float(np.abs(finite).max()) if finite.size else 1.0
        self.extent = max(self.extent, 1e-30)
        self.scene = None
        if v.shape[0] > 0:
            self.scene = rtcore_scene.EmbreeScene(robust=True)
            self._mesh = mesh_construction.TriangleMesh(self.scene, v)
            # commit now (embreex commits on the first query): the first timed query is then clean
            self.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))

    def matches(self, v: np.ndarray) -> bool:
        return v.shape == self.shape and np.array_equal(v.reshape(-1).view(np.uint32)[self.index],
                                                        self.sample)


_registered: dict[int, _Entry] = {}
_lazy: OrderedDict[int, _Entry] = OrderedDict()
_cache_lock = threading.Lock()


def register(vertices) -> int:
    """Build (once) the Embree scene of triangles ``vertices`` (T, 3, 3) and return its handle.

    The handle is a digest of the float32 vertex array: stable across processes, hashable, >= 0.
    Registered scenes stay cached until `release(handle)`.
    """
    _modules()
    v = _as_triangles(vertices)
    handle = _digest(v)
    with _cache_lock:
        if handle in _registered:
            return handle
        entry = _lazy.pop(handle, None)
    if entry is None:
        entry = _Entry(v)
    with _cache_lock:
        _registered.setdefault(handle, entry)
    return handle


def release(handle: int) -> None:
    """Drop the host-side Embree scene of ``handle`` (a later query rebuilds it if needed)."""
    with _cache_lock:
        _registered.pop(handle, None)
        _lazy.pop(handle, None)


def clear() -> None:
    """Drop every host-side Embree scene."""
    with _cache_lock:
        _registered.clear()
        _lazy.clear()


def _lookup(handle: int, v: np.ndarray, trust_handle: bool) -> _Entry:
    if trust_handle and handle >= 0:
        with _cache_lock:
            entry = _registered.get(handle) or _lazy.get(handle)
        if entry is not None and entry.matches(v):
            return entry
    v = _as_triangles(v)
    key = _digest(v)
    with _cache_lock:
        entry = _registered.get(key)
        if entry is None:
            entry = _lazy.get(key)
            if entry is not None:
                _lazy.move_to_end(key)
    if entry is None:
        entry = _Entry(v)
        with _cache_lock:
            _lazy[key] = entry
            while len(_lazy) > _MAX_LAZY:
                _lazy.popitem(last=False)
    return entry


# --------------------------------------------------------------------------------------------
# host-side queries on flat float32 arrays (n, 3)


def _valid_rays(O: np.ndarray, D: np.ndarray) -> np.ndarray | None:
    """Indices of the rays with a finite origin and a finite, non-zero direction; None for all."""
    nonzero = (D[:, 0] != 0) | (D[:, 1] != 0) | (D[:, 2] != 0)  # columns: numpy's axis=-1 reductions are slow
    if np.isfinite(O).all() and np.isfinite(D).all() and nonzero.all():
        return None  # the usual case: no gather, no scatter
    finite = np.isfinite(O[:, 0]) & np.isfinite(O[:, 1]) & np.isfinite(O[:, 2])
    finite &= np.isfinite(D[:, 0]) & np.isfinite(D[:, 1]) & np.isfinite(D[:, 2])
    return np.flatnonzero(finite & nonzero)


def _nudge(entry: _Entry, D: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        m = np.maximum(np.maximum(np.abs(D[:, 0]), np.abs(D[:, 1])), np.abs(D[:, 2]))
        return (np.float32(_NUDGE * entry.extent) / m).astype(np.float32)


def _closest_np(entry: _Entry, O: np.ndarray, D: np.ndarray):
    n = O.shape[0]
    t = np.full(n, np.inf, np.float32)
    prim = np.full(n, -1, np.int32)
    b1 = np.zeros(n, np.float32)
    b2 = np.zeros(n, np.float32)
    if entry.scene is None or n == 0:
        return t, prim, b1, b2
    ok = _valid_rays(O, D)
    Ov, Dv = (O, D) if ok is None else (O[ok], D[ok])
    tv, pv, b1v, b2v = (t, prim, b1, b2) if ok is None else (np.empty_like(x, shape=ok.size) for x in (t, prim, b1, b2))

    def cast(lo, hi):
        # a miss leaves tfar = inf, primID = -1 (RTC_INVALID_GEOMETRY_ID) and u = v = 0
        r = entry.scene.run(Ov[lo:hi], Dv[lo:hi], dists=np.inf, output=1)
        tv[lo:hi], pv[lo:hi], b1v[lo:hi], b2v[lo:hi] = r["tfar"], r["primID"], r["u"], r["v"]

    _map_chunks(cast, Ov.shape[0])
    if ok is not None:
        t[ok], prim[ok], b1[ok], b2[ok] = tv, pv, b1v, b2v
    miss = prim < 0
    if miss.any():
        t[miss], prim[miss], b1[miss], b2[miss] = np.inf, -1, 0, 0
    # Embree counts t = 0 (tnear = 0 is inclusive): re-cast those rays from a nudged origin.
    zero = np.flatnonzero(~miss & (t <= 0))
    for attempt in range(4):
        if zero.size == 0:
            break
        Dz = D[zero]
        s = _nudge(entry, Dz) * np.float32(2.0**attempt)
        r = entry.scene.run(O[zero] + s[:, None] * Dz, Dz, dists=np.inf, output=1)
        hit = r["primID"] >= 0
        done = ~hit | (r["tfar"] > 0)
        idx = zero[done]
        t[idx] = np.where(hit[done], r["tfar"][done] + s[done], np.inf)
        prim[idx] = np.where(hit[done], r["primID"][done], -1)
        b1[idx] = np.where(hit[done], r["u"][done], 0)
        b2[idx] = np.where(hit[done], r["v"][done], 0)
        zero = zero[~done]
    return t, prim, b1, b2


_TMAX_MARGIN = 2.0 ** -20   # relative; see the module doc (any_hit)


def _any_hit_np(entry: _Entry, O: np.ndarray, D: np.ndarray, tmax: np.ndarray) -> np.ndarray:
    n = O.shape[0]
    occ = np.zeros(n, bool)
    if entry.scene is None or n == 0:
        return occ
    ok = _valid_rays(O, D)
    if ok is not None:
        O, D, tmax = O[ok], D[ok], tmax[ok]
    s = _nudge(entry, D)
    tf = tmax.astype(np.float32) * np.float32(1 - _TMAX_MARGIN) - s  # t' = t - s in (0, tmax (1 - m) - s)
    live = tf > 0  # NaN compares False; a tfar < 0 would read as occluded in embreex
    if not live.all():
        keep = np.flatnonzero(live)
        ok = keep if ok is None else ok[keep]
        O, D, s, tf = O[keep], D[keep], s[keep], tf[keep]
    Os = O + s[:, None] * D
    res = occ if ok is None else np.zeros(ok.size, bool)

    def cast(lo, hi):
        res[lo:hi] = entry.scene.run(Os[lo:hi], D[lo:hi], dists=tf[lo:hi], query="OCCLUDED") >= 0

    _map_chunks(cast, Os.shape[0])
    if ok is not None:
        occ[ok] = res
    return occ


# --------------------------------------------------------------------------------------------
# callbacks: operands arrive with the same number k of leading vmap axes (size 1 where unbatched)


def _batched(handle, verts, rays):
    verts = np.asarray(verts)
    k = verts.ndim - 3
    rays = [np.asarray(r) for r in rays]
    batch = np.broadcast_shapes(verts.shape[:k], *(r.shape[:k] for r in rays))
    if all(b == 1 for b in verts.shape[:k]):  # one scene: trust its handle, cast everything at once
        entry = _lookup(handle, verts.reshape(verts.shape[k:]), trust_handle=True)
        flat = [np.ascontiguousarray(np.broadcast_to(r, batch + r.shape[k:]).reshape((-1,) + r.shape[k + 1:]),
                                     dtype=np.float32) for r in rays]
        yield (), entry, flat
        return
    vb = np.broadcast_to(verts, batch + verts.shape[k:])
    rb = [np.broadcast_to(r, batch + r.shape[k:]) for r in rays]
    for i in np.ndindex(*batch):  # a batch of scenes: the static handle cannot tell them apart
        entry = _lookup(-1, vb[i], trust_handle=False)
        yield i, entry, [np.ascontiguousarray(r[i], dtype=np.float32) for r in rb]


def _closest_host(handle, verts, origins, directions):
    k = np.ndim(verts) - 3
    shape = np.broadcast_shapes(*(np.shape(a)[:k] for a in (verts, origins, directions))) \
        + np.shape(origins)[k:-1]
    out = (np.empty(shape, np.float32), np.empty(shape, np.int32), np.empty(shape, np.float32),
           np.empty(shape, np.float32))
    for i, entry, (O, D) in _batched(handle, verts, (origins, directions)):
        for o, r in zip(out, _closest_np(entry, O, D)):
            o[i] = r.reshape(o[i].shape)
    return out


def _any_hit_host(handle, verts, origins, directions, tmax):
    k = np.ndim(verts) - 3
    shape = np.broadcast_shapes(*(np.shape(a)[:k] for a in (verts, origins, directions, tmax))) \
        + np.shape(origins)[k:-1]
    out = np.empty(shape, bool)
    for i, entry, (O, D, tm) in _batched(handle, verts, (origins, directions, tmax[..., None])):
        out[i] = _any_hit_np(entry, O, D, tm[:, 0]).reshape(out[i].shape)
    return out


# --------------------------------------------------------------------------------------------
# traceable queries


def _handle(scene) -> int:
    info = getattr(scene, "info", None)
    h = getattr(info, "handle", -1)
    return int(h) if h is not None else -1


def _operands(scene, origins, directions):
    verts = jax.lax.stop_gradient(jnp.asarray(scene.vertices, jnp.float32))
    o = jax.lax.stop_gradient(jnp.asarray(origins, jnp.float32))
    d = jax.lax.stop_gradient(jnp.asarray(directions, jnp.float32))
    if o.shape[-1:] != (3,) or d.shape[-1:] != (3,):
        raise ValueError(f"embree: origins {o.shape} and directions {d.shape} must end in 3")
    batch = jnp.broadcast_shapes(o.shape[:-1], d.shape[:-1])
    o = jnp.broadcast_to(o, batch + (3,)).reshape(-1, 3)
    d = jnp.broadcast_to(d, batch + (3,)).reshape(-1, 3)
    return verts, o, d, batch


def _known(handle: int, verts):
    """Traced bool: this process holds ``handle``'s Embree scene and ``verts`` match its fingerprint.

    Only the sampled coordinates cross to the host, so while it holds (the usual case) the queries
    skip copying the whole vertex array to the host (~30 ms per call for 1M triangles). Unbatched
    scenes give an unbatched flag even under vmap, hence a real `lax.cond` below.
    """
    if handle < 0:
        return jnp.zeros((), bool)
    sample = verts.reshape(-1)[_sample_index(verts.size)]
    return jax.pure_callback(partial(_known_host, handle, tuple(verts.shape)),
                             jax.ShapeDtypeStruct((), jnp.bool_), sample, vmap_method="expand_dims")


def _known_host(handle, shape, sample):
    sample = np.asarray(sample)
    with _cache_lock:
        entry = _registered.get(handle) or _lazy.get(handle)
    if entry is None or entry.shape != tuple(shape[-3:]):
        return np.zeros(sample.shape[:-1], bool)
    return np.all(sample.view(np.uint32) == entry.sample, axis=-1)


def _entry_of(handle):
    with _cache_lock:
        return _registered.get(handle) or _lazy.get(handle)


def _closest_fast_host(handle, origins, directions):
    o, d = np.asarray(origins), np.asarray(directions)
    shape = np.broadcast_shapes(o.shape[:-1], d.shape[:-1])
    O = np.ascontiguousarray(np.broadcast_to(o, shape + (3,)).reshape(-1, 3), np.float32)
    D = np.ascontiguousarray(np.broadcast_to(d, shape + (3,)).reshape(-1, 3), np.float32)
    entry = _entry_of(handle)
    if entry is None:  # released between the check and this call: report misses, never garbage
        entry = _EMPTY
    return tuple(r.reshape(shape) for r in _closest_np(entry, O, D))


def _any_hit_fast_host(handle, origins, directions, tmax):
    o, d, tm = np.asarray(origins), np.asarray(directions), np.asarray(tmax)
    shape = np.broadcast_shapes(o.shape[:-1], d.shape[:-1], tm.shape)
    O = np.ascontiguousarray(np.broadcast_to(o, shape + (3,)).reshape(-1, 3), np.float32)
    D = np.ascontiguousarray(np.broadcast_to(d, shape + (3,)).reshape(-1, 3), np.float32)
    T = np.ascontiguousarray(np.broadcast_to(tm, shape).reshape(-1), np.float32)
    return _any_hit_np(_entry_of(handle) or _EMPTY, O, D, T).reshape(shape)


class _Empty:
    scene = None
    extent = 1.0


_EMPTY = _Empty()


def closest(scene, origins, directions):
    """Closest triangle hit of each ray (see the module docstring).

    Returns (t float32 (...), prim int32 (...), b1 float32 (...), b2 float32 (...)).
    """
    verts, o, d, batch = _operands(scene, origins, directions)
    n = o.shape[0]
    if verts.shape[0] == 0 or n == 0:
        return (jnp.full(batch, jnp.inf, jnp.float32), jnp.full(batch, -1, jnp.int32),
                jnp.zeros(batch, jnp.float32), jnp.zeros(batch, jnp.float32))
    _modules()
    handle = _handle(scene)
    shapes = (jax.ShapeDtypeStruct((n,), jnp.float32), jax.ShapeDtypeStruct((n,), jnp.int32),
              jax.ShapeDtypeStruct((n,), jnp.float32), jax.ShapeDtypeStruct((n,), jnp.float32))

    def fast(verts, o, d):
        return jax.pure_callback(partial(_closest_fast_host, handle), shapes, o, d, vmap_method="expand_dims")

    def slow(verts, o, d):
        return jax.pure_callback(partial(_closest_host, handle), shapes, verts, o, d, vmap_method="expand_dims")

    if handle < 0:
        t, prim, b1, b2 = slow(verts, o, d)
    else:
        t, prim, b1, b2 = jax.lax.cond(_known(handle, verts), fast, slow, verts, o, d)
    return t.reshape(batch), prim.reshape(batch), b1.reshape(batch), b2.reshape(batch)


def any_hit(scene, origins, directions, tmax):
    """Whether each ray hits a triangle with t in (0, tmax) (see the module docstring). bool (...)."""
    verts, o, d, batch = _operands(scene, origins, directions)
    tm = jax.lax.stop_gradient(jnp.asarray(tmax, jnp.float32))
    tm = jnp.broadcast_to(tm, batch).reshape(-1)
    n = o.shape[0]
    if verts.shape[0] == 0 or n == 0:
        return jnp.zeros(batch, bool)
    _modules()
    handle = _handle(scene)
    shape = jax.ShapeDtypeStruct((n,), jnp.bool_)

    def fast(verts, o, d, tm):
        return jax.pure_callback(partial(_any_hit_fast_host, handle), shape, o, d, tm, vmap_method="expand_dims")

    def slow(verts, o, d, tm):
        return jax.pure_callback(partial(_any_hit_host, handle), shape, verts, o, d, tm, vmap_method="expand_dims")

    if handle < 0:
        occ = slow(verts, o, d, tm)
    else:
        occ = jax.lax.cond(_known(handle, verts), fast, slow, verts, o, d, tm)
    return occ.reshape(batch)
