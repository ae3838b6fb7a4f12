"""The primary sample space, and the samplers that fill it (docs/design.md §1–2).

Every estimator maps a point u of the unit cube to a path in the same way (jaxmcv.integrand). The
dimensions of u, by name:

    u[JITTER]        (2)  sub-pixel position: raster = pixel + u[JITTER]
    u[LIGHT_CHOICE]  (1)  the light choice (over all lights for MC; inside a cluster for MCV)
    u[LIGHT_POS]     (2)  the position on the chosen light (uniform by area)
    u[BSDF_LOBE]     (1)  the lobe of a BSDF sample (MIS only)
    u[BSDF_DIR]      (2)  the direction of a BSDF sample (MIS only)
    u[CLUSTER]       (1)  the choice of a light cluster (MCV only; then LIGHT_CHOICE descends in it)

One progressive stream: u is a pure function of (seed, pixel, global sample index, dimension),
computed with uint32 hashing only (no jax.random, no state). Sample i of pixel p is therefore the
same whether it is drawn in one batch 0..1023 or in a batch 512..527 of a later pass, and an image
does not depend on the tile size, the batch size, the pass split or the device count. `stream_seed`
turns a jax.random key into the two seed words.

Samplers:
- "independent": u[i, d] = the top 24 bits (float64: 32) of a murmur3-style hash (fmix32 chain) of
  (seed, pixel, i, d): i.i.d.-looking uniforms; the default for unbiasedness tests.
- "stratified" (every estimator's default): padded, scrambled Sobol' (Burley 2020, "Practical Hash-based Owen Scrambling"; the
  construction of pbrt-v4's PaddedSobol made progressive). Each 2-D pair (JITTER, LIGHT_POS,
  BSDF_DIR) is Sobol' dimensions 0 and 1 (van der Corput and the x+1 polynomial, a (0,2)-sequence)
  at the shuffled index i' = owen(i), each coordinate then Owen-scrambled with its own seed; each
  1-D dimension (LIGHT_CHOICE, BSDF_LOBE, CLUSTER) is an Owen-scrambled van der Corput of its own
  shuffled index. owen(x) scrambles x's bits as a binary fraction by the Laine–Karras/Burley hash
  (reverse bits, hash, reverse back): each output bit depends on itself and the bits above, so it
  is a bijection that maps aligned blocks of 2^k to aligned blocks of 2^k. Every pair and dimension
  has its own seeds, hashed from (seed, pixel, tag) ("padding"), which decorrelates them.

Guaranteed (tests/test_sampling.py): the samples of every aligned index block [m·2^k, (m+1)·2^k),
the first 2^k in particular, form a (0,k,2)-net in each pair (one point in every elementary
interval of area 2^-k) and put exactly one point in each [j/2^k, (j+1)/2^k) of every 1-D dimension,
for k up to 24 (float32 keeps the top 24 bits, float64 all 32); any prefix [0, n) with
2^k ≤ n < 2^(k+1) has 1 or 2 points in each of these intervals (a whole block plus part of the
next). Each individual point of a scrambled sequence is uniformly distributed over the scrambling
randomisation (the seeds), so the estimators stay unbiased.

`allocation_uniforms`: the same 1-D construction with its own seed, for MCV's stratified cluster
allocation; independent of every dimension of both samplers.

Replicates (``replicates=R``, `jaxmcv.Replicates`): sample i belongs to replicate r = i mod R and
is sample j = i div R of that replicate's own stream, whose per-pixel key is mixed with r; for the
stratified sampler the R streams are then independently scrambled sequences (R independent
randomised QMC estimates, whose spread gives an unbiased variance); the independent sampler's
u is unchanged (its samples are i.i.d. already), while `allocation_uniforms` becomes R streams for
either sampler. R = 1 is the stream above, bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, Key, UInt32

JITTER = slice(0, 2)
LIGHT_CHOICE = 2
LIGHT_POS = slice(3, 5)
BSDF_LOBE = 5
BSDF_DIR = slice(6, 8)
CLUSTER = 8
DIM = 9

SAMPLERS = ("independent", "stratified")
_PAIRS = (JITTER, LIGHT_POS, BSDF_DIR)
_SINGLES = (LIGHT_CHOICE, BSDF_LOBE, CLUSTER)
# Hash tags: one per-pixel key per family, then one seed per (pair or dimension, role).
_INDEPENDENT, _STRATIFIED, _ALLOCATION, _REPLICATE = 0, 1, 2, 3
_SHUFFLE, _SCRAMBLE_X, _SCRAMBLE_Y = 0, 1, 2


def one_minus_epsilon(dtype=jnp.float32):
    """The largest float below 1: uniforms are clamped to it so that u < 1 always holds."""
    return jnp.nextafter(jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype))


def _u32(c: int):
    return np.uint32(c)


def _fmix32(x: UInt32[Array, "..."]) -> UInt32[Array, "..."]:
    """MurmurHash3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    x = x ^ (x >> 16)
    x = x * _u32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * _u32(0xC2B2AE35)
    return x ^ (x >> 16)


def _fmix32_host(x: int) -> int:
    """_fmix32 on a Python int (for constants folded at trace time)."""
    m = 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x85EBCA6B) & m
    x ^= x >> 13
    x = (x * 0xC2B2AE35) & m
    return x ^ (x >> 16)


def _mix(h: UInt32[Array, "..."], w: UInt32[Array, "..."]) -> UInt32[Array, "..."]:
    """Absorb the word w into the hash state h (two finaliser rounds between any word and the output)."""
    return _fmix32(h ^ _fmix32(w))


def _mix_tag(h: UInt32[Array, "..."], tag: int) -> UInt32[Array, "..."]:
    """_mix with a static word: its finaliser folds into a constant."""
    return _fmix32(h ^ _u32(_fmix32_host(tag)))


def _pixel_key(seed: UInt32[Array, "2"], pixel, family: int) -> UInt32[Array, ""]:
    s = jnp.asarray(seed, jnp.uint32)
    return _mix_tag(_mix(_mix(s[0], s[1]), jnp.asarray(pixel).astype(jnp.uint32)), family)


def _reverse_bits(x: UInt32[Array, "..."]) -> UInt32[Array, "..."]:
    x = ((x >> 1) & _u32(0x55555555)) | ((x & _u32(0x55555555)) << 1)
    x = ((x >> 2) & _u32(0x33333333)) | ((x & _u32(0x33333333)) << 2)
    x = ((x >> 4) & _u32(0x0F0F0F0F)) | ((x & _u32(0x0F0F0F0F)) << 4)
    x = ((x >> 8) & _u32(0x00FF00FF)) | ((x & _u32(0x00FF00FF)) << 8)
    return (x >> 16) | (x << 16)


def _laine_karras(x: UInt32[Array, "..."], seed: UInt32[Array, ""]) -> UInt32[Array, "..."]:
    """Burley's Laine–Karras-style hash: each output bit depends only on the same and lower input
    bits (multiplication, addition and x·even carry upwards only), so on bit-reversed values it is
    an Owen scramble."""
    x = x ^ (x * _u32(0x3D20ADEA))
    x = x + seed
    x = x * ((seed >> 16) | _u32(1))
    x = x ^ (x * _u32(0x05526C56))
    return x ^ (x * _u32(0x53A22864))


def _owen_reversed(r: UInt32[Array, "..."], seed: UInt32[Array, ""]) -> UInt32[Array, "..."]:
    """owen(reverse_bits(r)): the nested uniform scramble of a value given bit-reversed."""
    return _reverse_bits(_laine_karras(r, seed))


def _sobol1_reversed(i: UInt32[Array, "..."]) -> UInt32[Array, "..."]:
    """reverse_bits(Sobol' dimension 1 of i): the XOR of v_b over the set bits b of i, with
    v_0 = 2^31, v_{b+1} = v_b ^ (v_b >> 1). v_b has bit 31−j set iff C(b, j) is odd, i.e. (Lucas)
    iff j ⊆ b, so bit j of the reversed result is the XOR of i's bits over the supersets of j:
    five butterfly steps instead of 32."""
    for s, m in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF), (16, 0x0000FFFF)):
        i = i ^ ((i >> s) & _u32(m))
    return i


def _to_unit(x: UInt32[Array, "..."], dtype) -> Float[Array, "..."]:
    """The top bits of x as a float in [0, 1), exactly: 24 for float32, 32 for float64."""
    bits = min(32, jnp.finfo(dtype).nmant + 1)
    u = (x >> (32 - bits)).astype(dtype) * jnp.asarray(2.0 ** -bits, dtype)
    return jnp.minimum(u, one_minus_epsilon(dtype))


def hash_unit(words: UInt32[Array, "... K"], tag: int, dtype=jnp.float32) -> Float[Array, "..."]:
    """A uniform in [0, 1) that is a hash of the K words of the last axis and a static ``tag``: a
    deterministic decision per input (e.g. per ray: pbrt-v4's alpha test, `jaxmcv.geometry._alpha`)."""
    h = jnp.full(words.shape[:-1], _u32(_fmix32_host(tag)), jnp.uint32)
    for k in range(words.shape[-1]):
        h = _mix(h, words[..., k])
    return _to_unit(h, dtype)


def _shuffled(r: UInt32[Array, " S"], key: UInt32[Array, ""], tag: int) -> UInt32[Array, " S"]:
    """i' = owen(i) with the seed of (key, tag), from r = reverse_bits(i)."""
    return _owen_reversed(r, _mix_tag(key, tag))


def _scrambled_vdc(r: UInt32[Array, " S"], key: UInt32[Array, ""], tag: int) -> UInt32[Array, " S"]:
    """An Owen-scrambled van der Corput of the shuffled index (a 1-D dimension), as 32 bits.
    vdc(i') = reverse_bits(i'), so owen(vdc(i')) = reverse_bits(hash(i'))."""
    i = _shuffled(r, key, 3 * tag + _SHUFFLE)
    return _owen_reversed(i, _mix_tag(key, 3 * tag + _SCRAMBLE_X))


def _scrambled_sobol_pair(r: UInt32[Array, " S"], key: UInt32[Array, ""], tag: int):
    """Owen-scrambled Sobol' dimensions 0 and 1 of the shuffled index (a 2-D pair), as 32 bits each."""
    i = _shuffled(r, key, 3 * tag + _SHUFFLE)
    return (_owen_reversed(i, _mix_tag(key, 3 * tag + _SCRAMBLE_X)),
            _owen_reversed(_sobol1_reversed(i), _mix_tag(key, 3 * tag + _SCRAMBLE_Y)))


def _check_sampler(sampler: str) -> None:
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler={sampler!r}; expected one of {', '.join(SAMPLERS)}")


def stream_seed(key: Key[Array, ""]) -> UInt32[Array, "2"]:
    """The two uint32 seed words of a stream, from a jax.random key (typed or legacy)."""
    return jax.random.bits(key, (2,), jnp.uint32)


def _replicate(key: UInt32[Array, ""], i: UInt32[Array, " S"], replicates: int):
    """(key of each sample's replicate (S,) or the key itself, index in it (S,)): module doc."""
    if replicates == 1:
        return key, i
    R = _u32(replicates)
    return _mix_tag(_mix(key, i % R), _REPLICATE), i // R


def pixel_samples(seed: UInt32[Array, "2"], pixel: Int[Array, ""], index: Int[Array, " S"],
                  sampler: str = "independent", replicates: int = 1) -> Float[Array, "S 9"]:
    """The primary samples with global indices `index` of one pixel, shape (S, DIM), each in
    [0, 1), of the default float dtype (float64 under jax_enable_x64). replicates: R interleaved
    independent streams (module doc); 1 (default) is one stream."""
    _check_sampler(sampler)
    dtype = jnp.result_type(float)
    i = jnp.asarray(index).astype(jnp.uint32)
    if sampler == "independent":
        h = _mix(_pixel_key(seed, pixel, _INDEPENDENT), i)
        cols = [_fmix32(h ^ _u32(_fmix32_host(d + 1))) for d in range(DIM)]
    else:
        key, i = _replicate(_pixel_key(seed, pixel, _STRATIFIED), i, replicates)
        r = _reverse_bits(i)
        cols = [None] * DIM
        for tag, sl in enumerate(_PAIRS):
            cols[sl.start], cols[sl.start + 1] = _scrambled_sobol_pair(r, key, tag)
        for tag, d in enumerate(_SINGLES, start=len(_PAIRS)):
            cols[d] = _scrambled_vdc(r, key, tag)
    return _to_unit(jnp.stack(cols, axis=-1), dtype)


def allocation_uniforms(seed: UInt32[Array, "2"], pixel: Int[Array, ""], index: Int[Array, " S"],
                        replicates: int = 1) -> Float[Array, " S"]:
    """A progressive stratified 1-D stream for MCV's stratified cluster allocation: an
    Owen-scrambled van der Corput of the shuffled index, like a 1-D dimension of the stratified
    sampler but with its own seed (independent of every dimension of both samplers); with
    ``replicates`` R, one such stream per replicate (module doc)."""
    key, i = _replicate(_pixel_key(seed, pixel, _ALLOCATION), jnp.asarray(index).astype(jnp.uint32), replicates)
    return _to_unit(_scrambled_vdc(_reverse_bits(i), key, 0), jnp.result_type(float))
