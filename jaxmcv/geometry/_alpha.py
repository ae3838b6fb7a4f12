"""Alpha cut-outs: pbrt-v4's stochastic alpha test, wrapped around either ray caster.

The rule (pbrt-v4, ``GeometricPrimitive::Intersect``): a hit on a primitive of alpha a (its constant,
or its float texture at the hit's uv) is kept when a >= 1; when a <= 0 it is ignored; otherwise it
is kept iff u <= a, where u in [0, 1) is a hash of the ray's origin and direction (pbrt-v4's
``HashFloat(r.o, r.d)``; here `jaxmcv.sampling.hash_unit` of their float32 bits). So a ray keeps
every surface of alpha >= u and passes through the others: deterministic per ray, and over rays
(each camera jitter, light sample or BSDF direction gives another u) a surface of alpha a stops a
fraction a of them. pbrt-v4 applies it to every ray (camera, BSDF and shadow rays), and so does
this module, through `trace` and `occluded`. The hash is not pbrt-v4's own (its rays live in its
render space anyway), so images agree with pbrt-v4's in distribution, not sample by sample. Nor
are they bit-stable across programs that round a ray differently (another tracer wrapped around
the integrand, say): a 1-ulp change of a ray changes its u. Tiles and passes do not change the
rays.

How. The traversal (`_traverse`, or Embree) is left as it is: ``cast`` finds the closest hit, the
test runs here on that one hit (with `jaxmcv.model.lookup`, the texture code materials use), and a
ray whose hit is ignored is cast again from just past it (`offset_origin` of the hit point, the
side the ray goes to, as pbrt-v4's ``SpawnRay``), with the same direction, the distances summed,
and its next hit tested with the new ray's own u, as pbrt-v4 recurses with the spawned ray (so two
stacked layers of alpha a1 and a2 let about (1 - a1)(1 - a2) of the rays through; one u for the
whole ray would let 1 - max(a1, a2) through). A `lax.while_loop` repeats this until every ray has kept a hit or
missed: exact, whatever the number of cut-out layers a ray crosses. Each rejection moves a ray past
one primitive, so it runs at most P + 1 times (P the primitives), which bounds the loop; a ray still
unresolved then (only a ray that keeps re-hitting a surface, which the offset prevents) reports a
miss. Rays that are done are recast, until the last one is, as one ray far outside the scene that
points away from it, so they cost the traversal one node each. `occluded` runs the same loop and
stops a ray at its first kept hit before tmax, or at its first hit past tmax. (Running the any-hit
query first, to settle the rays with nothing before tmax, measured slower: benchmarks/RESULTS.md,
"Alpha cut-outs".)

Analytic shapes: a disk has a constant alpha (no uvs); spheres are opaque (the loader refuses alpha
on them).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax

from ..model import lookup
from ..sampling import hash_unit
from ._hit import Hit, choose, miss
from ._offset import offset_origin, surface_point

_TAG = 0x616C7068  # "alph": the hash's own stream


def ray_uniform(o, d):
    """u in [0, 1) of each ray (N,): the hash of its origin's and direction's float32 bits."""
    words = lax.bitcast_convert_type(jnp.concatenate([o, d], -1).astype(jnp.float32), jnp.uint32)
    return hash_unit(words, _TAG)


def alpha_at(scene, hit: Hit):
    """The alpha of each (valid) hit (N,): its primitive's constant, or its texture's channel 0 at the
    hit's uv."""
    al = scene.alpha
    T = scene.num_triangles
    prim = jnp.maximum(hit.primitive, 0)
    a = al.value[prim]
    if T > 0 and scene.textures.offset.shape[0] > 0:
        ti = jnp.minimum(prim, T - 1)
        uvs = (scene.uvs if al.uvs is None else al.uvs)[ti]  # (N, 3, 2)
        b1, b2 = hit.barycentrics[:, 0], hit.barycentrics[:, 1]
        uv = (1 - b1 - b2)[:, None] * uvs[:, 0] + b1[:, None] * uvs[:, 1] + b2[:, None] * uvs[:, 2]
        tex = al.texture[prim]
        val = jax.vmap(lookup, in_axes=(None, 0, 0))(scene.textures, tex, uv)[:, 0]
        a = jnp.where((tex >= 0) & (hit.primitive < T), val.astype(a.dtype), a)
    return a


def kept(scene, hit: Hit, u):
    """pbrt-v4's test: whether each hit counts (a > 0 and u <= a; so always for a >= 1)."""
    a = alpha_at(scene, hit)
    return (a > 0) & (u <= a)


def _dead_ray(scene, dtype):
    """A ray outside every BVH box, pointing away: what finished rays are recast as (one node each)."""
    far = 2 * jnp.asarray(scene.bvh.scale, dtype) + 1
    return jnp.full(3, far, dtype), jnp.ones(3, dtype)


def _bound(scene) -> int:
    return scene.num_triangles + scene.num_shapes + 1


def _recast(scene, cast, oc, d, done):
    o_dead, d_dead = _dead_ray(scene, oc.dtype)
    oq = jnp.where(done[:, None], o_dead, oc)
    dq = jnp.where(done[:, None], d_dead, d)
    return cast(oq, dq), oq, dq


def _past(scene, hit: Hit, oq, dq, d):
    """Origins just past each hit, on the side the ray goes to."""
    p, scale = surface_point(scene, hit, oq, dq)
    return offset_origin(p, hit.normal, d, scale)


def trace(scene, o, d, cast) -> Hit:
    """The closest kept hit of each flat ray (N, 3): ``cast(o, d)`` is the closest-hit query (a flat
    `Hit`), repeated past the ignored hits (module doc). t is along the original ray."""
    N = o.shape[0]
    init = cast(o, d)  # the first cast outside the loop: its structure (dtypes) seeds the carry
    ok0 = (init.primitive < 0) | kept(scene, init, ray_uniform(o, d))
    best = choose(ok0, init, miss((N,), init.t.dtype))
    oc = jnp.where(ok0[:, None], o, _past(scene, init, o, d, d))
    tacc = jnp.where(ok0, 0.0, init.t).astype(init.t.dtype)

    def body(s):
        k, oc, tacc, done, best = s
        h, oq, dq = _recast(scene, cast, oc, d, done)
        ok = ~done & ((h.primitive < 0) | kept(scene, h, ray_uniform(oc, d)))   # the spawned ray's hash
        rej = ~done & ~ok
        oc = jnp.where(rej[:, None], _past(scene, h, oq, dq, d), oc)   # from this cast's own t
        h = dataclasses.replace(h, t=tacc + h.t)
        best = choose(ok, h, best)
        tacc = jnp.where(rej, h.t, tacc)
        return k + 1, oc, tacc, done | ok, best

    s = (jnp.int32(1), oc, tacc, ok0, best)
    if N > 0:
        s = lax.while_loop(lambda s: (s[0] < _bound(scene)) & ~jnp.all(s[3]), body, s)
    return s[4]


def occluded(scene, o, d, tmax, cast):
    """Whether each flat ray keeps a hit at t in (0, tmax): the closest-hit loop of `trace`, up to
    the first kept hit or past tmax."""
    done = jnp.zeros(o.shape[0], bool)
    if o.shape[0] == 0:
        return done

    def body(s):
        k, oc, rem, done, occ = s
        h, oq, dq = _recast(scene, cast, oc, d, done)
        inside = ~done & (h.t < rem)
        hit = inside & kept(scene, h, ray_uniform(oc, d))   # the spawned ray's hash, as pbrt-v4
        occ = occ | hit
        done = done | ~inside | hit
        oc = jnp.where(done[:, None], oc, _past(scene, h, oq, dq, d))
        rem = jnp.where(done, rem, rem - h.t)
        return k + 1, oc, rem, done, occ

    s = (jnp.int32(0), o, jnp.asarray(tmax, o.dtype), done, jnp.zeros_like(done))
    s = lax.while_loop(lambda s: (s[0] < _bound(scene)) & ~jnp.all(s[3]), body, s)
    return s[4]

