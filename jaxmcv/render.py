"""`render(scene, estimator, *, spp, key, tile=None) -> Estimate`: tiles, keys, the image.

The image is cut into tiles of `tile` pixels (the last one padded); each tile is one wavefront of
tile × spp samples, mapped with `lax.map`, so memory is bounded by the tile, not by the image × spp.
A pixel's samples come from `fold_in(key, pixel)` only (jaxmcv.sampling), so the image does not
depend on the tile size.

An estimator is an `eqx.Module` with static configuration and one method,
`estimate(scene, pixels (P,), u (P, spp, DIM)) -> (rgb (P, 3), variance (P, 3), stats {name: (P,)})`,
where `variance` estimates the variance of the pixel's estimate (not of one sample).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Key

from .errors import RenderError
from .sampling import pixel_samples
from .scene._model import Scene, SceneInfo

# Samples per tile when `tile` is not given: large enough to amortise dispatch, small enough that
# every per-sample array of a tile stays in the tens of MB.
SAMPLES_PER_TILE = 1 << 15


class Estimate(eqx.Module):
    """A rendered image. rgb and variance (H, W, 3), linear; stats: {name: (H, W)}."""

    rgb: Float[Array, "H W 3"]
    variance: Float[Array, "H W 3"]
    stats: dict


def default_tile(num_pixels: int, spp: int) -> int:
    return int(max(1, min(num_pixels, SAMPLES_PER_TILE // max(spp, 1))))


def check_render_args(scene: Scene, spp, tile) -> None:
    """Host-side validation, before anything is traced."""
    if not isinstance(scene, Scene):
        raise RenderError(f"scene must be a jaxmcv.Scene (from jaxmcv.load_scene), got {type(scene).__name__}")
    if isinstance(spp, bool) or not isinstance(spp, int) or spp <= 0:
        raise RenderError(f"spp must be a positive integer, got {spp!r}")
    if tile is not None and (isinstance(tile, bool) or not isinstance(tile, int) or tile <= 0):
        raise RenderError(f"tile must be a positive integer number of pixels, got {tile!r}")
    if scene.num_lights == 0:
        raise RenderError(f"{scene.info.source}: the scene has no lights, so there is nothing to render "
                          "(direct illumination only)")


@functools.partial(jax.jit, static_argnames=("spp", "tile"))
def _render(scene: Scene, estimator, key, spp: int, tile: int) -> Estimate:
    W, H = scene.resolution
    num = W * H
    num_tiles = -(-num // tile)
    pixels = jnp.arange(num_tiles * tile, dtype=jnp.int32).reshape(num_tiles, tile)
    sampler = getattr(estimator, "sampler", "independent")

    def one_tile(pix):
        u = jax.vmap(lambda p: pixel_samples(jax.random.fold_in(key, p), spp, sampler))(pix)
        return estimator.estimate(scene, jnp.minimum(pix, num - 1), u)

    rgb, var, stats = jax.lax.map(one_tile, pixels)
    img = lambda a: a.reshape((num_tiles * tile,) + a.shape[2:])[:num].reshape((H, W) + a.shape[2:])  # noqa: E731
    return Estimate(rgb=img(rgb), variance=img(var), stats={k: img(v) for k, v in stats.items()})


def _for_jit(scene: Scene) -> Scene:
    """The scene with its static metadata reduced to what tracing needs (the tracer handle), so
    scenes of equal sizes share one compilation."""
    import dataclasses

    info = scene.info
    if info is None or (not info.name and not info.source and not info.warnings):
        return scene
    return dataclasses.replace(scene, info=SceneInfo(name="", source="", warnings=(), bounds=((0.0,) * 3,) * 2,
                                                     handle=info.handle))


def render(scene: Scene, estimator, *, spp: int, key: Key[Array, ""], tile: int | None = None) -> Estimate:
    """Render `scene` with `estimator` at `spp` samples per pixel.

    Args:
      scene: from `jaxmcv.load_scene`.
      estimator: e.g. `jaxmcv.MC(light_sampler="power")`.
      spp: samples per pixel (static).
      key: a `jax.random` key; the same key gives the same image.
      tile: pixels per wavefront (static); default ≈ 32k samples per tile. The result does not
        depend on it.

    Returns an `Estimate` with rgb (H, W, 3), variance (H, W, 3) (of the pixel estimate) and stats.
    """
    check_render_args(scene, spp, tile)
    W, H = scene.resolution
    tile = tile or default_tile(W * H, spp)
    return _render(_for_jit(scene), estimator, key, spp, min(tile, W * H))


def compile_render(scene: Scene, estimator, *, spp: int, tile: int | None = None):
    """Ahead-of-time compile a render: returns (fn(key) -> Estimate, compile seconds).

    The returned function runs the compiled executable only, so timing it measures rendering alone.
    """
    import time

    check_render_args(scene, spp, tile)
    W, H = scene.resolution
    tile = min(tile or default_tile(W * H, spp), W * H)
    t0 = time.perf_counter()
    scene = _for_jit(scene)
    compiled = _render.lower(scene, estimator, jax.random.key(0), spp, tile).compile()
    seconds = time.perf_counter() - t0
    return (lambda key: compiled(scene, estimator, key)), seconds
