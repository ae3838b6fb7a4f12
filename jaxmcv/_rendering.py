"""`render(scene, estimator, *, spp, key, tile=None) -> Estimate`: tiles, keys, the image.

The image is cut into tiles of `tile` pixels (the last one padded); each tile runs the estimator
protocol (`jaxmcv.estimators.Estimator`: init, accumulate the tile × spp samples, finalize) as one
wavefront, mapped with `lax.map`, so memory is bounded by the tile, not by the image × spp. A
pixel's samples are the first spp of its one stream (`jaxmcv.sampling`, keyed by the render key,
the pixel and the global sample index), so the image depends neither on the tile size nor on how
`jaxmcv.progressive` splits the samples into passes.
"""

from __future__ import annotations

import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, Key, UInt32

from . import _xla, distributed
from ._argtypes import MAX_SPP
from .errors import RenderError, UnfittedWarning, VarianceUnavailableWarning
from .estimators._base import Batch, Estimator
from .estimators._blocks import inverse
from .sampling import allocation_uniforms, pixel_samples, stream_seed
from .model import Scene, for_jit as _for_jit

# Samples per tile when `tile` is not given: large enough to amortise dispatch, small enough that
# every per-sample array of a tile stays in the tens of MB.
SAMPLES_PER_TILE = 1 << 15


class Estimate(eqx.Module):
    """A rendered image. rgb and variance (H, W, 3), linear; stats: {name: (H, W)}."""

    rgb: Float[Array, "H W 3"]
    variance: Float[Array, "H W 3"]
    stats: dict


# A sample variance needs two samples: below this many per pixel the variance is unavailable, and
# every render path returns it as NaN with a VarianceUnavailableWarning (never a silent 0).
MIN_VARIANCE_SPP = 2


def variance_or_nan(variance, spp: int):
    """`variance` if `spp` (static) samples per pixel can estimate it, else NaN (and a warning)."""
    if spp >= MIN_VARIANCE_SPP:
        return variance
    warnings.warn(f"spp={spp}: a variance needs at least {MIN_VARIANCE_SPP} samples per pixel, so the "
                  f"variance is NaN (unavailable)", VarianceUnavailableWarning, stacklevel=3)
    return jnp.full_like(variance, jnp.nan) if isinstance(variance, jax.Array) else np.full_like(variance, np.nan)


def warn_fits(scene, estimator, spp: int, stats: dict | None = None) -> None:
    """`Estimator.fit_warnings` as `UnfittedWarning`s: before a render (stats None) or after one
    whose stats are concrete (under jit they are tracers, and only the budget check speaks)."""
    if stats is not None and any(isinstance(v, jax.core.Tracer) for v in stats.values()):
        return
    for message in estimator.fit_warnings(scene, int(spp), stats):
        warnings.warn(message, UnfittedWarning, stacklevel=3)


def default_tile(num_pixels: int, spp: int) -> int:
    """At most SAMPLES_PER_TILE samples per tile, and tiles of equal size, so that the last one
    is not mostly padding (2304 pixels at 32 spp: 3 tiles of 768, not 3 of 1024)."""
    cap = int(max(1, min(num_pixels, SAMPLES_PER_TILE // max(spp, 1))))
    tiles = -(-num_pixels // cap)
    return -(-num_pixels // tiles)


def _is_count(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


_UNCHECKED = object()


def check_render_args(scene: Scene, spp, tile, estimator=_UNCHECKED) -> None:
    """Host-side validation, before anything is traced."""
    if not isinstance(scene, Scene):
        raise RenderError(f"scene must be a jaxmcv.Scene (from jaxmcv.load_scene), got {type(scene).__name__}")
    if estimator is not _UNCHECKED and not isinstance(estimator, Estimator):
        raise RenderError(f"estimator must be a jaxmcv estimator such as jaxmcv.MC(), jaxmcv.RMC() or "
                          f"jaxmcv.MCV(), got {estimator!r}")
    if not _is_count(spp) or spp <= 0:
        raise RenderError(f"spp must be a positive integer, got {spp!r}")
    if spp > MAX_SPP:
        raise RenderError(f"spp {spp} is more than jaxmcv renders: at most {MAX_SPP} (2^30) samples per pixel, "
                          "as sample indices are int32")
    if tile is not None and (not _is_count(tile) or tile <= 0):
        raise RenderError(f"tile must be a positive integer number of pixels, got {tile!r}")
    if not scene.has_lights:
        raise RenderError(f"{scene.info.source}: the scene has no lights, so there is nothing to render "
                          "(direct illumination only)")
    if estimator is not _UNCHECKED:
        estimator.guarded()  # concrete parameters outside their domain: a RenderError naming them
        estimator.check(scene)
        estimator.check_budget(int(spp))


def check_key(key) -> None:
    """A jax.random key: typed (jax.random.key) or legacy uint32 (2,) (jax.random.PRNGKey)."""
    ok = isinstance(key, jax.Array) and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ()
                                         or key.dtype == jnp.uint32 and key.shape == (2,))
    if not ok:
        raise RenderError(f"key must be a jax.random key such as jax.random.key(0), got {key!r}")


def resolve_tile(estimator, resolution, spp: int, tile: int | None) -> int:
    """The tile size a render uses: `tile` or `default_tile`, at most the image (its slots in the
    estimator's `Estimator.pixel_layout`), rounded up to a multiple of the estimator's
    `Estimator.tile_group` (MCV's blocks: a tile holds whole blocks)."""
    W, H = resolution
    order = estimator.pixel_layout(resolution)
    slots = W * H if order is None else len(order)
    g = estimator.tile_group
    t = min(int(tile or default_tile(slots, spp)), slots)
    return -(-t // g) * g


def tile_pixels(num: int, tile: int, devices: int = 1, order=None) -> Int[Array, "T tile"]:
    """Pixel ids in tiles of `tile` (T, tile), T a multiple of `devices`: ``order`` (slot → pixel id,
    `Estimator.pixel_layout`; default row-major 0 .. num − 1), the last tiles padded by repeating
    its last slot."""
    ids = np.arange(num, dtype=np.int32) if order is None else np.asarray(order, np.int32)
    T = devices * -(-ids.size // (tile * devices))
    return jnp.asarray(np.concatenate([ids, np.full(T * tile - ids.size, ids[-1], np.int32)]).reshape(T, tile))


def _callbacks_share_a_device(tracer: str | None) -> bool:
    """Whether this process's tiles would call `tracer`'s host callbacks from several CPU devices.
    JAX's pure_callback first moves every operand onto the first CPU device; a device that calls
    back while that one is also inside a callback then waits for it forever (seen with
    ``--xla_force_host_platform_device_count=2``, JAX 0.10, a tile's worth of rays)."""
    return tracer == "embree" and jax.default_backend() == "cpu" and len(jax.local_devices()) > 1


def resolve_devices(devices, tracer: str | None = None) -> int:
    """How many devices a render splits its tiles over: all local ones for None, else 1 .. their
    number (a RenderError otherwise); after `jaxmcv.distributed.initialize`, every process's.

    ``tracer`` is the scene's: the Embree tracer (a host callback) renders on one CPU device
    (`_callbacks_share_a_device`): None then means 1, and more is refused rather than left to hang."""
    one_host_device = _callbacks_share_a_device(tracer)
    if distributed.multiprocess():
        have = jax.device_count()
        if devices not in (None, have):
            raise RenderError(f"devices must be all {have} devices of the {jax.process_count()} processes "
                              f"(or None) in a distributed render, got {devices!r}")
        if one_host_device:
            raise RenderError(f"the embree tracer cannot render on {len(jax.local_devices())} CPU devices per process "
                              "(JAX's host callbacks deadlock there): start each process with one CPU device, "
                              "or load the scene with tracer='jax'")
        return have
    have = len(jax.local_devices())
    if devices is None:
        return 1 if one_host_device else have
    if not _is_count(devices) or not 1 <= devices <= have:
        raise RenderError(f"devices must be an integer 1 .. {have} (this process has {have} local "
                          f"{jax.default_backend()} device{'s' * (have != 1)}), got {devices!r}")
    if one_host_device and devices > 1:
        raise RenderError(f"devices={devices}: the embree tracer renders on one CPU device (JAX's host callbacks, "
                          "called from several CPU devices, deadlock); use devices=1, or load the scene with "
                          "tracer='jax' to split the tiles over the devices")
    return int(devices)


def tile_sharding(devices: int):
    """The sharding of per-tile arrays (T, ...) over `devices` local devices (None for one)."""
    if devices == 1:
        return None
    pool = jax.devices() if distributed.multiprocess() else jax.local_devices()
    mesh = jax.sharding.Mesh(np.array(pool[:devices]), ("tiles",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("tiles"))


def map_tiles(fn, xs, devices: int = 1):
    """``lax.map(fn, xs)`` over the leading (tile) axis of the pytree `xs`. With devices > 1 the
    tiles are split evenly over that many local devices (`jax.shard_map` over a 1-D mesh), each
    mapping its share with the same per-tile program, so the image is that of one device; `fn`'s
    closed-over values (the scene, the estimator) are replicated."""
    if devices == 1:
        return jax.lax.map(fn, xs)
    sharding = tile_sharding(devices)
    return jax.shard_map(lambda x: jax.lax.map(fn, x), mesh=sharding.mesh, in_specs=sharding.spec,
                         out_specs=sharding.spec, check_vma=False)(xs)


def untile(a, num: int, resolution, order=None):
    """A per-pixel array in tiles (T, tile, ...) as an image (H, W, ...); ``order`` as in
    `tile_pixels` (each pixel read from its real slot, `_blocks.inverse`)."""
    W, H = resolution
    flat = a.reshape((-1,) + a.shape[2:])
    flat = flat[:num] if order is None else flat[jnp.asarray(inverse(np.asarray(order), num))]
    return flat.reshape((H, W) + a.shape[2:])


def draw(seed: UInt32[Array, "2"], pixels: Int[Array, " P"], index: Int[Array, " S"], valid, estimator) -> Batch:
    """The samples with global indices `index` of each pixel's stream for `estimator` (its
    sampler and replicates), as a `Batch`."""
    sampler, R = estimator.sampler, estimator.replicates
    u = jax.vmap(lambda p: pixel_samples(seed, p, index, sampler, R))(pixels)
    t = jax.vmap(lambda p: allocation_uniforms(seed, p, index, R))(pixels)
    return Batch(u=u, t=t.astype(u.dtype), index=index, valid=valid)


@_xla.jit(static_argnames=("spp", "tile", "guard", "devices"))
def _render(scene: Scene, estimator, key, spp: int, tile: int, guard: bool = True, devices: int = 1) -> Estimate:
    # Traced parameters are checked when the program runs; concrete ones were checked on the host
    # (`Estimator.needs_guard`), and the program then holds no host callback.
    estimator = (estimator.guarded() if guard else estimator).refusing_gradients()
    num = scene.resolution[0] * scene.resolution[1]
    seed = stream_seed(key)
    index = jnp.arange(spp, dtype=jnp.int32)
    valid = jnp.ones((spp,), bool)

    def one_tile(pix):
        state = estimator.init(scene, pix)
        state = estimator.accumulate(scene, state, pix, draw(seed, pix, index, valid, estimator))
        return estimator.finalize(scene, state, pix)

    order = estimator.pixel_layout(scene.resolution)
    rgb, var, stats = map_tiles(one_tile, tile_pixels(num, tile, devices, order), devices)
    img = lambda a: untile(a, num, scene.resolution, order)  # noqa: E731
    return Estimate(rgb=img(rgb), variance=img(var), stats={k: img(v) for k, v in stats.items()})


def _whole(est: Estimate) -> Estimate:
    """`est` itself, or in a distributed render (where the image spans the processes) all of it."""
    if not distributed.multiprocess():
        return est
    return Estimate(*distributed.gather((est.rgb, est.variance, est.stats)))


def render(scene: Scene, estimator, *, spp: int, key: Key[Array, ""], tile: int | None = None,
           devices: int | None = None) -> Estimate:
    """Render `scene` with `estimator` at `spp` samples per pixel, every CV fitted on all of them.

    Args:
      scene: from `jaxmcv.load_scene`.
      estimator: e.g. `jaxmcv.MC(light_sampler="power")`.
      spp: samples per pixel (static).
      key: a `jax.random` key; the same key gives the same image.
      tile: pixels per wavefront (static); default ≈ 32k samples per tile. The result does not
        depend on it.
      devices: how many local devices the tiles are split over (static; default all of
        `jax.local_devices()`). The result does not depend on it either.

    Returns an `Estimate` with rgb (H, W, 3), variance (H, W, 3) (of the pixel estimate) and stats.
    At spp = 1 the variance is NaN, with a `VarianceUnavailableWarning` (it needs 2 samples). An
    `UnfittedWarning` says when the budget fits no CV, or (outside jit) when most went unfitted.

    Many keys: ``jax.vmap`` over `key` (inside your `jax.jit`) or ``lax.map`` over keys costs about
    a loop of renders. (Vmapped generically, the CPU BVH traversal's one while loop over all rays
    would step every lane until the longest is done and select over its whole carried output
    arrays at every node visit; it carries a batching rule that traverses the batch as one flat
    batch of rays instead, `geometry._traverse`.) `jaxmcv.sweep` renders keys × parameter grids in
    one program and scores them.
    """
    check_render_args(scene, spp, tile, estimator)
    check_key(key)
    tile = resolve_tile(estimator, scene.resolution, spp, tile)
    devices = resolve_devices(devices, scene.tracer)
    warn_fits(scene, estimator, spp)
    est = _render(_for_jit(scene), estimator, key, int(spp), tile, estimator.needs_guard(), devices)
    est = _whole(est)
    warn_fits(scene, estimator, spp, est.stats)
    return est if spp >= MIN_VARIANCE_SPP else Estimate(est.rgb, variance_or_nan(est.variance, spp), est.stats)


def compile_render(scene: Scene, estimator, *, spp: int, tile: int | None = None, devices: int | None = None):
    """Ahead-of-time compile a render: returns (fn(key) -> Estimate, compile seconds).

    The returned function runs the compiled executable only, so timing it measures rendering alone.
    devices: as `render`'s.
    """
    check_render_args(scene, spp, tile, estimator)
    tile = resolve_tile(estimator, scene.resolution, spp, tile)
    warn_fits(scene, estimator, spp)
    t0 = time.perf_counter()
    scene = _for_jit(scene)
    compiled = _render.lower(scene, estimator, jax.random.key(0), int(spp), tile, estimator.needs_guard(),
                             resolve_devices(devices, scene.tracer)).compile()
    seconds = time.perf_counter() - t0

    def run(key):
        est = compiled(scene, estimator, key)
        est = _whole(est)
        return est if spp >= MIN_VARIANCE_SPP else Estimate(est.rgb, variance_or_nan(est.variance, spp), est.stats)
    return run, seconds
