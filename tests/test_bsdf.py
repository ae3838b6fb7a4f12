"""Tests of jaxmcv.bsdf: frames, Fresnel, GGX, the three reflection models and the dispatcher.

Oracles: closed-form Fresnel at normal incidence, NumPy float64 reference implementations (complex
arithmetic for the Fresnel terms, the tan/φ form of D and Λ), quadrature over the hemisphere, and a
chi-square test of `sample`'s histogram against `pdf`. Every random draw has a fixed NumPy seed;
every statistical tolerance is stated in standard errors.

Compilation dominates the run time, so the file compiles few functions: the batched f / pdf / sample
at one batch size NB (BSDF parameters are arguments, so every material shares them; single-point
calls are broadcast to NB), the hemisphere quadrature, and one function per remaining test. The
float64 run is a subprocess (jax_enable_x64 is global) started when the module's tests begin, so
that it compiles on the other core while they run.
"""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import bsdf as B
from jaxmcv.model import COATED_DIFFUSE, CONDUCTOR, DIELECTRIC, DIFFUSE, DIFFUSE_TRANSMISSION, Materials
from conftest import fast_compile_env


def mk(kind, R=(0.8, 0.6, 0.4), alpha=(0.2, 0.2), eta=(1.5, 1.5, 1.5), k=(0.0, 0.0, 0.0)):
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return B.BSDFParams(kind=jnp.int32(kind), reflectance=f32(R), alpha=f32(alpha), eta=f32(eta), k=f32(k))


def direction(cos_theta, phi=0.0):
    s = math.sqrt(max(0.0, 1.0 - cos_theta * cos_theta))
    return jnp.array([s * math.cos(phi), s * math.sin(phi), cos_theta], jnp.float32)


GOLD = dict(eta=(0.143, 0.374, 1.442), k=(3.983, 2.385, 1.603))
WHITE_METAL = dict(eta=(1.0, 1.0, 1.0), k=(1e3, 1e3, 1e3))  # F ≈ 1 at every angle

# Batched kernels: params shared, directions / uniforms batched (always NB rows: one compile each).
NB = 1 << 14
_f_b = jax.jit(jax.vmap(B.f, in_axes=(None, 0, 0)))
_pdf_b = jax.jit(jax.vmap(B.pdf, in_axes=(None, 0, 0)))
_sample_b = jax.jit(jax.vmap(B.sample, in_axes=(None, 0, 0)))


def _pad(x):
    x = jnp.asarray(x, jnp.float32)
    x = x[None] if x.ndim == 1 else x
    n = x.shape[0]
    assert n <= NB
    return jnp.concatenate([x, jnp.broadcast_to(x[-1:], (NB - n,) + x.shape[1:])]), n


def _batched(kernel):
    def call(params, a, b):
        single = jnp.ndim(a) == 1 and jnp.ndim(b) == 1
        a, b = jnp.broadcast_arrays(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
        (a, n), (b, _) = _pad(a), _pad(b)
        out = jax.tree.map(lambda y: y[:n], kernel(params, a, b))
        return jax.tree.map(lambda y: y[0], out) if single else out
    return call


# Any number of rows up to NB, or a single point, through the same three compilations.
f_b, pdf_b, sample_b = _batched(_f_b), _batched(_pdf_b), _batched(_sample_b)


@pytest.fixture(scope="module", autouse=True)
def _x64_subprocess():
    """Start the float64 run (see test_float64_agrees_with_float32) as the module's tests begin."""
    global _X64_PROC
    _X64_PROC = subprocess.Popen([sys.executable, "-c", _X64_SCRIPT, json.dumps(_x64_cases())],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=fast_compile_env(JAX_PLATFORMS="cpu"))   # a tolerance check
    yield
    if _X64_PROC.poll() is None:
        _X64_PROC.kill()
    _X64_PROC.wait()


# ----------------------------------------------------------------------------------------- frames

def test_frame_orthonormal_and_roundtrip():
    n = np.random.default_rng(0).normal(size=(2000, 3))
    special = jnp.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-0.0, -0.0, -1], [-0.0, 0, 1],
                         [1e-4, 0, -1], [0, 1e-4, -1], [-1e-7, 1e-7, -1], [0.6, 0, 0.8]], jnp.float32)
    n = jnp.concatenate([n, special]).astype(jnp.float32)
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    v = jnp.asarray(np.random.default_rng(1).normal(size=n.shape), jnp.float32)
    F, loc, back = jax.jit(jax.vmap(lambda n, v: (B.frame(n), B.to_local(B.frame(n), v),
                                                  B.to_world(B.frame(n), B.to_local(B.frame(n), v)))))(n, v)
    F, n, v = np.asarray(F, np.float64), np.asarray(n, np.float64), np.asarray(v, np.float64)
    assert np.allclose(np.einsum("nij,nkj->nik", F, F), np.eye(3), atol=2e-6)
    assert np.allclose(np.cross(F[:, 0], F[:, 1]), n, atol=2e-6)  # right-handed: s × t = n
    assert np.array_equal(F[:, 2], n)
    assert np.allclose(loc[:, 2], np.sum(v * n, -1), atol=1e-5)
    assert np.allclose(back, v, atol=1e-5)


# ---------------------------------------------------------------------------------------- Fresnel

def np_fresnel_complex(cos_i, n):
    """Reference unpolarised Fresnel, complex arithmetic in float64: n may be complex (η + iκ)
    or real < 1 (light from the denser side, with total internal reflection)."""
    cos_i = np.asarray(cos_i, np.float64)
    n = np.asarray(n, np.complex128)
    s2 = 1.0 - cos_i ** 2
    nct = np.sqrt(n * n - s2 + 0j)  # n cosθt, principal branch (Re ≥ 0: the physical one)
    rs = (cos_i - nct) / (cos_i + nct)
    rp = (n * n * cos_i - nct) / (n * n * cos_i + nct)
    return 0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2)


def test_fresnel_normal_incidence_and_grazing():
    eta = jnp.array([0.143, 0.2, 1.0, 1.5, 2.5], jnp.float32)
    k = jnp.array([3.983, 3.9, 1e3, 0.0, 10.0], jnp.float32)
    Fc = jax.jit(B.fresnel_conductor)(jnp.float32(1.0), eta, k)
    assert jnp.allclose(Fc, ((eta - 1) ** 2 + k ** 2) / ((eta + 1) ** 2 + k ** 2), rtol=1e-5)
    e = jnp.float32([1.1, 1.33, 1.5, 2.4])
    Fd = jax.jit(jax.vmap(B.fresnel_dielectric, in_axes=(None, 0)))
    assert jnp.allclose(Fd(jnp.float32(1.0), e), ((e - 1) / (e + 1)) ** 2, atol=1e-6)
    assert jnp.allclose(Fd(jnp.float32(0.0), e), 1.0, atol=1e-6)
    assert jnp.all(Fd(jnp.float32(1e-6), e) > 1 - 1e-4)
    Fc_at = jax.jit(B.fresnel_conductor)
    assert jnp.allclose(Fc_at(jnp.float32(0.0), eta, k), 1.0, atol=1e-6)
    assert jnp.all(Fc_at(jnp.float32(1e-6), eta, k) > 1 - 1e-4)


@jax.jit
def _fresnel_table(c, eta, k, e):
    """Conductor (len(c), 3); dielectric from outside and from inside, and the κ = 0 conductor,
    (len(e), len(c)) each."""
    cond = jax.vmap(B.fresnel_conductor, in_axes=(0, None, None))(c, eta, k)
    diel = jax.vmap(jax.vmap(B.fresnel_dielectric, in_axes=(0, None)), in_axes=(None, 0))
    out, inside = diel(c, e), diel(-c, e)
    k0 = jax.vmap(jax.vmap(lambda ci, ei: B.fresnel_conductor(ci, jnp.full(3, ei), jnp.zeros(3))[0],
                           in_axes=(0, None)), in_axes=(None, 0))(c, e)
    return cond, out, inside, k0


def test_fresnel_matches_float64_complex_reference():
    c = np.concatenate([np.linspace(0, 1, 401), [1e-6, 1e-3, 0.999999]]).astype(np.float32)
    e = np.float32([1.01, 1.33, 1.5, 2.4])
    for i, (eta, k) in enumerate([(GOLD["eta"], GOLD["k"]), ((0.2, 1.5, 2.5), (3.9, 0.0, 10.0)),
                                  ((1.0, 1.0, 1.0), (1e3, 1e3, 1e3))]):
        table = _fresnel_table(c, np.float32(eta), np.float32(k), e)
        cond, out, inside, k0 = (np.asarray(x, np.float64) for x in table)
        ref = np.stack([np_fresnel_complex(c, ee + 1j * kk) for ee, kk in zip(eta, k)], -1)
        assert np.max(np.abs(cond - ref)) < 2e-5
        if i == 0:
            for j, ee in enumerate(e):
                # From outside, and from inside (cos < 0: η → 1/η, total internal reflection).
                assert np.max(np.abs(out[j] - np_fresnel_complex(c, ee))) < 2e-5
                assert np.max(np.abs(inside[j] - np_fresnel_complex(c, 1 / ee))) < 2e-5
            assert np.max(np.abs(k0 - out)) < 2e-5  # κ = 0 conductor = dielectric for η ≥ 1


def test_fresnel_hemispherical_averages():
    mu = (np.arange(200000) + 0.5) / 200000
    es = [1.1, 1.33, 1.5, 2.0]
    ext, internal = jax.jit(jax.vmap(lambda e: (B.fresnel_hemispherical(e), B.fresnel_hemispherical_internal(e))))(
        jnp.float32(es))
    for i, e in enumerate(es):
        assert abs(float(ext[i]) - float(np.sum(2 * mu * np_fresnel_complex(mu, e)) / mu.size)) < 1e-5
        # The reciprocity relation the coated model relies on, against direct integration.
        assert abs(float(internal[i]) - float(np.sum(2 * mu * np_fresnel_complex(mu, 1 / e)) / mu.size)) < 2e-4


# ---------------------------------------------------------------------------------------- GGX

def np_D(h, ax, ay):
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    cos2 = h[..., 2] ** 2
    sin2 = h[..., 0] ** 2 + h[..., 1] ** 2  # not 1 − cos²: exact near the normal
    tan2 = sin2 / cos2
    cphi2 = np.where(sin2 > 0, h[..., 0] ** 2 / np.maximum(sin2, 1e-300), 1.0)
    e = tan2 * (cphi2 / ax ** 2 + (1 - cphi2) / ay ** 2)
    return 1.0 / (np.pi * ax * ay * cos2 ** 2 * (1 + e) ** 2)


def np_Lambda(w, ax, ay):
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    sin2 = w[..., 0] ** 2 + w[..., 1] ** 2
    a2 = np.where(sin2 > 0, (w[..., 0] ** 2 * ax ** 2 + w[..., 1] ** 2 * ay ** 2) / np.maximum(sin2, 1e-300), 0)
    return 0.5 * (-1 + np.sqrt(1 + a2 * sin2 / w[..., 2] ** 2))


def random_upper(seed, n):
    """n random unit directions in the upper hemisphere (float32, NumPy generator: no compiles)."""
    w = np.random.default_rng(seed).normal(size=(n, 3))
    w[:, 2] = np.abs(w[:, 2]) + 1e-3
    return jnp.asarray(w / np.linalg.norm(w, axis=-1, keepdims=True), jnp.float32)


def uniforms(seed, shape):
    """u ∈ [0, 1) in float32, from a fixed NumPy seed."""
    return jnp.asarray(np.random.default_rng(seed).random(shape), jnp.float32)


@jax.jit
@jax.vmap
def _ggx_terms(h, wo, wi, alpha):
    return B.ggx_D(h, alpha), B.smith_G2(wo, wi, alpha), B.smith_G1(wo, alpha), B.ggx_visibility(wo, wi, alpha)


@pytest.mark.parametrize("alpha", [(1e-3, 1e-3), (0.05, 0.05), (0.1, 0.4), (1.0, 1.0), (0.7, 0.02)])
def test_ggx_matches_float64_reference(alpha):
    ax, ay = alpha
    a = jnp.broadcast_to(jnp.float32(alpha), (4000, 2))
    h = random_upper(2, 4000)
    wo, wi = random_upper(3, 4000), random_upper(4, 4000)
    h64, wo64, wi64 = (np.asarray(x, np.float64) for x in (h, wo, wi))
    D, G2, G1, V = _ggx_terms(h, wo, wi, a)
    D_ref = np_D(h64, ax, ay)
    keep = D_ref > 1e-30
    assert np.max(np.abs(np.asarray(D)[keep] / D_ref[keep] - 1)) < 5e-5
    G2_ref = 1 / (1 + np_Lambda(wo64, ax, ay) + np_Lambda(wi64, ax, ay))
    assert np.max(np.abs(np.asarray(G2) - G2_ref)) < 2e-5
    assert np.max(np.abs(np.asarray(G1) - 1 / (1 + np_Lambda(wo64, ax, ay)))) < 2e-5
    V_ref = G2_ref / (4 * wo64[:, 2] * wi64[:, 2])
    assert np.max(np.abs(np.asarray(V) / V_ref - 1)) < 5e-5


def test_models_match_float64_reference():
    """f of the conductor and the coated model against a NumPy float64 assembly of the formulas."""
    wo, wi = random_upper(20, 2000), random_upper(21, 2000)
    o, i = np.asarray(wo, np.float64), np.asarray(wi, np.float64)
    h = (o + i) / np.linalg.norm(o + i, axis=-1, keepdims=True)
    ax, ay = 0.15, 0.4
    DG = np_D(h, ax, ay) / (1 + np_Lambda(o, ax, ay) + np_Lambda(i, ax, ay)) / (4 * o[:, 2] * i[:, 2])
    cos_h = np.sum(o * h, -1)
    cond = np.stack([np_fresnel_complex(cos_h, e + 1j * kk) for e, kk in zip(GOLD["eta"], GOLD["k"])], -1)
    got = f_b(mk(CONDUCTOR, alpha=(ax, ay), **GOLD), wo, wi)
    assert np.allclose(got, cond * DG[:, None], rtol=2e-4)
    eta, R = 1.5, np.array([0.8, 0.6, 0.4])
    mu = (np.arange(100000) + 0.5) / 100000
    F_int = np.sum(2 * mu * np_fresnel_complex(mu, 1 / eta)) / mu.size
    diff = ((1 - np_fresnel_complex(o[:, 2], eta)) * (1 - np_fresnel_complex(i[:, 2], eta)))[:, None] * R / (
        np.pi * eta ** 2 * (1 - R * F_int))
    want = (np_fresnel_complex(cos_h, eta) * DG)[:, None] + diff
    got = f_b(mk(COATED_DIFFUSE, R=R, alpha=(ax, ay), eta=(eta,) * 3), wo, wi)
    assert np.allclose(got, want, rtol=2e-4)
    got = f_b(mk(COATED_DIFFUSE, R=R, alpha=(0.0, 0.0), eta=(eta,) * 3), wo, wi)  # smooth coat: a delta
    assert np.allclose(got, diff, rtol=2e-4)


# A quadrature grid over the upper hemisphere, uniform in (θ, φ), 1024 × 1024 cells; each cell's
# weight is its exact solid angle (cos θ_a − cos θ_b) Δφ. Cells nest in 32 × 64 histogram bins.
NT, NP, BT, BP = 1024, 1024, 32, 64


@pytest.fixture(scope="module")
def grid():
    te = np.linspace(0, np.pi / 2, NT + 1)
    pe = np.linspace(0, 2 * np.pi, NP + 1)
    tm, pm = 0.5 * (te[1:] + te[:-1]), 0.5 * (pe[1:] + pe[:-1])
    dw = (np.cos(te[:-1]) - np.cos(te[1:]))[:, None] * (pe[1] - pe[0]) * np.ones(NP)[None]
    T, P = np.meshgrid(tm, pm, indexing="ij")
    w = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    return jnp.asarray(w.reshape(-1, 3), jnp.float32), jnp.asarray(dw.reshape(-1), jnp.float32)


@jax.jit
def _quadrature(params, wo, wi, dw):
    """(∫ pdf dω, per-bin pdf mass (BT*BP,), ∫ f cosθi dω (3,)) over the grid."""
    wo_b = jnp.broadcast_to(wo, wi.shape)
    p = jax.vmap(B.pdf, in_axes=(None, 0, 0))(params, wo_b, wi) * dw
    fc = jax.vmap(B.f, in_axes=(None, 0, 0))(params, wo_b, wi) * (wi[:, 2] * dw)[:, None]
    mass = p.reshape(BT, NT // BT, BP, NP // BP).sum((1, 3)).reshape(-1)
    return p.sum(), mass, fc.sum(0)


NSAMP = 8 * NB


def _histogram(params, wo, seed):
    """Counts of NSAMP samples of wi in the (θ, φ) bins, and the number of failed samples."""
    u = uniforms(seed, (NSAMP, 3))
    wo_b = jnp.broadcast_to(wo, (NB, 3))
    wi, p = zip(*[_sample_b(params, wo_b, u[i * NB:(i + 1) * NB])[:2] for i in range(NSAMP // NB)])
    wi, ok = np.concatenate(wi).astype(np.float64), np.concatenate(p) > 0
    theta = np.arccos(np.clip(wi[:, 2], -1, 1))
    phi = np.mod(np.arctan2(wi[:, 1], wi[:, 0]), 2 * np.pi)
    it = np.clip((theta / (np.pi / 2) * BT).astype(int), 0, BT - 1)
    ip = np.clip((phi / (2 * np.pi) * BP).astype(int), 0, BP - 1)
    counts = np.bincount(np.where(ok, it * BP + ip, BT * BP), minlength=BT * BP + 1)
    return counts[:-1], counts[-1]


def chi2_pvalue(observed, expected, min_expected=5.0):
    """Pearson chi-square; bins with expected < min_expected are pooled into one (if that pool
    holds enough), dof = bins − 1. Survival function via the regularised upper gamma."""
    observed, expected = np.asarray(observed, np.float64), np.asarray(expected, np.float64)
    small = expected < min_expected
    obs = list(observed[~small])
    exp = list(expected[~small])
    if expected[small].sum() >= min_expected:
        obs.append(observed[small].sum())
        exp.append(expected[small].sum())
    else:  # too little to pool: fold it into the largest bin
        j = int(np.argmax(exp))
        obs[j] += observed[small].sum()
        exp[j] += expected[small].sum()
    obs, exp = np.array(obs), np.array(exp)
    chi2 = float(np.sum((obs - exp) ** 2 / exp))
    dof = len(obs) - 1
    return float(jax.scipy.special.gammaincc(dof / 2.0, chi2 / 2.0)), chi2, dof


SAMPLER_CASES = [
    ("diffuse", mk(DIFFUSE)),
    ("conductor a=0.05", mk(CONDUCTOR, alpha=(0.05, 0.05), **GOLD)),
    ("conductor a=0.2", mk(CONDUCTOR, alpha=(0.2, 0.2), **GOLD)),
    ("conductor a=(0.1,0.4)", mk(CONDUCTOR, alpha=(0.1, 0.4), **GOLD)),
    ("conductor a=1", mk(CONDUCTOR, alpha=(1.0, 1.0), **GOLD)),
    ("coated a=0.05", mk(COATED_DIFFUSE, alpha=(0.05, 0.05))),
    ("coated a=(0.3,0.1)", mk(COATED_DIFFUSE, alpha=(0.3, 0.1), R=(0.2, 0.1, 0.05))),
    ("coated smooth", mk(COATED_DIFFUSE, alpha=(0.0, 0.0))),
]


@pytest.mark.parametrize("name,params", SAMPLER_CASES, ids=[c[0] for c in SAMPLER_CASES])
def test_pdf_normalised_and_chi2_against_sample(grid, name, params):
    wi, dw = grid
    for i, c in enumerate([1.0, 0.6, 0.15]):
        wo = direction(c, phi=0.3)
        total, mass, _ = _quadrature(params, wo, wi, dw)
        counts, n_fail = _histogram(params, wo, 10 + i)
        total = float(total)
        assert total <= 1 + 2e-3, (name, c, total)
        if name in ("diffuse", "coated smooth"):  # no lobe that reflects below the horizon
            assert abs(total - 1) < 2e-3, (name, c, total)
        # ∫ pdf + P(failed sample) = 1: failures are the reflections below the horizon.
        p_fail = float(n_fail) / NSAMP
        se = math.sqrt(max(p_fail * (1 - p_fail), 1 / NSAMP) / NSAMP)
        assert abs(total + p_fail - 1) < 5 * se + 2e-3, (name, c, total, p_fail)
        # Chi-square of the successful samples against the normalised bin masses.
        expected = np.asarray(mass) / float(np.sum(mass)) * float(np.sum(counts))
        p, chi2, dof = chi2_pvalue(counts, expected)
        assert p > 1e-3, (name, c, p, chi2, dof)


def test_chi2_has_power(grid):
    """Negative control: samples of α = 0.2 against the pdf of α = 0.22 must be rejected."""
    wi, dw = grid
    wo = direction(0.6, 0.3)
    _, mass, _ = _quadrature(mk(CONDUCTOR, alpha=(0.22, 0.22), **GOLD), wo, wi, dw)
    counts, _ = _histogram(mk(CONDUCTOR, alpha=(0.2, 0.2), **GOLD), wo, 10)
    p, _, _ = chi2_pvalue(counts, np.asarray(mass) / float(np.sum(mass)) * float(np.sum(counts)))
    assert p < 1e-6


def test_pdf_small_alpha_at_most_one(grid):
    wi, dw = grid
    for params in [mk(CONDUCTOR, alpha=(0.01, 0.01), **GOLD), mk(COATED_DIFFUSE, alpha=(0.01, 0.02))]:
        for c in [1.0, 0.5]:
            total, _, _ = _quadrature(params, direction(c), wi, dw)
            assert float(total) <= 1.02


def test_white_conductor_albedo_by_quadrature(grid):
    """The single-scattering energy loss quoted in _conductor's docstring (F = 1, normal incidence)."""
    wi, dw = grid
    got = [float(_quadrature(mk(CONDUCTOR, alpha=(a, a), **WHITE_METAL), direction(1.0), wi, dw)[2][0])
           for a in (0.2, 0.5, 1.0)]
    assert np.allclose(got, [0.95, 0.69, 0.31], atol=0.01), got


# ----------------------------------------------------------------------- sample / pdf / f agree

CONSISTENCY_CASES = SAMPLER_CASES + [
    ("conductor smooth", mk(CONDUCTOR, alpha=(5e-4, 5e-4), **GOLD)),
    ("conductor a=1e-3", mk(CONDUCTOR, alpha=(1e-3, 1e-3), **GOLD)),
    ("dielectric", mk(DIELECTRIC)),
]


@pytest.mark.parametrize("name,params", CONSISTENCY_CASES, ids=[c[0] for c in CONSISTENCY_CASES])
def test_sample_returns_pdf_and_f(name, params):
    n = NB
    u = uniforms(5, (n, 3))
    u = u.at[:8].set(jnp.array([[0, 0, 0], [1 - 2 ** -24] * 3, [0, 1 - 2 ** -24, 0], [1 - 2 ** -24, 0, 0.5],
                                [0.5, 0, 0], [0.5, 0.5, 0.5], [0, 0.5, 1 - 2 ** -24], [0.99, 0.0, 0.25]]))
    c = jnp.concatenate([jnp.linspace(-1, 1, n // 2), jnp.linspace(-1, 1, n // 2) ** 3])  # both sides, grazing
    c = jnp.where(c == 0, 1e-6, c)
    phi = jnp.linspace(0, 20, n)
    s = jnp.sqrt(1 - c * c)
    wo = jnp.stack([s * jnp.cos(phi), s * jnp.sin(phi), c], -1).astype(jnp.float32)
    wi, p, fv = sample_b(params, wo, u)
    for x in (wi, p, fv):
        assert jnp.all(jnp.isfinite(x))
    ok = p > 0
    assert jnp.all(jnp.where(ok, wi[:, 2] * wo[:, 2] > 0, True))  # same side as wo
    assert jnp.allclose(jnp.linalg.norm(wi, axis=-1), 1.0, atol=1e-5)
    assert jnp.all(jnp.where(ok[:, None], True, fv == 0))
    assert jnp.allclose(pdf_b(params, wo, wi), p, rtol=1e-5, atol=0)
    assert jnp.allclose(f_b(params, wo, wi), fv, rtol=1e-5, atol=0)
    if name == "dielectric" or name == "conductor smooth":
        assert not jnp.any(ok)
    elif name in ("diffuse", "coated smooth"):  # no lobe that reflects below the horizon
        assert jnp.mean(ok) > 0.999


@jax.jit
@functools.partial(jax.vmap, in_axes=(0, None, 0))
def _vndf_both(wo, alpha, u):
    h = B.ggx_sample_vndf(wo, alpha, u)
    wi = 2 * jnp.dot(wo, h) * h - wo
    ok = (wi[2] > 1e-2) & (wo[2] > 1e-2)
    return ok, B.ggx_vndf_pdf(wo, h, alpha) / (4 * jnp.dot(wo, h)), B.ggx_reflection_pdf(wo, wi, alpha)


@pytest.mark.parametrize("alpha", [(0.05, 0.05), (0.3, 0.1), (1.0, 1.0)])
def test_vndf_jacobian(alpha):
    """pdf(wi) = D_wo(h) / (4 wo·h) at the sampled h: the reflection Jacobian in ggx_reflection_pdf."""
    n = 4096
    u = uniforms(6, (n, 2))
    wo = random_upper(7, n)
    ok, lhs, rhs = _vndf_both(wo, jnp.float32(alpha), u)
    assert jnp.allclose(jnp.where(ok, lhs, 1), jnp.where(ok, rhs, 1), rtol=2e-3)


# -------------------------------------------------------------------------- reciprocity, energy

@pytest.mark.parametrize("params", [mk(DIFFUSE), mk(CONDUCTOR, alpha=(0.1, 0.4), **GOLD),
                                    mk(COATED_DIFFUSE, alpha=(0.3, 0.05)), mk(COATED_DIFFUSE, alpha=(0, 0))],
                         ids=["diffuse", "conductor", "coated", "coated smooth"])
def test_reciprocity(params):
    wo, wi = random_upper(8, NB), random_upper(9, NB)
    a, b = f_b(params, wo, wi), f_b(params, wi, wo)
    assert jnp.all(a > 0)
    assert jnp.allclose(a, b, rtol=1e-5, atol=0)


ALBEDO_COS = (1.0, 0.5, 0.05, 1e-3)


def _albedo(params, chunks=4, seed=11):
    """∫ f cosθi dωi at each wo of ALBEDO_COS by importance sampling with `sample`: chunks × NB/4
    samples per wo. Returns (mean, standard error), each (len(ALBEDO_COS), 3)."""
    m = len(ALBEDO_COS)
    wo = jnp.repeat(jnp.stack([direction(c, 0.7) for c in ALBEDO_COS]), NB // m, 0)
    u = uniforms(seed, (chunks, NB, 3))
    x = []
    for i in range(chunks):
        wi, p, fv = _sample_b(params, wo, u[i])
        x.append(np.asarray(jnp.where(p[:, None] > 0, fv * jnp.abs(wi[:, 2:3]) / jnp.where(p > 0, p, 1)[:, None], 0),
                            np.float64).reshape(m, NB // m, 3))
    x = np.concatenate(x, 1)
    return x.mean(1), x.std(1) / math.sqrt(x.shape[1])


def test_energy_conservation():
    R = (0.9, 0.5, 0.1)
    m, _ = _albedo(mk(DIFFUSE, R=R))  # white-furnace-like: exactly R per sample
    assert np.allclose(m, np.broadcast_to(R, m.shape), rtol=1e-5)
    for alpha in [(0.05, 0.05), (0.2, 0.2), (0.1, 0.5), (1.0, 1.0)]:
        for params in [mk(CONDUCTOR, alpha=alpha, **WHITE_METAL), mk(CONDUCTOR, alpha=alpha, **GOLD),
                       mk(COATED_DIFFUSE, R=(1, 1, 1), alpha=alpha, eta=(1.5,) * 3),
                       mk(COATED_DIFFUSE, R=(1, 1, 1), alpha=alpha, eta=(2.4,) * 3)]:
            m, se = _albedo(params)
            assert np.all(m <= 1 + 4 * se + 1e-6), (params, m, se)
    # Smooth coat, white base: the albedo is exactly 1 − F(cosθo) (the internal series is closed).
    m, se = _albedo(mk(COATED_DIFFUSE, R=(1, 1, 1), alpha=(0, 0)))
    expect = 1 - np.array([np_fresnel_complex(c, 1.5) for c in ALBEDO_COS])[:, None]
    assert np.all(np.abs(m - expect) < 4 * se + 1e-5), (m, expect, se)


# -------------------------------------------------------------------------------------- extremes

EXTREME_ALPHAS = [(0, 0), (1e-4, 1e-4), (1e-3, 1e-3), (5e-3, 5e-3), (1, 1), (1e-4, 1)]


def _extreme_directions():
    """(wo, wi, u) rows: wo at grazing (1e-6), on the horizon, at the normal, below; wi at the normal,
    the mirror, below, on the horizon, grazing; u at 0 and 1 − ε."""
    rows = []
    for co in [1e-6, 0.5, 1.0, 0.0, -0.5, -1e-6]:
        wo = direction(co, 0.4)
        for wi in [jnp.float32([0, 0, 1]), wo * jnp.float32([-1, -1, 1]), jnp.float32([0.6, 0, -0.8]),
                   jnp.float32([1, 0, 0]), direction(1e-6, 2.0)]:
            for u in [jnp.zeros(3), jnp.full(3, 1 - 2 ** -24), jnp.float32([0.5, 0, 1 - 2 ** -24])]:
                rows.append((wo, wi, u))
    return tuple(jnp.stack(x).astype(jnp.float32) for x in zip(*rows))


def test_extremes_finite_values():
    wo, wi, u = _extreme_directions()
    for kind in [DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC]:
        for alpha in EXTREME_ALPHAS:
            p = mk(kind, alpha=alpha, eta=(1.5, 0.4, 0.2), k=(0.0, 2.4, 3.9))
            fv, pv = f_b(p, wo, wi), pdf_b(p, wo, wi)
            ws, ps, fs = sample_b(p, wo, u)
            for x in (fv, pv, ws, ps, fs):
                assert jnp.all(jnp.isfinite(x)), (kind, alpha)
            assert jnp.all(fv >= 0) and jnp.all(pv >= 0) and jnp.all(ps >= 0) and jnp.all(fs >= 0)


@jax.jit
@functools.partial(jax.vmap, in_axes=(None, 0, None, None, 0, 0, 0))
def _grad_f_pdf(R, alpha, eta, k, kind, wo, wi):
    """d/d(R, α, η, κ) of log(1 + Σ f) + log(1 + pdf) (the logs keep huge values from overflowing)."""
    def loss(R, alpha, eta, k):
        p = B.BSDFParams(kind=kind, reflectance=R, alpha=alpha, eta=eta, k=k)
        return jnp.log1p(jnp.sum(B.f(p, wo, wi))) + jnp.log1p(B.pdf(p, wo, wi))
    return jax.grad(loss, argnums=(0, 1, 2, 3))(R, alpha, eta, k)


def test_extremes_finite_gradients():
    wo, wi, _ = _extreme_directions()
    kinds, alphas = np.meshgrid(np.arange(4), np.arange(len(EXTREME_ALPHAS)), indexing="ij")
    kinds, alphas = kinds.ravel(), np.float32(EXTREME_ALPHAS)[alphas.ravel()]
    m = wo.shape[0]
    grads = _grad_f_pdf(jnp.float32([0.5, 0.7, 1.0]), jnp.repeat(alphas, m, 0), jnp.float32([1.5, 0.4, 0.2]),
                        jnp.float32([0.0, 2.4, 3.9]), jnp.repeat(jnp.int32(kinds), m),
                        jnp.tile(wo, (len(kinds), 1)), jnp.tile(wi, (len(kinds), 1)))
    for g in grads:
        assert jnp.all(jnp.isfinite(g))
    assert jnp.any(grads[1] != 0)  # rough lobes do depend on α


def test_raw_microfacet_finite_at_alpha_1e4():
    """Below ALPHA_SMOOTH the materials use a delta lobe, but the GGX pieces themselves stay finite."""
    a = jnp.float32([1e-4, 1e-4])
    wo = jnp.stack([direction(c, 0.2) for c in [1e-6, 1e-3, 0.5, 1.0]])
    u = jnp.array([[0, 0], [1 - 2 ** -24, 1 - 2 ** -24], [0.5, 0.25], [1e-7, 0.5]], jnp.float32)
    wo, u = jnp.repeat(wo, len(u), 0), jnp.tile(u, (len(wo), 1))

    def run(alpha, wo, u):
        h = B.ggx_sample_vndf(wo, alpha, u)
        wi = B.ggx_reflection_sample(wo, alpha, u)
        vals = jnp.stack([B.ggx_D(h, alpha), B.ggx_visibility(wo, wi, alpha), B.ggx_reflection_pdf(wo, wi, alpha),
                          B.ggx_vndf_pdf(wo, h, alpha), B.smith_G1(wo, alpha)])
        return jnp.sum(jnp.log1p(vals)), jnp.concatenate([vals, h, wi])

    g, out = jax.jit(jax.vmap(jax.grad(run, has_aux=True), in_axes=(None, 0, 0)))(a, wo, u)
    assert jnp.all(jnp.isfinite(out)) and jnp.all(jnp.isfinite(g))
    # D peaks at 1/(π α²) ≈ 3.2e7 at the normal.
    assert np.allclose(out[-1, 0], 1 / (math.pi * 1e-8), rtol=1e-4)  # D at h = n (wo = n, u₀ → 0)


def test_smooth_lobes():
    wo, wi = direction(0.7, 0.1), direction(0.7, 0.1 + math.pi)  # the mirror direction
    cond = mk(CONDUCTOR, alpha=(5e-4, 2e-4), **GOLD)
    assert jnp.all(f_b(cond, wo, wi) == 0) and pdf_b(cond, wo, wi) == 0
    wi_s, p, fv = sample_b(cond, wo, jnp.float32([0.3, 0.3, 0.3]))
    assert p == 0 and jnp.all(fv == 0) and jnp.allclose(wi_s, wi, atol=1e-6)
    coat = mk(COATED_DIFFUSE, alpha=(0.0, 0.0))  # the diffuse term only (vs float64: models test)
    assert jnp.all(f_b(coat, wo, wi) == f_b(coat, wo, direction(0.7, 1.0)))  # no highlight at the mirror
    assert jnp.allclose(pdf_b(coat, wo, direction(0.2)), 0.2 / math.pi)  # p_spec = 0: cosine sampling


def test_dielectric_and_unknown_kinds_are_black():
    wo, wi = random_upper(12, NB), random_upper(13, NB)
    u = uniforms(14, (NB, 3))
    for kind in [DIELECTRIC, 7, -1]:
        p = mk(kind)
        assert jnp.all(f_b(p, wo, wi) == 0) and jnp.all(pdf_b(p, wo, wi) == 0)
        _, ps, fs = sample_b(p, wo, u)
        assert jnp.all(ps == 0) and jnp.all(fs == 0)


def test_hemispheres_and_two_sidedness():
    p = mk(COATED_DIFFUSE, alpha=(0.3, 0.3))
    wo, wi = direction(0.6, 0.2), direction(0.8, 2.0)
    flip = jnp.array([1.0, 1.0, -1.0])
    assert jnp.all(f_b(p, wo, wi * flip) == 0) and pdf_b(p, wo, wi * flip) == 0
    assert jnp.allclose(f_b(p, wo * flip, wi * flip), f_b(p, wo, wi))
    assert jnp.allclose(pdf_b(p, wo * flip, wi * flip), pdf_b(p, wo, wi))


# ------------------------------------------------------------------------------ table, float64

def _table():
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Materials(kind=jnp.array([DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC], jnp.int32),
                     reflectance=f32([[0.5, 0.5, 0.5], [0, 0, 0], [0.2, 0.3, 0.4], [1, 1, 1]]),
                     texture=jnp.array([-1, -1, 0, -1], jnp.int32),
                     alpha=f32([[0, 0], [0.1, 0.2], [0.05, 0.05], [0, 0]]),
                     eta=f32([[1.5] * 3, GOLD["eta"], [1.5] * 3, [1.33] * 3]),
                     k=f32([[0] * 3, GOLD["k"], [0] * 3, [0] * 3]), names=("d", "c", "cd", "g"))


def test_params_from_table_and_batched_mixed_kinds():
    mats = _table()
    p = B.params_from_table(mats, jnp.int32(1))
    assert int(p.kind) == CONDUCTOR and jnp.allclose(p.alpha, jnp.float32([0.1, 0.2]))
    assert jnp.allclose(p.eta, jnp.float32(GOLD["eta"])) and jnp.allclose(p.k, jnp.float32(GOLD["k"]))
    q = B.params_from_table(mats, jnp.int32(2), reflectance_override=jnp.float32([0.9, 0.1, 0.0]))
    assert jnp.allclose(q.reflectance, jnp.float32([0.9, 0.1, 0.0])) and int(q.kind) == COATED_DIFFUSE
    ids = jnp.arange(NB, dtype=jnp.int32) % 4
    wo, wi = random_upper(15, NB), random_upper(16, NB)

    @jax.jit
    def batched(ids, wo, wi):
        return jax.vmap(lambda i, a, b: B.f(B.params_from_table(mats, i), a, b))(ids, wo, wi)

    got = batched(ids, wo, wi)
    for m in range(4):
        want = f_b(B.params_from_table(mats, jnp.int32(m)), wo, wi)
        assert jnp.allclose(got[ids == m], want[ids == m], rtol=1e-6)


def test_dispatch_on_the_kinds_present_only():
    """A table that lists its kinds (`Materials.kinds`, as the scene builder sets it) compiles
    branches for those alone: one kind means no switch at all, and every value (f, pdf, sample)
    equals the all-kinds dispatch's for mixed batches of the kinds listed. Within a few float32
    ulps (rtol 1e-6), not bit for bit: the two programs differ, so XLA may fuse and round the same
    arithmetic differently (seen: 2.4e-7 relative)."""
    import dataclasses

    mats = _table()
    wo, wi = random_upper(17, NB), random_upper(18, NB)
    u = jax.random.uniform(jax.random.key(19), (NB, 3))

    def run(table, ids):
        def one(i, a, b, uu):
            p = B.params_from_table(table, i)
            return (B.f(p, a, b), B.pdf(p, a, b)) + B.sample(p, a, uu)
        return jax.jit(jax.vmap(one))(ids, wo, wi, u)

    for kinds, rows in [((DIFFUSE,), [0]), ((CONDUCTOR, COATED_DIFFUSE), [1, 2]),
                        ((DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC), [0, 1, 2, 3])]:
        ids = jnp.asarray(np.asarray(rows)[np.arange(NB) % len(rows)], jnp.int32)
        got = run(dataclasses.replace(mats, kinds=kinds), ids)
        want = run(mats, ids)
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-30)
    one_kind = dataclasses.replace(mats, kinds=(DIFFUSE,))
    jaxpr = jax.make_jaxpr(lambda a, b: B.f(B.params_from_table(one_kind, jnp.int32(0)), a, b))(wo[0], wi[0])
    assert "cond" not in str(jaxpr), "a one-kind table still switches"
    assert "cond" in str(jax.make_jaxpr(lambda a, b: B.f(B.params_from_table(mats, jnp.int32(0)), a, b))(wo[0], wi[0]))


def test_built_scenes_list_their_material_kinds():
    assert jaxmcv.load_scene("cornell-box", resolution=(4, 4)).materials.kinds == (DIFFUSE,)


_X64_SCRIPT = r"""
import json, sys, jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxmcv
from jaxmcv import bsdf as B
c = {k: jnp.asarray(v) for k, v in json.loads(sys.argv[1]).items()}
p = B.BSDFParams(kind=c["kind"].astype(jnp.int32), reflectance=c["R"], alpha=c["alpha"], eta=c["eta"], k=c["k"])
run = jax.jit(jax.vmap(lambda p, wo, wi, u: (B.f(p, wo, wi), B.pdf(p, wo, wi)) + B.sample(p, wo, u)))
out = run(p, c["wo"], c["wi"], c["u"])
assert all(x.dtype == jnp.float64 for x in out), [x.dtype for x in out]
print(json.dumps([x.tolist() for x in out]))
"""


_X64_PROC = None
_X64_PARAMS = [(DIFFUSE, {}), (CONDUCTOR, dict(alpha=(0.1, 0.3), **GOLD)), (COATED_DIFFUSE, dict(alpha=(0.2, 0.2))),
               (COATED_DIFFUSE, dict(alpha=(0.0, 0.0))), (CONDUCTOR, dict(alpha=(0.005, 0.005), **GOLD))]
_X64_DIRS = [(0.9, 0.7, (0.3, 0.2, 0.7)), (0.2, 0.95, (0.9, 0.5, 0.1)), (0.999, 0.999, (0.1, 0.01, 0.3))]


def _x64_cases():
    rows = []
    for kind, kw in _X64_PARAMS:
        p = mk(kind, **kw)
        for co, ci, u in _X64_DIRS:
            rows.append(dict(kind=kind, R=p.reflectance.tolist(), alpha=p.alpha.tolist(), eta=p.eta.tolist(),
                             k=p.k.tolist(), wo=direction(co, 0.3).tolist(), wi=direction(ci, 3.0).tolist(), u=u))
    return {key: [r[key] for r in rows] for key in rows[0]}


def test_float64_agrees_with_float32():
    """The kernels keep float64 end to end under jax_enable_x64 (a subprocess: the flag is global)
    and agree with float32 to 1e-4 relative (1e-3 for sample's pdf and f, whose wi differs in the
    last float32 bits)."""
    out, err = _X64_PROC.communicate(timeout=120)
    assert _X64_PROC.returncode == 0, err[-3000:]
    fv, pv, ws, ps, fs = (np.array(x) for x in json.loads(out))
    c = _x64_cases()
    nd = len(_X64_DIRS)
    for i, (kind, kw) in enumerate(_X64_PARAMS):
        p = mk(kind, **kw)
        rows = slice(i * nd, (i + 1) * nd)
        wo, wi, u = (jnp.float32(c[key][rows]) for key in ("wo", "wi", "u"))
        assert np.allclose(f_b(p, wo, wi), fv[rows], rtol=1e-4, atol=1e-7)
        assert np.allclose(pdf_b(p, wo, wi), pv[rows], rtol=1e-4, atol=1e-7)
        ws32, ps32, fs32 = sample_b(p, wo, u)
        assert np.allclose(ws32, ws[rows], atol=1e-5)
        assert np.allclose(ps32, ps[rows], rtol=1e-3, atol=1e-7)
        assert np.allclose(fs32, fs[rows], rtol=1e-3, atol=1e-7)


# ------------------------------------------------------------------------- diffuse transmission

def mk_dt(R=(0.3, 0.2, 0.1), T=(0.5, 0.4, 0.6)):
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    base = mk(DIFFUSE_TRANSMISSION, R=R)
    return B.BSDFParams(kind=base.kind, reflectance=base.reflectance, alpha=base.alpha, eta=base.eta, k=base.k,
                        transmittance=f32(T))


FLIP = jnp.array([1.0, 1.0, -1.0], jnp.float32)


def test_diffuse_transmission_values_reciprocity_and_sides():
    p = mk_dt()
    R, T = np.array([0.3, 0.2, 0.1]), np.array([0.5, 0.4, 0.6])
    wo, wi = random_upper(30, NB), random_upper(31, NB)
    # rtol: float32 rounding of R / π (1e-6) and of the pdf's p_R · cos θ / π (a few ulps, 1e-5)
    assert np.allclose(f_b(p, wo, wi), R / math.pi, rtol=1e-6)
    assert np.allclose(f_b(p, wo, wi * FLIP), T / math.pi, rtol=1e-6)
    assert np.allclose(f_b(p, wo * FLIP, wi), T / math.pi, rtol=1e-6)  # lit from below: the same
    assert np.allclose(f_b(p, wo * FLIP, wi * FLIP), R / math.pi, rtol=1e-6)
    for a, b in ((wo, wi), (wo, wi * FLIP)):  # reciprocity on both sides
        assert jnp.array_equal(f_b(p, a, b), f_b(p, b, a))
    # p_R = max R / (max R + max T) = 0.3 / 0.9 (pbrt-v4's lobe choice)
    assert np.allclose(pdf_b(p, wo, wi), (1 / 3) * wi[:, 2] / math.pi, rtol=1e-5)
    assert np.allclose(pdf_b(p, wo, wi * FLIP), (2 / 3) * wi[:, 2] / math.pi, rtol=1e-5)
    black = mk_dt(R=(0, 0, 0), T=(0, 0, 0))
    _, ps, fs = sample_b(black, wo, uniforms(32, (NB, 3)))
    assert jnp.all(ps == 0) and jnp.all(fs == 0) and jnp.all(pdf_b(black, wo, wi) == 0)
    # Without a transmittance the kind has no branch and is black, like any unknown kind.
    assert jnp.all(f_b(mk(DIFFUSE_TRANSMISSION), wo, wi * FLIP) == 0)


def test_diffuse_transmission_sampling_chi2_and_albedo(grid):
    """Both hemispheres binned (the lower one mirrored into the upper grid); the pdf integrates to
    1 over the sphere, the samples match it by chi-square, and the albedo ∫ f |cos| dω = R + T."""
    wi_grid, dw = grid
    p = mk_dt()
    for i, c in enumerate([1.0, 0.4, -0.7]):  # wo above, grazing-ish, and below the surface
        wo = direction(abs(c), phi=0.3) * (FLIP if c < 0 else 1.0)
        up = _quadrature(p, wo, wi_grid, dw)
        down = _quadrature(p, wo, wi_grid * FLIP, dw)
        assert abs(float(up[0]) + float(down[0]) - 1) < 2e-3
        u = uniforms(40 + i, (NSAMP, 3))
        wi, pdf, fv = (np.concatenate(x) for x in zip(*[
            _sample_b(p, jnp.broadcast_to(wo, (NB, 3)), u[j * NB:(j + 1) * NB]) for j in range(NSAMP // NB)]))
        assert np.all(pdf > 0)
        theta = np.arccos(np.clip(np.abs(wi[:, 2].astype(np.float64)), 0, 1))
        phi = np.mod(np.arctan2(wi[:, 1], wi[:, 0]), 2 * np.pi)
        b = np.clip((theta / (np.pi / 2) * BT).astype(int), 0, BT - 1) * BP + \
            np.clip((phi / (2 * np.pi) * BP).astype(int), 0, BP - 1)
        lower = wi[:, 2] < 0
        counts = np.concatenate([np.bincount(b[~lower], minlength=BT * BP), np.bincount(b[lower], minlength=BT * BP)])
        mass = np.concatenate([np.asarray(up[1]), np.asarray(down[1])])
        pv, chi2, dof = chi2_pvalue(counts, mass / mass.sum() * NSAMP)
        assert pv > 1e-3, (c, pv, chi2, dof)
        # Albedo by the samples: R / p_R or T / (1 − p_R) per sample; mean R + T within 4 s.e.
        # (float64 sums: NumPy adds a float32 column sequentially, 1e-3 off over 1e5 samples.) The
        # green channel has R / p_R = T / (1 − p_R) = 0.6 exactly, so its s.e. is float rounding:
        # 1e-6 absolute covers that.
        x = (fv * np.abs(wi[:, 2:3]) / pdf[:, None]).astype(np.float64)
        se = x.std(0) / math.sqrt(len(x))
        assert np.all(np.abs(x.mean(0) - np.array([0.8, 0.6, 0.7])) < 4 * se + 1e-6), (x.mean(0), se)
