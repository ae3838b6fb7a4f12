"""Alpha cut-outs, pbrt-v4's stochastic alpha test (jaxmcv.geometry._alpha): renders against a
brute-force tracer that applies the same rule to every triangle, the JAX and Embree tracers against
each other, the test's own statistics, the pbrt-v4 loader's refusals, and scenes without alpha
unchanged.

The scene (a pbrt-v4 file): a floor, above it a plane whose left half has a checkerboard alpha of
cells 1 and 0 (a float texture, so a texture lookup at each hit) and whose right half has alpha 0.5
(the hash decides), and above both a one-sided area light facing down.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import jaxmcv
import jaxmcv.integrand as integrand
from jaxmcv.errors import SceneError
from jaxmcv.geometry import Hit, occluded, trace
from jaxmcv.geometry._alpha import ray_uniform
from jaxmcv.geometry._embree import available as embree_available
from jaxmcv.geometry._shapes import prepare_ray, triangles
from jaxmcv.geometry._traverse import scene_scale
from jaxmcv.model import Alpha, generate_ray, lookup

W, H, SPP, KEY = 16, 12, 32, 11

SCENE = """LookAt 0 3 3.2  0 0.2 0  0 1 0
Camera "perspective" "float fov" 45
Film "rgb" "integer xresolution" {W} "integer yresolution" {H}
WorldBegin
Texture "cells" "float" "checkerboard" "float uscale" 4 "float vscale" 4 "float tex1" 1 "float tex2" 0
Material "diffuse" "rgb reflectance" [0.7 0.7 0.7]
Shape "trianglemesh" "point3 P" [-2 0 -2  2 0 -2  2 0 2  -2 0 2] "integer indices" [0 1 2 0 2 3]
Shape "trianglemesh" "point3 P" [-1 0.6 -1  0 0.6 -1  0 0.6 1  -1 0.6 1] "point2 uv" [0 0 1 0 1 1 0 1]
    "integer indices" [0 1 2 0 2 3] "texture alpha" "cells"
Shape "trianglemesh" "point3 P" [0 0.6 -1  1 0.6 -1  1 0.6 1  0 0.6 1] "integer indices" [0 1 2 0 2 3]
    "float alpha" 0.5
AttributeBegin
  AreaLightSource "diffuse" "rgb L" [5 5 5]
  Material "diffuse" "rgb reflectance" [0 0 0]
  Shape "trianglemesh" "point3 P" [-0.5 1.5 -0.5  0.5 1.5 -0.5  0.5 1.5 0.5  -0.5 1.5 0.5]
      "integer indices" [0 1 2 0 2 3]
AttributeEnd
"""
FLOOR, CHECKER, HALF = (0, 1), (2, 3), (4, 5)  # triangle ids, in file order


@pytest.fixture(scope="module")
def path(tmp_path_factory):
    p = tmp_path_factory.mktemp("alpha") / "cutout.pbrt"
    p.write_text(SCENE.format(W=W, H=H))
    return p


@pytest.fixture(scope="module")
def scene(path):
    return jaxmcv.load_scene(path)


# ------------------------------------------------------------------ the brute-force reference


def _brute_all(scene, o, d):
    """Every triangle's t and barycentrics for every ray (N, T), with the hits the alpha rule ignores
    at +inf: the rule applied triangle by triangle, not by recasting."""
    V = scene.vertices
    T = V.shape[0]
    rows = jnp.asarray(V, jnp.float32).reshape(T, 9).T
    load = lambda r: lax.dynamic_slice(rows, (r, 0), (1, T))[0]  # noqa: E731
    R = scene_scale(V)
    t, b1, b2 = jax.vmap(lambda o, d: triangles(prepare_ray(o, d, scale=R), load, barycentrics=True))(o, d)
    al = scene.alpha
    uvs = scene.uvs if al.uvs is None else al.uvs  # (T, 3, 2)
    uv = (1 - b1 - b2)[..., None] * uvs[:, 0] + b1[..., None] * uvs[:, 1] + b2[..., None] * uvs[:, 2]
    tex = al.texture[:T]
    texel = jax.vmap(jax.vmap(lookup, in_axes=(None, 0, 0)), in_axes=(None, None, 0))(scene.textures, tex, uv)
    a = jnp.where(tex >= 0, texel[..., 0], al.value[:T])
    u = ray_uniform(o, d)[:, None]
    keep = (a > 0) & (u <= a)
    return jnp.where(keep, t, jnp.inf), b1, b2


def brute_trace(scene, origins, directions):
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    t, b1, b2 = _brute_all(scene, o, d)
    i = jnp.argmin(t, axis=1)
    tmin = jnp.take_along_axis(t, i[:, None], 1)[:, 0]
    hit = tmin < jnp.inf
    pick = lambda x: jnp.take_along_axis(x, i[:, None], 1)[:, 0]  # noqa: E731
    v = scene.vertices[i]
    n = jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    return Hit(t=tmin, primitive=jnp.where(hit, i, -1).astype(jnp.int32),
               barycentrics=jnp.where(hit[:, None], jnp.stack([pick(b1), pick(b2)], -1), 0.0),
               normal=jnp.where(hit[:, None], n, 0.0), material=jnp.where(hit, scene.material[i], -1))


def brute_occluded(scene, origins, directions, tmax):
    t, _, _ = _brute_all(scene, origins.reshape(-1, 3), directions.reshape(-1, 3))
    return jnp.any(t < jnp.reshape(tmax, (-1, 1)), axis=1)


@pytest.fixture(scope="module")
def renders(scene):
    """Ours: MC with MIS (camera, shadow and BSDF rays through the cut-outs); the reference: MC
    without MIS (its compile is half as long) on the brute-force tracer, another key. Both estimate
    the same image."""
    ours = jaxmcv.render(scene, jaxmcv.MC(mis="balance", sampler="independent"), spp=SPP, key=jax.random.key(KEY))
    saved = integrand.trace, integrand.occluded
    jax.clear_caches()  # the render's jit cache would hand back the program with our tracer
    integrand.trace, integrand.occluded = brute_trace, brute_occluded
    try:
        ref = jaxmcv.render(scene, jaxmcv.MC(sampler="independent"), spp=SPP, key=jax.random.key(KEY + 1))
    finally:
        integrand.trace, integrand.occluded = saved
        jax.clear_caches()
    return ours, ref


def _regions(scene):
    """Pixels whose centre sees the plane (cut-out or not), and those that see the floor only."""
    ij = np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 2) + 0.5
    o, d = (np.asarray(x, float) for x in jax.vmap(generate_ray, in_axes=(None, 0))(scene.camera, jnp.asarray(ij)))
    at = lambda y: o + ((y - o[:, 1]) / d[:, 1])[:, None] * d  # noqa: E731 - where the ray crosses height y
    plane = np.all(np.abs(at(0.6)[:, [0, 2]]) < 1, 1)
    floor = ~plane & np.all(np.abs(at(0.0)[:, [0, 2]]) < 2, 1)
    return plane.reshape(H, W), floor.reshape(H, W)


@pytest.mark.parametrize("region", ["camera", "shadow"])
def test_render_matches_brute_force(scene, renders, region):
    """(a) The pixels that see the cut-out plane (camera rays, and shadow and BSDF rays from it) and
    (b) the floor around and under it (its shadow: shadow and BSDF rays through the cut-outs). The
    renders are independent (two keys and two estimators; the same key would not give the same
    samples either: a ray's alpha hash depends on its exact bits, which differ by rounding between
    the two programs), so the difference of their means over a region has variance
    Σ (var_ours + var_ref) / n², the pixels being independent: within 4 of its standard errors
    (about 1 in 16000 to fail by chance), in every channel."""
    ours, ref = renders
    plane, floor = _regions(scene)
    mask = plane if region == "camera" else floor
    assert mask.sum() > 20
    a, b = np.asarray(ours.rgb, float)[mask], np.asarray(ref.rgb, float)[mask]
    var = np.asarray(ours.variance, float)[mask] + np.asarray(ref.variance, float)[mask]
    assert np.isfinite(a).all() and a.mean() > 0.01
    z = (a.mean(0) - b.mean(0)) / np.sqrt(var.sum(0) / mask.sum() ** 2)
    assert np.all(np.abs(z) < 4), z


# ------------------------------------------------------------------ the rule itself, both tracers


def _rays(scene, n=4000, seed=0):
    """Camera rays at random raster points (they cross the plane or the floor) and shadow rays from
    random floor points to random points on the light."""
    rng = np.random.default_rng(seed)
    raster = rng.uniform(0, 1, (n, 2)) * [W, H]
    oc, dc = jax.vmap(generate_ray, in_axes=(None, 0))(scene.camera, jnp.asarray(raster, jnp.float32))
    p = np.c_[rng.uniform(-2, 2, n), np.full(n, 1e-4), rng.uniform(-2, 2, n)]
    q = np.c_[rng.uniform(-0.5, 0.5, n), np.full(n, 1.5 - 1e-4), rng.uniform(-0.5, 0.5, n)]
    return (oc, dc), (jnp.asarray(p, jnp.float32), jnp.asarray(q - p, jnp.float32), jnp.full(n, 0.999, jnp.float32))


_trace, _occluded = jax.jit(trace), jax.jit(occluded)


def test_the_rule(scene):
    """Checker cells: a ray crossing an alpha-1 cell stops there, one crossing an alpha-0 cell never
    does (whatever the hash). Alpha 0.5: the share of rays stopped is 0.5 within 4 binomial
    standard errors (about 1 in 16000 to fail by chance); shadow rays likewise."""
    (oc, dc), (os, ds, tm) = _rays(scene)
    for o, d, tmax in ((oc, dc, None), (os, ds, tm)):
        hit = _trace(scene, o, d)
        o, d, prim = np.asarray(o, float), np.asarray(d, float), np.asarray(hit.primitive)
        s = (0.6 - o[:, 1]) / d[:, 1]
        x = o + s[:, None] * d  # where the ray crosses the plane's height
        crosses = (s > 0) & (np.abs(x[:, 2]) < 1) & (np.abs(x[:, 0]) < 1)
        if tmax is not None:
            crosses &= s < np.asarray(tmax)
            occ = np.asarray(_occluded(scene, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), tmax))
            # the light is out of reach (tmax < 1) and the floor behind the origins: only the plane blocks
            np.testing.assert_array_equal(occ, np.isin(prim, CHECKER + HALF) & (np.asarray(hit.t) < np.asarray(tmax)))
        cu, cv = (x[:, 0] + 1) * 4, (x[:, 2] + 1) * 2  # the checkerboard's (s, t) = 4 uv, u = x + 1, v = (z + 1) / 2
        cell_on = (np.floor(cu).astype(int) + np.floor(cv).astype(int)) % 2 == 0  # tex1 = 1 where even
        away = (np.abs(cu - np.round(cu)) > 1e-3) & (np.abs(cv - np.round(cv)) > 1e-3)
        left = crosses & (x[:, 0] < -1e-3) & away
        assert left.sum() > 200
        np.testing.assert_array_equal(np.isin(prim[left], CHECKER), cell_on[left])
        right = crosses & (x[:, 0] > 1e-3)
        n, k = right.sum(), np.isin(prim[right], HALF).sum()
        assert n > 200 and abs(k / n - 0.5) < 4 * np.sqrt(0.25 / n), (k, n)


@pytest.mark.skipif(not embree_available(), reason="embreex is not installed (pip install 'jaxmcv[embree]')")
def test_jax_and_embree_give_the_same_hits(scene, path):
    """(c) The alpha test and the recasting are shared; only the closest-hit query differs."""
    se = jaxmcv.load_scene(path, tracer="embree")
    (oc, dc), (os, ds, tm) = _rays(scene, seed=1)
    for o, d in ((oc, dc), (os, ds)):
        h, he = _trace(scene, o, d), _trace(se, o, d)
        np.testing.assert_array_equal(np.asarray(he.primitive), np.asarray(h.primitive))
        # the two tracers compute t by different float32 formulas (Embree's, ours): a few ulp apart
        np.testing.assert_allclose(np.asarray(he.t), np.asarray(h.t), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(he.barycentrics), np.asarray(h.barycentrics), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(_occluded(se, os, ds, tm)), np.asarray(_occluded(scene, os, ds, tm)))


def test_opaque_alpha_is_no_alpha(scene):
    """An alpha table of ones runs the loop but changes no hit."""
    ones = Alpha(texture=jnp.full_like(scene.alpha.texture, -1), value=jnp.ones_like(scene.alpha.value),
                 uvs=scene.alpha.uvs)  # the scene's structure: the same compiled programs
    opaque, plain = dataclasses.replace(scene, alpha=ones), dataclasses.replace(scene, alpha=None)
    (oc, dc), (os, ds, tm) = _rays(scene, seed=2)
    for a, b in zip(jax.tree.leaves(_trace(opaque, oc, dc)), jax.tree.leaves(_trace(plain, oc, dc))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(_occluded(opaque, os, ds, tm)), np.asarray(_occluded(plain, os, ds, tm)))


# ------------------------------------------------------------------ the loader


def test_pbrt_alpha_loads_and_renders(scene, renders):
    al = scene.alpha
    assert al is not None and al.uvs is not None  # the checkerboard's mapping (uv · 4 / 2) is its own
    np.testing.assert_array_equal(np.asarray(al.texture), [-1, -1, 0, 0, -1, -1, -1, -1])
    np.testing.assert_array_equal(np.asarray(al.value), [1, 1, 1, 1, 0.5, 0.5, 1, 1])
    ours, _ = renders
    assert np.isfinite(np.asarray(ours.rgb)).all() and np.isfinite(np.asarray(ours.variance)).all()


_GOOD = 'Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0] "integer indices" [0 1 2] '


@pytest.mark.parametrize("body,message", [
    (_GOOD + '"texture alpha" "nope"', 'texture "nope" is not defined'),
    (_GOOD + '"float alpha" 1.5', '"float alpha" is 1.5; expected a value in [0, 1]'),
    (_GOOD + '"float alpha" -0.25', '"float alpha" is -0.25; expected a value in [0, 1]'),
    ('Texture "c" "spectrum" "constant" "rgb value" [1 1 1]\n' + _GOOD + '"texture alpha" "c"',
     'texture "c" is a spectrum texture; expected a float texture'),
    ('Texture "c" "float" "constant" "float value" 2\n' + _GOOD + '"texture alpha" "c"',
     'alpha texture "c" is 2.0; expected a value in [0, 1]'),
    ('Shape "sphere" "float alpha" 0.5', 'Shape "sphere": alpha cut-outs are supported on triangle meshes'),
    ('Texture "c" "float" "checkerboard"\nShape "disk" "texture alpha" "c"', 'Shape "disk": a textured alpha'),
    ('AreaLightSource "diffuse"\n' + _GOOD + '"float alpha" 0.5', "an alpha cut-out on an area light"),
], ids=["undefined", "above-1", "below-0", "spectrum-texture", "constant-2", "sphere", "disk-texture", "area-light"])
def test_bad_alpha_names_file_and_line(tmp_path, body, message):
    p = tmp_path / "bad.pbrt"
    p.write_text("WorldBegin\n" + body + "\n")
    line = 1 + body.count("\n") + 1  # the last line holds the alpha
    with pytest.raises(SceneError, match=re.escape(f"bad.pbrt:{line}") + ".*" + re.escape(message)):
        jaxmcv.load_scene(p)


def test_alpha_zero_drops_the_shape(tmp_path):
    """pbrt-v4 ignores every hit on a shape of alpha 0 and masks all of an emitter's points: dropped,
    a sphere and an area light too."""
    p = tmp_path / "zero.pbrt"
    p.write_text("WorldBegin\n" + _GOOD + '"float alpha" 0\n' + _GOOD.replace("0 1 0]", "0 2 0]") + "\n"
                 + 'Shape "sphere" "float alpha" 0\nAttributeBegin\nAreaLightSource "diffuse"\n' + _GOOD
                 + '"float alpha" 0\nAttributeEnd\n')
    s = jaxmcv.load_scene(p)
    assert s.num_triangles == 1 and s.num_shapes == 0 and s.num_lights == 0 and s.alpha is None
    assert sum("alpha 0 and is dropped" in w for w in s.info.warnings) == 3


# ------------------------------------------------------------------ scenes without alpha


def _while_loops(scene) -> tuple[int, int]:
    o = jnp.zeros((4, 3))
    d = jnp.full((4, 3), 3 ** -0.5)
    jt = jax.make_jaxpr(lambda o, d: jaxmcv.trace(scene, o, d))(o, d)
    jo = jax.make_jaxpr(lambda o, d: jaxmcv.occluded(scene, o, d, jnp.ones(4)))(o, d)
    return str(jt).count("while["), str(jo).count("while[")


def test_scene_without_alpha_pays_nothing(scene):
    """No alpha: no Alpha pytree and the traversal's one loop per query; with alpha, the loop over
    rejected hits around it."""
    plain = jaxmcv.load_scene("cornell-box:lights=4", resolution=(6, 5))
    assert plain.alpha is None and scene.alpha is not None
    assert _while_loops(plain) == (1, 1)
    assert all(n > 1 for n in _while_loops(scene))


def test_disk_alpha(tmp_path):
    """A disk's constant alpha (pbrt-v4 file): rays straight down through it stop on it in a share
    0.5 of cases, within 4 binomial standard errors, and reach the floor otherwise."""
    p = tmp_path / "disk.pbrt"
    p.write_text("WorldBegin\n" + _GOOD.replace("[0 0 0 1 0 0 0 1 0]", "[-2 -2 0 2 -2 0 0 2 0]")
                 + '\nTranslate 0 0 1\nShape "disk" "float radius" 0.5 "float alpha" 0.5\n')
    s = jaxmcv.load_scene(p)
    np.testing.assert_array_equal(np.asarray(s.alpha.value), [1, 0.5])
    rng = np.random.default_rng(4)
    n = 4000
    r, phi = 0.45 * np.sqrt(rng.random(n)), 2 * np.pi * rng.random(n)
    o = jnp.asarray(np.c_[r * np.cos(phi), r * np.sin(phi), np.full(n, 3.0)], jnp.float32)
    prim = np.asarray(_trace(s, o, jnp.broadcast_to(jnp.array([0, 0, -1.0]), o.shape)).primitive)
    assert set(np.unique(prim)) == {0, 1}
    assert abs((prim == 1).mean() - 0.5) < 4 * np.sqrt(0.25 / n)


def test_a_ray_through_two_cut_outs_hits_where_it_should(tmp_path):
    """Slanted rays through an alpha-0.5 plane and then an alpha-0.5 disk below it: every kept hit
    lies on the original ray (the hit point from its triangle's barycentrics, or on the disk,
    against o + t d), so a ray recast past a rejected disk starts where it left it (a recast from
    the summed distance once shifted the floor hits sideways by the first layer's tangential run),
    and each layer stops its share of the rays that reach it."""
    p = tmp_path / "two.pbrt"
    plane = 'Shape "trianglemesh" "point3 P" [{0} {0} {1} {2} {0} {1} {0} {2} {1} {2} {2} {1}] ' \
            '"integer indices" [0 1 2 2 1 3] '
    p.write_text("WorldBegin\n" + plane.format(-9, 0, 9) + "\n" + plane.format(-9, 2, 9) + '"float alpha" 0.5\n'
                 'AttributeBegin\nTranslate 0 0 1\nShape "disk" "float radius" 3 "float alpha" 0.5\nAttributeEnd\n')
    s = jaxmcv.load_scene(p)
    rng = np.random.default_rng(8)
    n = 2000
    o = jnp.asarray(np.c_[rng.uniform(-1, 0, n), rng.uniform(-0.5, 0.5, n), np.full(n, 3.0)], jnp.float32)
    d = jnp.broadcast_to(jnp.asarray([0.6, 0.0, -0.8], jnp.float32), o.shape)
    h = _trace(s, o, d)
    prim, t = np.asarray(h.primitive), np.asarray(h.t)
    expect = np.asarray(o) + t[:, None] * np.asarray(d)
    floor = prim < 2
    v = np.asarray(s.vertices)[np.minimum(prim, 3)]
    b = np.asarray(h.barycentrics)
    got = (1 - b[:, :1] - b[:, 1:]) * v[:, 0] + b[:, :1] * v[:, 1] + b[:, 1:] * v[:, 2]
    np.testing.assert_allclose(got[floor], expect[floor], atol=1e-4)
    disk = prim == 4
    np.testing.assert_allclose(expect[disk, 2], 1.0, atol=1e-4)
    # Each layer tests its own spawned ray's hash (pbrt-v4): the plane stops 1/2 of the rays, the disk
    # 1/2 of the rest, the floor gets 1/4; binomial, within 4 standard errors (n = 2000). One hash for
    # the whole ray would let the disk stop none.
    for share, sel in ((0.5, (prim == 2) | (prim == 3)), (0.25, disk), (0.25, floor)):
        assert abs(sel.mean() - share) < 4 * np.sqrt(share * (1 - share) / n), (share, sel.mean())


def test_float_imagemap_alpha_reads_channel_0(tmp_path):
    """A "texture alpha" naming a float imagemap: its pixels load (only then), channel 0 in all three
    (pbrt-v4's float textures read channel 0), with the texture's scale and invert."""
    from PIL import Image

    rgb = np.array([[[255, 0, 9], [128, 50, 9]], [[0, 255, 9], [64, 7, 9]]], np.uint8)
    Image.fromarray(rgb, "RGB").save(tmp_path / "mask.png")
    p = tmp_path / "mask.pbrt"
    p.write_text('WorldBegin\nTexture "m" "float" "imagemap" "string filename" "mask.png" "string encoding" "linear"'
                 ' "float scale" 0.5 "bool invert" true\n' + _GOOD + '"point2 uv" [0 0 1 0 0 1] "texture alpha" "m"\n')
    s = jaxmcv.load_scene(p)
    assert list(np.asarray(s.alpha.texture)) == [0]
    texel = np.asarray(s.textures.texel).reshape(2, 2, 3)
    # the texels are float32, the expectation float64: the tolerance is float32 rounding (ulp ≈ 6e-8)
    np.testing.assert_allclose(texel, np.repeat(1 - 0.5 * rgb[..., :1] / 255.0, 3, -1), rtol=1e-6)
