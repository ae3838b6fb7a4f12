"""MCV's pooled form (issue 31): clusters per block of B × B pixels, each pixel's CVs fitted on its
block's samples without its own.

Oracles: the layout's invariants (every pixel in exactly one real slot, padding recognised, also
for blocks that do not divide the image or exceed it); the leave-one-out statistics against the
statistics of the other pixels' samples computed directly; unbiasedness against the exhaustive sum
over lights (`test_mcv.exhaustive_values`); a floor–wall edge where no block may pool both sides.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv.colour import luminance
from jaxmcv.estimators._blocks import block_layout, block_total, inverse, leave_out, slot_valid
from jaxmcv.estimators._mcv import MCV, POOL_COS
from jaxmcv.estimators._regression import stats_init, stats_update
from jaxmcv.integrand import primary
from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, build_scene, look_at
from test_mcv import check_unbiased, exhaustive_values

# --- the layout --------------------------------------------------------------------------------


@pytest.mark.parametrize("W, H, B", [(8, 8, 4), (7, 5, 3), (6, 4, 1), (3, 2, 8), (9, 1, 2)])
def test_layout_holds_every_pixel_once_and_knows_its_padding(W, H, B):
    """Blocks that divide the image, that do not, 1×1 blocks and a block larger than the image:
    every pixel has exactly one real slot in the layout, `inverse` finds it, and `slot_valid` marks
    exactly those. In the end padding `tile_pixels` adds (repeats of the last slot, in groups of
    B²) only a group's first slot can pass for a block's origin: a pixel's duplicate that pools
    with nothing and that `untile` never reads."""
    from jaxmcv._rendering import tile_pixels

    order = block_layout(W, H, B)
    assert order.size % (B * B) == 0
    tiles = np.asarray(tile_pixels(W * H, 2 * B * B, 1, order))            # 2 blocks a tile, padded
    flat = tiles.reshape(-1)
    valid = np.asarray(slot_valid(jnp.asarray(flat), W, H, B))
    L = order.size
    assert sorted(flat[:L][valid[:L]].tolist()) == list(range(W * H))       # each pixel once, real
    pad = valid[L:].reshape(-1, B * B)
    assert not pad[:, 1:].any()
    inv = inverse(order, W * H)
    assert np.array_equal(order[inv], np.arange(W * H)) and valid[inv].all()
    # a block's slots are B × B neighbours (clipped by the image)
    for g in order.reshape(-1, B * B):
        x, y = g % W, g // W
        assert x.max() - x.min() < B and y.max() - y.min() < B


def test_leave_out_is_the_others_statistics():
    """Σ_block − Σ_pixel (`block_total`, `leave_out`) equals the statistics of the other pixels'
    samples computed directly, for every pixel of a block (float64 oracle on the same samples; a
    padding slot's samples are ignored)."""
    rng = np.random.default_rng(3)
    B2, C, K, S = 4, 3, 3, 40
    stats, raw = [], []
    for q in range(B2):
        phi = np.c_[np.ones(S), rng.random((S, K - 1))]
        y = 5 + 3 * phi[:, 1] + rng.normal(0, 1 + q, S)
        c = rng.integers(0, C, S)
        raw.append((phi, y, c))
        stats.append(stats_update(stats_init(C, K, jnp.float32), jnp.asarray(phi, jnp.float32),
                                  jnp.asarray(y, jnp.float32), jnp.asarray(c)))
    st = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *stats)
    valid = jnp.array([True, True, True, False])                            # slot 3: padding
    total = block_total(st, valid)
    for q in range(3):
        rest = leave_out(total, jax.tree_util.tree_map(lambda a: a[q], st))
        others = [raw[r] for r in range(3) if r != q]
        phi, y, c = (np.concatenate([o[i] for o in others]) for i in range(3))
        direct = stats_update(stats_init(C, K, jnp.float32), jnp.asarray(phi, jnp.float32), jnp.asarray(y, jnp.float32),
                              jnp.asarray(c))
        for name in ("n", "mean_phi", "mean_y", "M_phiphi", "M_phiy", "M_yy"):
            a, b = np.asarray(getattr(rest, name)), np.asarray(getattr(direct, name))
            # float32 sums of ~80 samples of size ~10: relative rounding ~1e-5 of the largest term
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-4 * np.abs(b).max(), err_msg=f"pixel {q}: {name}")


# --- unbiased against the exhaustive sum --------------------------------------------------------

SPP, KEYS, REF_SPP = 32, 128, 1024


def _renders(scene, est, keys):
    """rgb (R, H, W, 3) of `keys` renders at SPP, vmapped in one program, and the first's stats."""
    f = jax.jit(jax.vmap(lambda k: jaxmcv.render(scene, est, spp=SPP, key=k)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")    # unfitted-share warnings: not under test here
        out = f(jax.vmap(jax.random.key)(jnp.asarray(keys)))
    return np.asarray(out.rgb, np.float64), {k: np.asarray(v[0]) for k, v in out.stats.items()}


def _reference(scene):
    F, Le = (np.asarray(x, np.float64) for x in jax.jit(exhaustive_values, static_argnums=1)(
        scene, REF_SPP, jax.random.key(12345)))
    v = F.sum(axis=2) + Le
    W, H = scene.resolution
    return (v.mean(1).reshape(H, W, 3), (v.var(1, ddof=1) / v.shape[1]).reshape(H, W, 3),
            (v.sum(-1).var(1, ddof=1) / v.shape[1]).reshape(H, W))


@pytest.fixture(scope="module")
def plane():
    """A lit plane the camera sees whole (every pixel pools), 40 lights: the light-tree regime."""
    scene = jaxmcv.load_scene("lit-plane:lights=40,seed=2", resolution=(7, 7))
    return scene, _reference(scene)


@pytest.mark.slow
@pytest.mark.parametrize("kw", [
    dict(block=3, solver="ls", allocation="stratified", min_samples_factor=1),   # 3 does not divide 7
    dict(block=4, solver="sgd", allocation="random", mis="power", min_samples_factor=1),
], ids=["ls stratified block 3", "sgd random mis block 4"])
def test_pooled_fits_are_unbiased(plane, kw):
    """The pooled, leave-own-pixel-out estimator matches the exhaustive sum over lights: aggregate
    within 3 standard errors, every pixel-channel within 5 (`check_unbiased`: 128 keys against a
    1024-spp exhaustive reference, both variances counted), with most CVs fitted from the blocks'
    samples (a same-sample fit at this budget fits almost none)."""
    scene, ref = plane
    rgb, stats = _renders(scene, MCV(**{"sampler": "independent", **kw}).prepare(scene), range(KEYS))
    assert stats["pooled"].mean() > 0.9, stats["pooled"]
    fitted = stats["fitted_clusters"].sum() / stats["num_clusters"].sum()
    assert fitted > 0.3, fitted
    check_unbiased(rgb, ref, f"pooled {kw}")


# --- an edge: the fallback -----------------------------------------------------------------------


def edge_scene():
    """A diffuse floor y = 0 meeting a wall z = 0 under 24 small lights; the camera sees both,
    the edge across the middle of the image."""
    floor = RawMesh(np.array([[-2, 0, 0], [2, 0, 0], [2, 0, 3], [-2, 0, 3]], float), np.array([[0, 2, 1], [0, 3, 2]]), 0)
    wall = RawMesh(np.array([[-2, 0, 0], [2, 0, 0], [2, 3, 0], [-2, 3, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]), 0)
    rng = np.random.default_rng(4)
    tris = []
    for c in np.c_[rng.uniform(-1.5, 1.5, 24), rng.uniform(1.5, 2.5, 24), rng.uniform(0.5, 2.5, 24)]:
        tris.append(RawMesh(np.array([c + [-0.1, 0, -0.1], c + [0.1, 0, -0.1], c + [0, 0, 0.1]]),
                            np.array([[0, 2, 1]]), 1, emission=(3.0, 3.0, 3.0)))
    cam = RawCamera(look_at((0, 1.2, 3.5), (0, 0.6, 0), (0, 1, 0)), 45.0, (12, 12))
    mats = [RawMaterial("diffuse", name="grey", reflectance=(0.5,) * 3),
            RawMaterial("diffuse", name="black", reflectance=(0, 0, 0))]
    return build_scene(RawScene([floor, wall] + tris, mats, cam, source="edge-test"))


@pytest.mark.slow
def test_blocks_across_an_edge_fall_back_and_stay_close_to_per_pixel():
    """At a floor–wall edge no block pools pixels of both sides (each pooled pixel's rep normals are
    within 25° of its block's mean, so two pooled pixels differ by at most 50°; the faces by 90°),
    some pixels pool and some fall back. Against per-pixel MCV on the same keys, the pooled form's
    relMSE (exhaustive reference) is at most 1.25× per-pixel's: the ratio of the two means over 16
    keys (the same keys, so their noise is shared) has a standard error of about 7% here, so 1.25 is
    over 3 s.e. above parity."""
    scene = edge_scene()
    ref = _reference(scene)[0]
    est = MCV(block=4, solver="ls", sampler="independent").prepare(scene)
    W, H = scene.resolution
    rgb, stats = _renders(scene, est, range(16))
    pooled = stats["pooled"].astype(bool)
    assert 0 < pooled.mean() < 1, pooled.mean()
    centre = primary(scene, jnp.stack(jnp.meshgrid(jnp.arange(W) + 0.5, jnp.arange(H) + 0.5), -1).reshape(-1, 2))
    n = np.asarray(centre.ns).reshape(H, W, 3)
    for by in range(0, H, 4):
        for bx in range(0, W, 4):
            m = pooled[by:by + 4, bx:bx + 4]
            nn = n[by:by + 4, bx:bx + 4][m]
            if len(nn) > 1:
                assert (nn @ nn.T).min() >= np.cos(2 * np.arccos(POOL_COS)) - 1e-6, (by, bx)
    base, _ = _renders(scene, MCV(solver="ls", sampler="independent").prepare(scene), range(16))
    rel = lambda x: ((x - ref) ** 2 / (ref ** 2 + 1e-2)).mean(axis=(1, 2, 3))  # noqa: E731
    ratio = rel(rgb).mean() / rel(base).mean()
    print(f"\npooled / per-pixel relMSE: {ratio:.3f} (pooled share {pooled.mean():.2f})")
    assert ratio < 1.25, ratio


# --- the same image whatever the split ---------------------------------------------------------


def test_tiles_and_passes_give_the_one_call_image():
    """Blocks in tiles of any size (rounded up to whole blocks) and in passes give the one-call
    image (the same samples and statistics; float rounding only). block=1 is the per-pixel MCV
    (every block branch is static on block > 1): the same pytree, layout and tiles."""
    from jaxmcv.progressive import render_passes

    scene = jaxmcv.load_scene("lit-plane:lights=40,seed=2", resolution=(7, 5))
    est = MCV(block=2, solver="ls", sampler="independent").prepare(scene)
    key = jax.random.key(7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = np.asarray(jaxmcv.render(scene, est, spp=16, key=key).rgb)
        tiled = np.asarray(jaxmcv.render(scene, est, spp=16, key=key, tile=5).rgb)   # → 8: two blocks
        passes = render_passes(scene, est, key=key, spp=16, pass_spp=4, progress=False)
    np.testing.assert_allclose(tiled, one, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(passes.rgb, one, rtol=1e-4, atol=1e-6)
    assert passes.passes == 4
    assert eqx.tree_equal(MCV(block=1, sampler="independent"), MCV(sampler="independent")) and MCV(block=1, sampler="independent").pixel_layout((7, 5)) is None
    assert MCV(block=1, sampler="independent").tile_group == 1 and est.tile_group == 4


# --- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize("block", [0, -2, 1.5, True, "4"])
def test_bad_block_is_refused_naming_it(block):
    with pytest.raises(ValueError, match="block="):
        MCV(block=block, sampler="independent")


def test_block_with_cross_fit_is_refused():
    with pytest.raises(ValueError, match="cross_fit"):
        MCV(block=4, cross_fit=True, sampler="independent")


def test_cli_refuses_a_block_of_zero(capsys):
    from jaxmcv import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["render", "lit-plane:lights=4", "--estimator", "mcv", "--block", "0", "--spp", "4"])
    assert e.value.code == 2
    assert "--block" in capsys.readouterr().err


def test_a_block_larger_than_the_image_renders():
    scene = jaxmcv.load_scene("lit-plane:lights=40,seed=2", resolution=(3, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        e = jaxmcv.render(scene, MCV(block=8, sampler="independent").prepare(scene), spp=8, key=jax.random.key(0))
    assert np.isfinite(np.asarray(e.rgb)).all() and e.rgb.shape == (2, 3, 3)
    assert np.asarray(luminance(e.rgb)).min() > 0


def test_tune_refuses_the_block_form_naming_it():
    """`jaxmcv.tune`'s model is one pixel's own fits: it refuses the pooled form rather than tune it
    with the wrong model."""
    from jaxmcv.errors import RenderError

    scene = jaxmcv.load_scene("lit-plane:lights=40,seed=2", resolution=(4, 4))
    with pytest.raises(RenderError, match=r"block=2"):
        jaxmcv.tune(scene, MCV(block=2, sampler="independent"), spp=4)


def test_cluster_maps_and_the_cap_come_from_the_blocks():
    """`prepare` sizes the cap from one cut set per block, and the maps (`jaxmcv stats`) give every
    pixel its block's count: constant over each block, and the cap is their maximum."""
    from jaxmcv.estimators._prepass import cluster_maps

    scene = jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(7, 5))
    est = MCV(block=3, sampler="independent")
    maps = cluster_maps(scene, est)
    n = maps["num_clusters"]
    assert n.shape == (5, 7)
    for by in range(0, 5, 3):
        for bx in range(0, 7, 3):
            assert len(np.unique(n[by:by + 3, bx:bx + 3])) == 1, (by, bx)
    assert est.prepare(scene).max_clusters == n.max() and est.prepare(scene).cache is None


def test_a_sweep_of_unfitted_cvs_says_so_after_the_render():
    """A sweep whose CVs were mostly not fitted warns after its render (`UnfittedWarning`, naming
    the sweep and the share), as `render` does: such rows differ in nothing but the fit's knobs."""
    from jaxmcv.errors import UnfittedWarning

    scene = jaxmcv.load_scene("lit-plane:lights=40,seed=2", resolution=(4, 4))
    with pytest.warns(UnfittedWarning, match=r"sweep: MCV order 2.*% of the CVs were fitted at spp=16"):
        table = jaxmcv.sweep(scene, MCV(order=2, sampler="independent").prepare(scene), spp=16, keys=jax.random.split(jax.random.key(0), 2),
                             params={"lr": [0.01]}, calibration=False, progress=False)
    assert table[0].fitted < 0.5
