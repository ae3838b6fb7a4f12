"""Plain MC rendering against oracles: Lambert's polygon formula and an exhaustive sum over lights.

Statistical assertions use fixed keys. A pixel's estimate is a mean of spp i.i.d. samples, so by
the CLT (spp >= 256 here) (estimate − truth) / standard error is close to N(0, 1); the aggregate
over all pixels must lie within 3 standard errors, and no single pixel beyond 5 (with 64–256
pixels a Gaussian exceeds 5σ somewhere with probability < 1e-4).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from conftest import glossy_scene
from jaxmcv.errors import RenderError
from jaxmcv.estimators._mc import MC
from jaxmcv.estimators._mis import mis_weight, resolve_mis
from jaxmcv.integrand import light_contribution, primary, raster_positions
from jaxmcv._rendering import render
from jaxmcv.sampling import DIM, pixel_samples, stream_seed
from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, build_scene, look_at

RHO = 0.8
L_EMIT = (5.0, 3.0, 1.0)


def lit_plane_scene(half_size: float, height: float = 1.0, res=(8, 8)):
    """A diffuse plane y = 0 (reflectance RHO) under one square emitter facing down."""
    plane = RawMesh(np.array([[-4, 0, -4], [4, 0, -4], [4, 0, 4], [-4, 0, 4]], float),
                    np.array([[0, 2, 1], [0, 3, 2]]), 0, source="plane")
    s = half_size
    quad = RawMesh(np.array([[-s, height, -s], [s, height, -s], [s, height, s], [-s, height, s]], float) + [0.3, 0, 0.1],
                   np.array([[0, 1, 2], [0, 2, 3]]), 1, emission=L_EMIT, source="emitter")
    cam = RawCamera(look_at((0, 0.5, 0), (0, 0, 0), (0, 0, 1)), 60.0, res)
    mats = [RawMaterial("diffuse", name="plane", reflectance=(RHO,) * 3), RawMaterial("diffuse", name="black", reflectance=(0, 0, 0))]
    return build_scene(RawScene([plane, quad], mats, cam, source="lit-plane-test"))


def polygon_irradiance(x: np.ndarray, n: np.ndarray, verts: np.ndarray) -> float:
    """Lambert's formula: irradiance at x (normal n) from a unit-radiance polygon (any winding)."""
    R = verts - x
    R /= np.linalg.norm(R, axis=1, keepdims=True)
    total = 0.0
    for i in range(len(R)):
        a, b = R[i], R[(i + 1) % len(R)]
        c = np.cross(a, b)
        total += math.acos(np.clip(a @ b, -1, 1)) * (c @ n) / np.linalg.norm(c)
    return abs(total) / 2.0


def footprint_points(scene, sub=8):
    """Where camera rays through a sub x sub grid of each pixel meet the plane y = 0: points
    (H·W·sub², 3), pixel-major, and the shape (H, W, sub²) to average them per pixel."""
    from jaxmcv.model import generate_ray

    W, H = scene.resolution
    g = (np.arange(sub) + 0.5) / sub
    j, i, a, b = np.meshgrid(np.arange(H), np.arange(W), g, g, indexing="ij")
    raster = np.stack([i + a, j + b], axis=-1).reshape(-1, 2)
    o, d = (np.asarray(x, float) for x in jax.vmap(generate_ray, in_axes=(None, 0))(scene.camera, jnp.asarray(raster)))
    return o + (-o[:, 1:2] / d[:, 1:2]) * d, (H, W, sub * sub)


def oracle_image(scene, verts, sub=8):
    """Pixel values: mean over a sub x sub grid of footprint points of ρ/π · L · E(x)."""
    x, shape = footprint_points(scene, sub)
    E = np.array([polygon_irradiance(p, np.array([0.0, 1.0, 0.0]), verts) for p in x]).reshape(shape)
    return RHO / math.pi * np.asarray(L_EMIT) * E.mean(axis=-1)[..., None]


def assert_matches(est, truth, what):
    rgb, var = np.asarray(est.rgb, float), np.asarray(est.variance, float)
    se = np.sqrt(np.maximum(var, 1e-30))
    z = (rgb - truth) / se
    agg = (rgb - truth).sum() / math.sqrt(var.sum())
    assert abs(agg) < 3, f"{what}: aggregate error {agg:.2f} standard errors"
    assert np.abs(z).max() < 5, f"{what}: worst pixel {np.abs(z).max():.2f} standard errors"


@pytest.mark.parametrize("half_size", [0.5, 0.05, 0.005])
def test_lambert_polygon_oracle(half_size):
    scene = lit_plane_scene(half_size)
    s = half_size
    verts = np.array([[-s, 1, -s], [s, 1, -s], [s, 1, s], [-s, 1, s]], float) + [0.3, 0, 0.1]
    truth = oracle_image(scene, verts)
    for sampler in ("uniform", "power"):
        est = render(scene, MC(light_sampler=sampler, sampler="independent"), spp=256, key=jax.random.key(1))
        assert_matches(est, truth, f"{sampler}, half size {half_size}")


def exhaustive_reference(scene, spp, key):
    """Unbiased reference by summing F̂(x, l, y) over every light at every primary sample."""
    W, H = scene.resolution
    pix = jnp.arange(W * H)
    u = jax.vmap(lambda p: pixel_samples(stream_seed(key), p, jnp.arange(spp)))(pix).reshape(-1, DIM)
    surf = primary(scene, raster_positions(jnp.repeat(pix, spp), u, W))
    N = scene.num_lights

    def per_light(acc, l):
        ls = light_contribution(scene, surf, jnp.full(u.shape[0], l), u)
        return acc + ls.F, None

    total, _ = jax.lax.scan(per_light, jnp.zeros((u.shape[0], 3)), jnp.arange(N))
    v = (surf.Le + total).reshape(W * H, spp, 3)
    mean = v.mean(1)
    var = v.var(1, ddof=1) / spp
    return mean.reshape(H, W, 3), var.reshape(H, W, 3)


@pytest.fixture(scope="module")
def many_light_scene():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(8, 8))


@pytest.mark.slow
def test_unbiased_against_exhaustive_sum(many_light_scene):
    scene = many_light_scene
    ref, ref_var = exhaustive_reference(scene, 256, jax.random.key(7))
    # The box has occluders and one-sided emitters that many shading points see from behind or
    # edge-on (wall and ceiling emitters from their own surfaces), where the tree's importance is 0.
    for sampler in ("uniform", "power", "tree"):
        est = render(scene, MC(light_sampler=sampler, sampler="independent"), spp=512, key=jax.random.key(3))
        diff = np.asarray(est.rgb) - np.asarray(ref)
        var = np.asarray(est.variance) + np.asarray(ref_var)
        _assert_within_se(sampler, diff, var, diff.sum() / math.sqrt(var.sum()))
    # The stratified sampler (sort-free permutations, jaxmcv.sampling): 32 renders of 64 spp (a full
    # 8x8 grid per 2-D pair), the standard error from their spread (the per-render variance
    # estimate assumes i.i.d. samples), same thresholds (with 31 degrees of freedom a correct
    # sampler exceeds 5 SE in one of the 192 pixel-channels with probability ≈ 0.4%).
    R = 32
    imgs = np.stack([np.asarray(render(scene, MC(light_sampler="tree", sampler="stratified"), spp=64,
                                       key=jax.random.key(100 + r)).rgb) for r in range(R)])
    diff = imgs.mean(0) - np.asarray(ref)
    var = imgs.var(0, ddof=1) / R + np.asarray(ref_var)
    agg_r = imgs.sum(axis=(1, 2, 3))
    agg = (agg_r.mean() - float(np.sum(ref))) / math.sqrt(agg_r.var(ddof=1) / R + float(np.sum(ref_var)))
    _assert_within_se("stratified", diff, var, agg)


def _assert_within_se(what, diff, var, agg):
    """The image's aggregate error ``agg`` (in SE) within 3, every pixel-channel's diff within 5 SE."""
    assert abs(agg) < 3, f"{what}: aggregate {agg:.2f} SE"
    z = diff / np.sqrt(np.maximum(var, 1e-30))
    assert np.abs(z).max() < 5, f"{what}: worst pixel {np.abs(z).max():.2f} SE"


def test_determinism_and_tile_independence(many_light_scene):
    scene = many_light_scene
    a = render(scene, MC(sampler="independent"), spp=4, key=jax.random.key(0))
    b = render(scene, MC(sampler="independent"), spp=4, key=jax.random.key(0))
    c = render(scene, MC(sampler="independent"), spp=4, key=jax.random.key(0), tile=5)
    d = render(scene, MC(sampler="independent"), spp=4, key=jax.random.key(1))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_allclose(a.rgb, c.rgb, rtol=1e-6, atol=1e-7)
    assert not np.array_equal(a.rgb, d.rgb)


def test_mis_auto_is_power_on_glossy_scenes_and_none_on_diffuse_ones():
    """`mis="auto"` (every estimator's default) resolves from the scene's static material kinds, and
    renders exactly as the mode it resolves to (the same program: bit for bit)."""
    box, plates = (jaxmcv.load_scene(s, resolution=(4, 4)) for s in ("cornell-box", "veach-mis"))
    assert resolve_mis("auto", box) == "none" and resolve_mis("auto", plates) == "power"
    assert resolve_mis("auto", glossy_scene()) == "power"
    assert all(resolve_mis(m, plates) == m for m in ("none", "balance", "power"))
    assert MC(sampler="independent").mis == "auto" and jaxmcv.RMC(sampler="independent").mis == "auto" and jaxmcv.MCV(sampler="independent").mis == "auto"
    key = jax.random.key(4)
    for scene, mode in ((box, "none"), (plates, "power")):
        auto = render(scene, MC(sampler="independent"), spp=4, key=key).rgb
        np.testing.assert_array_equal(np.asarray(auto), np.asarray(render(scene, MC(mis=mode, sampler="independent"), spp=4, key=key).rgb))
    with pytest.raises(ValueError, match="mis='sometimes'; expected one of auto, none, balance, power"):
        MC(mis="sometimes", sampler="independent")


def test_mis_weights_sum_to_one():
    p = jnp.array([0.0, 0.3, 1.0, 5.0, 1e-8])
    q = jnp.array([2.0, 0.3, 0.0, 1e3, 1e8])
    for mode in ("balance", "power"):
        w = mis_weight(p, q, mode) + mis_weight(q, p, mode)
        np.testing.assert_allclose(w, 1.0, rtol=1e-6)


def mis_sums(out):
    """test_mis_changes_variance_not_mean's renders (its docstring): the 16 image sums of each of
    light sampling and MIS (power), with solid-angle and with area emitter sampling, to the .npz
    ``out``."""
    import dataclasses

    scene = glossy_scene()
    R = 16

    def sums(est, base, scene=scene):
        return np.array([float(np.asarray(render(scene, est, spp=512, key=jax.random.key(base + r)).rgb,
                                          float).sum()) for r in range(R)])

    # the power heuristic only: the balance heuristic's weights are checked to sum to 1 above, and
    # its renders cost the suite a compile and 16 renders for the same unbiasedness claim
    area = dataclasses.replace(scene, lights=dataclasses.replace(scene.lights, emitter_sampling="area"))
    np.savez(out, plain=sums(MC(mis="none", sampler="independent"), 1000), mis=sums(MC(mis="power", sampler="independent"), 2000),
             plain_area=sums(MC(mis="none", sampler="independent"), 1000, area), mis_area=sums(MC(mis="power", sampler="independent"), 2000, area))


@pytest.mark.slow
def test_mis_changes_variance_not_mean(tmp_path):
    """MIS (the power heuristic) against light sampling alone on a glossy floor: 16 renders of 512 spp
    each, independent keys; the image sums' means agree within 3 standard errors taken from the
    spread over the keys, and MIS's spread is below light sampling's.

    Not the renders' own variance estimates: light sampling alone is heavy-tailed on the glossy
    floor, so one render's sample variance misses its rare large samples (one render against
    another, z up to 3.3 was seen with that SE, at 16384 spp and with either RNG). Not paired
    samples either: with the same u, the per-sample difference is mostly ~0 with rare large
    BSDF-hit terms, too skewed for a CLT at hundreds of samples.

    The renders (`mis_sums`) run in a subprocess with XLA's faster-compiling legacy emitters
    (conftest.fast_compile_env; four compile-bound programs): the same keys and samples, the same
    sums to float32 rounding, and the checks here are in standard errors.
    """
    import os
    import subprocess
    import sys

    from conftest import fast_compile_env

    out = tmp_path / "sums.npz"
    code = f"import sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); import test_render_mc; test_render_mc.mis_sums({str(out)!r})"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=fast_compile_env(JAX_PLATFORMS="cpu"), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with np.load(out) as z:
        plain, mis, plain_area, mis_area = (z[k] for k in ("plain", "mis", "plain_area", "mis_area"))
    R = plain.size
    assert R == mis.size == 16
    z = (mis.mean() - plain.mean()) / math.sqrt(mis.var(ddof=1) / R + plain.var(ddof=1) / R)
    assert abs(z) < 3, f"power: means differ by {z:.2f} SE"
    # On a glossy floor BSDF sampling must lower the variance of light sampling by area. With the
    # default solid-angle sampling (the sphere by its cone) light sampling alone is already 5-10x
    # lower in variance here, and MIS lowers it by only ~10-20%, within the noise of 16 keys, so
    # the variance claim is checked with emitter_sampling="area" (the keys of the test before
    # solid-angle sampling; over 6 other keys MIS's spread was 0.6-0.7x light sampling's).
    assert mis_area.var(ddof=1) < plain_area.var(ddof=1)


def test_bad_render_arguments(many_light_scene):
    scene = many_light_scene
    for spp in (0, -1, 1.5, True):
        with pytest.raises(RenderError, match="spp"):
            render(scene, MC(sampler="independent"), spp=spp, key=jax.random.key(0))
    with pytest.raises(RenderError, match="tile"):
        render(scene, MC(sampler="independent"), spp=1, key=jax.random.key(0), tile=0)
    with pytest.raises(ValueError, match="light_sampler"):
        MC(light_sampler="magic", sampler="independent")
    with pytest.raises(ValueError, match="sampler"):
        MC(sampler="sobol-ish")
    with pytest.raises(ValueError, match="mis"):
        MC(mis="maybe", sampler="independent")
    with pytest.raises(RenderError, match="jaxmcv.Scene"):
        render("cornell-box", MC(sampler="independent"), spp=1, key=jax.random.key(0))
    for key in (None, 0, "abc", jnp.zeros((3,), jnp.uint32)):
        with pytest.raises(RenderError, match="key must be a jax.random key"):
            render(scene, MC(sampler="independent"), spp=1, key=key)
    for est in (None, "mc"):
        with pytest.raises(RenderError, match="estimator must be"):
            render(scene, est, spp=1, key=jax.random.key(0))
    assert render(scene, MC(sampler="independent"), spp=np.int64(2), key=jax.random.key(0)).rgb.shape[-1] == 3   # numpy integers


def test_scene_without_lights_cannot_be_rendered():
    plane = RawMesh(np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1]], float), np.array([[0, 2, 1]]), 0)
    scene = build_scene(RawScene([plane], [RawMaterial("diffuse")], None, source="dark.obj"))
    with pytest.raises(RenderError, match="dark.obj: the scene has no lights"):
        render(scene, MC(sampler="independent"), spp=1, key=jax.random.key(0))
