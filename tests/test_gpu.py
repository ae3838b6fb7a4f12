"""The accelerator path (issue 18): on a GPU the same code renders with the JAX tracer, and its image
agrees with the CPU's in distribution. Skipped, with the reason, where JAX finds no accelerator."""

import jax
import numpy as np
import pytest

import jaxmcv

ACCELERATOR = jax.default_backend() != "cpu"
pytestmark = pytest.mark.skipif(not ACCELERATOR, reason="no accelerator: jax.default_backend() is 'cpu' "
                                                        "(install the cuda extra on a GPU machine)")


def test_gpu_render_agrees_with_the_cpu():
    """MC tree on cornell-box:lights=40, 8x8 at 256 spp on the accelerator and on the CPU with
    independent keys: the per-pixel difference of the green channel over its standard error (from
    both variance estimates) has mean ≈ 0 and spread ≈ 1 (one channel: the pixels' z's are
    independent, the channels of one pixel are not; |mean z| < 4/sqrt(n); spread within 25%: loose,
    as n = 64)."""
    scene = jaxmcv.load_scene("cornell-box:lights=40", resolution=(8, 8))
    est = jaxmcv.MC(light_sampler="tree", sampler="independent")
    gpu = jaxmcv.render(scene, est, spp=256, key=jax.random.key(1), devices=1)
    with jax.default_device(jax.devices("cpu")[0]):
        cpu = jaxmcv.render(jax.device_put(scene, jax.devices("cpu")[0]), est, spp=256, key=jax.random.key(2),
                            devices=1)
    g = 1
    z = (np.asarray(gpu.rgb)[..., g] - np.asarray(cpu.rgb)[..., g]) / np.sqrt(
        np.asarray(gpu.variance)[..., g] + np.asarray(cpu.variance)[..., g])
    z = z[np.isfinite(z)]
    assert abs(z.mean()) < 4 / np.sqrt(z.size) and 0.75 < z.std() < 1.25


def test_the_embree_tracer_is_not_the_default_on_an_accelerator():
    assert jaxmcv.load_scene("cornell-box", resolution=(4, 4)).tracer == "jax"
