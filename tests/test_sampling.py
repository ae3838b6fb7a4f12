"""The primary-sample stream (jaxmcv.sampling): one progressive stream per pixel, indexed by the
global sample index.

Oracles: bit-exact equality of one batch with the same indices drawn in several passes; the net
property that makes every prefix stratified, checked exhaustively on every aligned block of up to
2^10 samples (a (0,k,2)-net per 2-D pair, one point per interval of width 2^-k per 1-D dimension);
the 1-or-2 bound it implies for any prefix; the Sobol' generator against its definition; and
chi-square tests (fixed seeds) of uniformity and pairwise independence across pixels and indices.

Chi-square thresholds are the 1e-4 upper quantiles of the chi-square law (63 degrees of freedom for
64 bins, 255 for a 16 x 16 table), each with at least 144 expected counts per cell (so the
asymptotic law is accurate): a correct sampler fails a given test with probability 1e-4, and any of
the ~330 in this file with probability < 3.5% for a random choice of the fixed seeds (with the seeds
fixed, the outcome is deterministic).
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxmcv import sampling
from jaxmcv.sampling import BSDF_DIR, DIM, JITTER, LIGHT_POS, SAMPLERS, allocation_uniforms, pixel_samples, stream_seed

PAIRS = (JITTER, LIGHT_POS, BSDF_DIR)
BITS = 24  # float32 samples are multiples of 2^-24
CHI2_64 = stats.chi2.isf(1e-4, 63)     # 64 bins
CHI2_16x16 = stats.chi2.isf(1e-4, 255)  # 16 x 16 table


@functools.cache
def streams(sampler: str):
    """jit(seed (2,), pixels (P,), index (S,)) -> (P, S, DIM + 1): the pixel samples of `sampler`
    with allocation_uniforms appended as column DIM. (Every new (P, S) compiles, about 1 s here,
    so the tests below share shapes.)"""
    def one(seed, pixel, index):
        u = pixel_samples(seed, pixel, index, sampler)
        return jnp.concatenate([u, allocation_uniforms(seed, pixel, index)[:, None]], axis=-1)
    return jax.jit(jax.vmap(one, in_axes=(None, 0, None)))


def draw(sampler, pixels, index, key=0, dtype=np.float32):
    """(P, S, DIM + 1) float64 copies of the samples of `pixels` at `index`, under the seed of
    jax.random.key(key); checks on the way that they are of `dtype` and in [0, 1)."""
    u = np.asarray(streams(sampler)(stream_seed(jax.random.key(key)), jnp.asarray(pixels, jnp.int32),
                                    jnp.asarray(index, jnp.int32)))
    assert u.dtype == dtype and u.shape == (len(pixels), len(index), DIM + 1)
    assert np.all((u >= 0) & (u < 1))
    return u.astype(np.float64)


def quantised(u, bits):
    """floor(u · 2^bits) exactly (u is a multiple of 2^-24)."""
    return (u * (1 << BITS)).astype(np.int64) >> (BITS - bits)


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_pass_split_invariance(sampler):
    """Indices 0..255 in one call equal, bit for bit, the same indices drawn in three passes
    [0, 16), [16, 100), [100, 256); and a later pass [512, 528) equals those indices inside a batch
    384..639 (pixel_samples and allocation_uniforms, 4 pixels)."""
    pixels = np.array([0, 1, 77, 123456])
    whole = draw(sampler, pixels, np.arange(256))
    parts = [draw(sampler, pixels, np.arange(a, b)) for a, b in ((0, 16), (16, 100), (100, 256))]
    assert np.array_equal(whole, np.concatenate(parts, axis=1))
    later = draw(sampler, pixels, np.arange(512, 528))
    assert np.array_equal(later, draw(sampler, pixels, np.arange(384, 640))[:, 128:144])


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_float64_under_x64(sampler):
    """Under jax_enable_x64 the samples are float64 in [0, 1), carrying the float32 samples' 24 bits
    and 8 more (float32: every `draw` checks the dtype and the range)."""
    pixels, index = np.array([0, 1, 77, 123456]), np.arange(16)
    u32 = draw(sampler, pixels, index)
    with jax.enable_x64(True):
        u64 = draw(sampler, pixels, index, dtype=np.float64)
    assert np.array_equal(np.floor(u64 * 2.0 ** 24), u32 * 2.0 ** 24)


def test_sobol_generator_and_bit_reversal():
    """The five-step Sobol' dimension 1 equals its definition (XOR of v_b over the set bits b,
    v_0 = 2^31, v_{b+1} = v_b ^ (v_b >> 1)), and reverse_bits reverses, on 2000 random words."""
    v = [0x80000000]
    for _ in range(31):
        v.append(v[-1] ^ (v[-1] >> 1))
    x = np.random.default_rng(0).integers(0, 2 ** 32, 2000, dtype=np.uint64).astype(np.uint32)
    want = np.array([functools.reduce(lambda a, b: a ^ b, (v[b] for b in range(32) if int(w) >> b & 1), 0) for w in x],
                    np.uint32)
    rev = np.asarray(sampling._reverse_bits(jnp.asarray(x)))
    assert [int(f"{int(w):032b}"[::-1], 2) for w in x] == rev.tolist()
    assert np.array_equal(np.asarray(sampling._reverse_bits(sampling._sobol1_reversed(jnp.asarray(x)))), want)


LATER = 3 * 2 ** 20 + 5 * 2 ** 10  # a block aligned to 2^10, far into the stream
NET_INDEX = np.concatenate([np.arange(2048), LATER + np.arange(1024)])


def test_every_aligned_block_is_a_net():
    """For 6 streams (2 seeds x 3 pixels) and k = 0..10: every aligned block [m·2^k, (m+1)·2^k) of
    the indices 0..2047 (the first 2^k samples among them) and of the 1024 indices at LATER is, in
    each 2-D pair, a (0,k,2)-net (each 2^a x 2^(k−a) grid, a = 0..k, has one point per cell), and
    puts one point in each [j/2^k, (j+1)/2^k) of every 1-D dimension, of each pair's coordinates,
    and of allocation_uniforms."""
    U = np.concatenate([draw("stratified", [0, 1000, 2 ** 24 + 3], NET_INDEX, key=key) for key in (7, 8)])
    blocks = [U[:, :2048], U[:, 2048:]]
    for k in range(11):
        n = 1 << k
        for B in blocks:
            Bk = B.reshape(len(B), -1, n, DIM + 1)  # (stream, block, point, dim)
            for d in range(DIM + 1):
                cells = np.sort(quantised(Bk[..., d], k), axis=-1)
                assert (cells == np.arange(n)).all(), f"dim {d}, k={k}: not one point per interval"
            for sl in PAIRS:
                for a in range(k + 1):
                    cells = quantised(Bk[..., sl.start], a) << (k - a) | quantised(Bk[..., sl.start + 1], k - a)
                    assert (np.sort(cells, axis=-1) == np.arange(n)).all(), \
                        f"pair {sl}, k={k}, {2 ** a}x{2 ** (k - a)} grid: not a net"


@pytest.mark.parametrize("n", [3, 5, 7, 100, 1000])
def test_any_prefix_has_one_or_two_points_per_interval(n):
    """The first n samples (2^m ≤ n < 2^(m+1)) put 1 or 2 points in each [j/2^m, (j+1)/2^m) of every
    1-D dimension and in each elementary interval of area 2^-m of every pair, for 6 streams:
    [0, n) is the aligned block [0, 2^m), a net (exactly one point each), plus a part of the next
    aligned block [2^m, 2^(m+1)), itself a net (at most one more point each)."""
    m = n.bit_length() - 1
    U = np.concatenate([draw("stratified", [5, 6, 123457], NET_INDEX, key=key) for key in (21, 22)])[:, :n]
    # (a prefix of a batch is the batch of the prefix, test_pass_split_invariance: the shape is shared)
    for d in range(DIM + 1):
        counts = np.stack([np.bincount(q, minlength=1 << m) for q in quantised(U[..., d], m)])
        assert counts.min() >= 1 and counts.max() <= 2, f"dim {d}: counts in {counts.min()}..{counts.max()}"
    for sl in PAIRS:
        for a in range(m + 1):
            cells = quantised(U[..., sl.start], a) << (m - a) | quantised(U[..., sl.start + 1], m - a)
            counts = np.stack([np.bincount(c, minlength=1 << m) for c in cells])
            assert counts.min() >= 1 and counts.max() <= 2, f"pair {sl}, {2 ** a}x{2 ** (m - a)} grid"


def chi2_uniform(x):
    """Chi-square statistic of the 64-bin histogram of x (uniform in [0, 1) under H0)."""
    return stats.chisquare(np.bincount(quantised(x, 6), minlength=64)).statistic


def chi2_joint(x, y):
    """Chi-square statistic of the 16 x 16 table of (x, y) (independent uniforms under H0)."""
    return stats.chisquare(np.bincount(quantised(x, 4) * 16 + quantised(y, 4), minlength=256)).statistic


def test_independent_sampler_is_uniform_and_independent():
    """2048 pixels x 128 indices (262144 samples; 4096 per bin, 1024 per table cell): each dimension
    (and allocation_uniforms) is uniform; every two dimensions of one sample are independent; so is
    each dimension at neighbouring indices (2j, 2j+1) and (2j+1, 2j+2), and at neighbouring pixels
    (2p, 2p+1) and (2p+1, 2p+2). The pairs are disjoint, so each table counts independent draws.
    10 + 45 + 36 tests at the 1e-4 quantiles."""
    U = draw("independent", np.arange(2048), np.arange(128), key=11)  # (P, S, DIM + 1)
    flat = U.reshape(-1, DIM + 1)
    for d in range(DIM + 1):
        assert chi2_uniform(flat[:, d]) < CHI2_64, f"dim {d} not uniform"
    for a, b in itertools.combinations(range(DIM + 1), 2):
        assert chi2_joint(flat[:, a], flat[:, b]) < CHI2_16x16, f"dims {a}, {b} of one sample dependent"
    for d in range(DIM):
        for o in (0, 1):
            x, y = U[:, o:127:2, d], U[:, o + 1:128:2, d]
            assert chi2_joint(x.ravel(), y.ravel()) < CHI2_16x16, f"dim {d}: indices (i, i+1) dependent"
            x, y = U[o:2047:2, :, d], U[o + 1:2048:2, :, d]
            assert chi2_joint(x.ravel(), y.ravel()) < CHI2_16x16, f"dim {d}: pixels (p, p+1) dependent"


@pytest.mark.parametrize("index", [0, 37, 1023])
def test_stratified_point_is_uniform_over_pixels(index):
    """One fixed index across 2^16 pixels (each its own scramble; 1024 per bin, 256 per table
    cell): each dimension and allocation_uniforms is uniform, and every two of them are independent
    (also the two coordinates of a pair: both come from one shuffled index but are scrambled with
    independent seeds); allocation_uniforms is also independent of every independent-sampler
    dimension. 10 + 45 + 9 tests at the 1e-4 quantiles per index."""
    pixels = np.arange(1 << 16)
    S = draw("stratified", pixels, [index], key=13)[:, 0]
    I = draw("independent", pixels, [index], key=13)[:, 0]
    for d in range(DIM + 1):
        assert chi2_uniform(S[:, d]) < CHI2_64, f"dim {d} not uniform over pixels"
    for a, b in itertools.combinations(range(DIM + 1), 2):
        assert chi2_joint(S[:, a], S[:, b]) < CHI2_16x16, f"dims {a}, {b} dependent over pixels"
    for d in range(DIM):
        assert chi2_joint(S[:, DIM], I[:, d]) < CHI2_16x16, f"allocation vs independent dim {d} dependent"


def test_stratified_dimensions_are_padded():
    """Within a pixel, any two dimensions of one sample are independent (the padding: each pair
    and 1-D dimension shuffles the index with its own seed; sharing one would couple, e.g., the
    top bits of JITTER x and LIGHT_POS x exactly). 12 streams (4 seeds x 3 pixels) x the 3072
    NET_INDEX indices, 144 per table cell; the 45 pairs of the 10 streams at the 1e-4 quantile.
    Each dimension fills its 16 strata exactly within every 16 consecutive aligned indices, which
    only lowers the statistic's variance (a conservative test); the two coordinates of a pair,
    a net, give exactly 144 per cell."""
    U = np.concatenate([draw("stratified", [5, 6, 123457], NET_INDEX, key=key) for key in (7, 8, 21, 22)])
    flat = U.reshape(-1, DIM + 1)
    for a, b in itertools.combinations(range(DIM + 1), 2):
        assert chi2_joint(flat[:, a], flat[:, b]) < CHI2_16x16, f"dims {a}, {b} of one sample dependent"


def test_bad_sampler_name():
    with pytest.raises(ValueError, match=r"sampler='sobol-ish'; expected one of independent, stratified"):
        pixel_samples(stream_seed(jax.random.key(0)), 0, jnp.arange(4), "sobol-ish")


_TWO_DEVICES = r"""
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
import jaxmcv
from jaxmcv.sampling import allocation_uniforms, pixel_samples, stream_seed
devices = jax.devices()
assert len(devices) == 2, devices
seed = stream_seed(jax.random.key(3))
index = jnp.arange(64, dtype=jnp.int32)
f = jax.jit(jax.vmap(lambda p: jnp.concatenate([pixel_samples(seed, p, index, "stratified"),
                                                pixel_samples(seed, p, index, "independent"),
                                                allocation_uniforms(seed, p, index)[:, None]], -1)))
pixels = jnp.arange(1024, dtype=jnp.int32)
one = np.asarray(f(jax.device_put(pixels, devices[0])))
two = np.asarray(f(jax.device_put(pixels, NamedSharding(Mesh(np.array(devices), ("x",)), PartitionSpec("x")))))
assert (one == two).all(), "sharded over two devices: different samples"
scene = jaxmcv.load_scene("cornell-box:lights=40", resolution=(8, 8))
imgs = []
for d in devices:
    with jax.default_device(d):
        imgs.append(np.asarray(jaxmcv.render(scene, jaxmcv.MC(light_sampler="tree"), spp=8, key=jax.random.key(1)).rgb))
assert (imgs[0] == imgs[1]).all(), "device 1 renders another image"
print("ok")
"""


def test_streams_do_not_depend_on_the_device():
    """Two host devices (a subprocess with --xla_force_host_platform_device_count=2): the samples of
    1024 pixels x 64 indices drawn on one device and sharded over both are bit-identical, and a
    light-tree MC render on each device gives the same image (the stream is a hash of key, pixel,
    index and dimension, with nothing that depends on where it runs)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"),
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]
