"""The primary sample space, and the samplers that fill it (DESIGN §1–2).

Every estimator maps a point u of the unit cube to a path in the same way (jaxmcv.integrand). The
dimensions of u, by name:

    u[JITTER]        (2)  sub-pixel position: raster = pixel + u[JITTER]
    u[LIGHT_CHOICE]  (1)  the light choice (over all lights for MC; inside a cluster for MCV)
    u[LIGHT_POS]     (2)  the position on the chosen light (uniform by area)
    u[BSDF_LOBE]     (1)  the lobe of a BSDF sample (MIS only)
    u[BSDF_DIR]      (2)  the direction of a BSDF sample (MIS only)
    u[CLUSTER]       (1)  the choice of a light cluster (MCV only; then LIGHT_CHOICE descends in it)

Randomness is counter-based: a pixel's samples come from fold_in(key, pixel) only, so an image
does not depend on the tile size, the batch size or the device count.

Samplers (per pixel, n samples):
- "independent": i.i.d. uniforms; the default for unbiasedness tests.
- "stratified": jittered strata with shuffled dimensions. Each 2-D pair (jitter, light position,
  BSDF direction) is stratified on a k x k grid when n = k² (otherwise each coordinate of the pair
  is Latin-hypercube stratified); each 1-D dimension is stratified into n intervals; the strata of
  different dimensions are paired by independent random permutations (pbrt's "padded" strategy).

Permutations (`permutation`): not `jax.random.permutation`, whose sort-based shuffle cost about as
much as a whole light-tree render (benchmarks/samplers.py). Sample i takes stratum
π(i) = (h(i) + r) mod n: h is a keyed bijection of [0, 2^k) ⊇ [0, n) (xor with key bits, multiply
by an odd constant, xorshift; three rounds), restricted to [0, n) by cycle walking (apply h again
while the value is ≥ n, which stays a bijection), and r is a uniform random rotation. The rotation
alone makes every π(i) exactly uniform over the n strata, so each sample is exactly uniform
whatever the hash's quality (the estimators stay unbiased); the hash only decorrelates how the
strata of different dimensions pair up.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, Key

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


def one_minus_epsilon(dtype=jnp.float32):
    """The largest float below 1: uniforms are clamped to it so that u < 1 always holds."""
    return jnp.nextafter(jnp.asarray(1.0, dtype), jnp.asarray(0.0, dtype))


_ODD = (0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D)  # odd multipliers: 2^32 / golden ratio, MurmurHash3 finaliser constants


def permutation(key: Key[Array, ""], n: int) -> Int[Array, " n"]:
    """A random permutation of 0..n−1 (module doc): π(i) = (h(i) + r) mod n, int32 (n,).

    Each π(i) is exactly uniform over 0..n−1 (the rotation r); h is a keyed bijection, cycle-walked
    into [0, n). O(n) work, no sort."""
    if n == 1:
        return jnp.zeros((1,), jnp.int32)
    bits = max(1, (n - 1).bit_length())
    mask = jnp.uint32((1 << bits) - 1)
    kh, kr = jax.random.split(key)
    seed = jax.random.bits(kh, (len(_ODD),), jnp.uint32)
    shift = max(1, bits // 2)

    def h(x):                                  # a bijection of [0, 2^bits): every step is one
        for j, odd in enumerate(_ODD):
            x = (x ^ (seed[j] & mask)) * jnp.uint32(odd) & mask
            x = x ^ (x >> shift)
        return x

    x = jax.lax.while_loop(lambda x: jnp.any(x >= n), lambda x: jnp.where(x >= n, h(x), x),
                           h(jnp.arange(n, dtype=jnp.uint32)))
    r = jax.random.randint(kr, (), 0, n, jnp.int32)
    return (x.astype(jnp.int32) + r) % n


def _stratified_1d(key, n: int):
    k1, k2 = jax.random.split(key)
    return (permutation(k2, n) + jax.random.uniform(k1, (n,))) / n


def _stratified_2d(key, n: int):
    k = math.isqrt(n)
    k1, k2, k3 = jax.random.split(key, 3)
    if k * k == n:
        i = permutation(k2, n)
        cells = jnp.stack([i % k, i // k], axis=-1)
        return (cells + jax.random.uniform(k1, (n, 2))) / k
    return jnp.stack([_stratified_1d(k1, n), _stratified_1d(k3, n)], axis=-1)


def pixel_samples(key: Key[Array, ""], n: int, sampler: str = "independent") -> Float[Array, "n 9"]:
    """The n primary samples of one pixel, shape (n, DIM), each in [0, 1)."""
    if sampler == "independent":
        u = jax.random.uniform(key, (n, DIM))
    elif sampler == "stratified":
        keys = jax.random.split(key, len(_PAIRS) + len(_SINGLES))
        u = jnp.zeros((n, DIM))
        for kk, sl in zip(keys, _PAIRS):
            u = u.at[:, sl].set(_stratified_2d(kk, n))
        for kk, d in zip(keys[len(_PAIRS):], _SINGLES):
            u = u.at[:, d].set(_stratified_1d(kk, n))
    else:
        raise ValueError(f"sampler={sampler!r}; expected one of {SAMPLERS}")
    return jnp.minimum(u, one_minus_epsilon(u.dtype))
