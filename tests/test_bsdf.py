"""Tests of jaxmcv.bsdf: frames, Fresnel, GGX, the three reflection models and the dispatcher.

Oracles: closed-form Fresnel at normal incidence, NumPy float64 reference implementations (complex
arithmetic for the Fresnel terms, the tan/φ form of D and Λ), quadrature over the hemisphere, and a
chi-square test of `sample`'s histogram against `pdf`. Every random draw has a fixed key; every
statistical tolerance is stated in standard errors. The jitted kernels take the BSDF parameters as
arguments, so each is compiled once and reused for every material.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmcv import bsdf as B
from jaxmcv.scene._model import COATED_DIFFUSE, CONDUCTOR, DIELECTRIC, DIFFUSE, Materials


def mk(kind, R=(0.8, 0.6, 0.4), alpha=(0.2, 0.2), eta=(1.5, 1.5, 1.5), k=(0.0, 0.0, 0.0)):
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return B.BSDFParams(kind=jnp.int32(kind), reflectance=f32(R), alpha=f32(alpha), eta=f32(eta), k=f32(k))


def direction(cos_theta, phi=0.0):
    s = math.sqrt(max(0.0, 1.0 - cos_theta * cos_theta))
    return jnp.array([s * math.cos(phi), s * math.sin(phi), cos_theta], jnp.float32)


GOLD = dict(eta=(0.143, 0.374, 1.442), k=(3.983, 2.385, 1.603))
WHITE_METAL = dict(eta=(1.0, 1.0, 1.0), k=(1e3, 1e3, 1e3))  # F ≈ 1 at every angle

# Batched kernels: params shared, directions / uniforms batched. Compiled once per batch size.
f_b = jax.jit(jax.vmap(B.f, in_axes=(None, 0, 0)))
pdf_b = jax.jit(jax.vmap(B.pdf, in_axes=(None, 0, 0)))
sample_b = jax.jit(jax.vmap(B.sample, in_axes=(None, 0, 0)))
f1, pdf1, sample1 = jax.jit(B.f), jax.jit(B.pdf), jax.jit(B.sample)


# ----------------------------------------------------------------------------------------- frames

def test_frame_orthonormal_and_roundtrip():
    n = jax.random.normal(jax.random.PRNGKey(0), (2000, 3))
    special = jnp.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-0.0, -0.0, -1], [-0.0, 0, 1],
                         [1e-4, 0, -1], [0, 1e-4, -1], [-1e-7, 1e-7, -1], [0.6, 0, 0.8]], jnp.float32)
    n = jnp.concatenate([n, special]).astype(jnp.float32)
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    v = jax.random.normal(jax.random.PRNGKey(1), n.shape)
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
    Fc = B.fresnel_conductor(jnp.float32(1.0), eta, k)
    assert jnp.allclose(Fc, ((eta - 1) ** 2 + k ** 2) / ((eta + 1) ** 2 + k ** 2), rtol=1e-5)
    for e in [1.1, 1.33, 1.5, 2.4]:
        assert abs(float(B.fresnel_dielectric(jnp.float32(1.0), jnp.float32(e))) - ((e - 1) / (e + 1)) ** 2) < 1e-6
        assert abs(float(B.fresnel_dielectric(jnp.float32(0.0), jnp.float32(e))) - 1.0) < 1e-6
        assert float(B.fresnel_dielectric(jnp.float32(1e-6), jnp.float32(e))) > 1 - 1e-4
    assert jnp.allclose(B.fresnel_conductor(jnp.float32(0.0), eta, k), 1.0, atol=1e-6)
    assert jnp.all(B.fresnel_conductor(jnp.float32(1e-6), eta, k) > 1 - 1e-4)


def test_fresnel_matches_float64_complex_reference():
    c = np.concatenate([np.linspace(0, 1, 401), [1e-6, 1e-3, 0.999999]]).astype(np.float32)
    for eta, k in [(GOLD["eta"], GOLD["k"]), ((0.2, 1.5, 2.5), (3.9, 0.0, 10.0)), ((1.0, 1.0, 1.0), (1e3, 1e3, 1e3))]:
        ours = jax.vmap(lambda ci: B.fresnel_conductor(ci, jnp.float32(eta), jnp.float32(k)))(c)
        ref = np.stack([np_fresnel_complex(c, e + 1j * kk) for e, kk in zip(eta, k)], -1)
        assert np.max(np.abs(np.asarray(ours, np.float64) - ref)) < 2e-5
    for e in [1.01, 1.33, 1.5, 2.4]:
        # From outside, and from inside (cos < 0: η → 1/η, total internal reflection past critical).
        out = jax.vmap(lambda ci: B.fresnel_dielectric(ci, jnp.float32(e)))(c)
        inside = jax.vmap(lambda ci: B.fresnel_dielectric(-ci, jnp.float32(e)))(c)
        assert np.max(np.abs(np.asarray(out, np.float64) - np_fresnel_complex(c, e))) < 2e-5
        assert np.max(np.abs(np.asarray(inside, np.float64) - np_fresnel_complex(c, 1 / e))) < 2e-5
        # k = 0 conductor = dielectric for η ≥ 1.
        cond = jax.vmap(lambda ci: B.fresnel_conductor(ci, jnp.full(3, e, jnp.float32), jnp.zeros(3)))(c)
        assert np.max(np.abs(np.asarray(cond[:, 0] - out))) < 2e-5


def test_fresnel_hemispherical_averages():
    mu = (np.arange(200000) + 0.5) / 200000
    for e in [1.1, 1.33, 1.5, 2.0]:
        ext = float(np.sum(2 * mu * np_fresnel_complex(mu, e)) / mu.size)
        internal = float(np.sum(2 * mu * np_fresnel_complex(mu, 1 / e)) / mu.size)
        assert abs(float(B.fresnel_hemispherical(jnp.float32(e))) - ext) < 1e-5
        # The reciprocity relation the coated model relies on, against direct integration.
        assert abs(float(B.fresnel_hemispherical_internal(jnp.float32(e))) - internal) < 2e-4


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


def random_upper(key, n):
    w = jax.random.normal(key, (n, 3))
    w = w.at[:, 2].set(jnp.abs(w[:, 2]) + 1e-3)
    return w / jnp.linalg.norm(w, axis=-1, keepdims=True)


@pytest.mark.parametrize("alpha", [(1e-3, 1e-3), (0.05, 0.05), (0.1, 0.4), (1.0, 1.0), (0.7, 0.02)])
def test_ggx_matches_float64_reference(alpha):
    ax, ay = alpha
    a = jnp.float32(alpha)
    h = random_upper(jax.random.PRNGKey(2), 4000)
    wo, wi = random_upper(jax.random.PRNGKey(3), 4000), random_upper(jax.random.PRNGKey(4), 4000)
    h64, wo64, wi64 = (np.asarray(x, np.float64) for x in (h, wo, wi))
    D = jax.vmap(B.ggx_D, in_axes=(0, None))(h, a)
    D_ref = np_D(h64, ax, ay)
    keep = D_ref > 1e-30
    assert np.max(np.abs(np.asarray(D)[keep] / D_ref[keep] - 1)) < 5e-5
    G2 = jax.vmap(B.smith_G2, in_axes=(0, 0, None))(wo, wi, a)
    G2_ref = 1 / (1 + np_Lambda(wo64, ax, ay) + np_Lambda(wi64, ax, ay))
    assert np.max(np.abs(np.asarray(G2) - G2_ref)) < 2e-5
    G1 = jax.vmap(B.smith_G1, in_axes=(0, None))(wo, a)
    assert np.max(np.abs(np.asarray(G1) - 1 / (1 + np_Lambda(wo64, ax, ay)))) < 2e-5
    V = jax.vmap(B.ggx_visibility, in_axes=(0, 0, None))(wo, wi, a)
    V_ref = G2_ref / (4 * wo64[:, 2] * wi64[:, 2])
    assert np.max(np.abs(np.asarray(V) / V_ref - 1)) < 5e-5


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


NSAMP = 1 << 17


@jax.jit
def _histogram(params, wo, key):
    u = jax.random.uniform(key, (NSAMP, 3), jnp.float32)
    wi, p, _ = jax.vmap(B.sample, in_axes=(None, None, 0))(params, wo, u)
    ok = p > 0
    theta = jnp.arccos(jnp.clip(wi[:, 2], -1, 1))
    phi = jnp.mod(jnp.arctan2(wi[:, 1], wi[:, 0]), 2 * jnp.pi)
    it = jnp.clip((theta / (jnp.pi / 2) * BT).astype(jnp.int32), 0, BT - 1)
    ip = jnp.clip((phi / (2 * jnp.pi) * BP).astype(jnp.int32), 0, BP - 1)
    counts = jnp.bincount(jnp.where(ok, it * BP + ip, BT * BP), length=BT * BP + 1)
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
        counts, n_fail = _histogram(params, wo, jax.random.PRNGKey(10 + i))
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
    n = 4096
    u = jax.random.uniform(jax.random.PRNGKey(5), (n, 3))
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


@pytest.mark.parametrize("alpha", [(0.05, 0.05), (0.3, 0.1), (1.0, 1.0)])
def test_vndf_jacobian(alpha):
    """pdf(wi) = D_wo(h) / (4 wo·h) at the sampled h: the reflection Jacobian in ggx_reflection_pdf."""
    a = jnp.float32(alpha)
    n = 4096
    u = jax.random.uniform(jax.random.PRNGKey(6), (n, 2))
    wo = random_upper(jax.random.PRNGKey(7), n)
    h = jax.vmap(B.ggx_sample_vndf, in_axes=(0, None, 0))(wo, a, u)
    wi = 2 * jnp.sum(wo * h, -1, keepdims=True) * h - wo
    ok = (wi[:, 2] > 1e-2) & (wo[:, 2] > 1e-2)
    lhs = jax.vmap(B.ggx_vndf_pdf, in_axes=(0, 0, None))(wo, h, a) / (4 * jnp.sum(wo * h, -1))
    rhs = jax.vmap(B.ggx_reflection_pdf, in_axes=(0, 0, None))(wo, wi, a)
    assert jnp.allclose(jnp.where(ok, lhs, 1), jnp.where(ok, rhs, 1), rtol=2e-3)


# -------------------------------------------------------------------------- reciprocity, energy

@pytest.mark.parametrize("params", [mk(DIFFUSE), mk(CONDUCTOR, alpha=(0.1, 0.4), **GOLD),
                                    mk(COATED_DIFFUSE, alpha=(0.3, 0.05)), mk(COATED_DIFFUSE, alpha=(0, 0))],
                         ids=["diffuse", "conductor", "coated", "coated smooth"])
def test_reciprocity(params):
    wo, wi = random_upper(jax.random.PRNGKey(8), 4096), random_upper(jax.random.PRNGKey(9), 4096)
    a, b = f_b(params, wo, wi), f_b(params, wi, wo)
    assert jnp.all(a > 0)
    assert jnp.allclose(a, b, rtol=1e-5, atol=0)


def _albedo(params, wo, n=1 << 16, seed=11):
    """∫ f cosθi dωi by importance sampling with `sample` (mean, standard error per channel)."""
    u = jax.random.uniform(jax.random.PRNGKey(seed), (n, 3))
    wi, p, fv = sample_b(params, jnp.broadcast_to(wo, (n, 3)), u)
    x = np.asarray(jnp.where(p[:, None] > 0, fv * jnp.abs(wi[:, 2:3]) / jnp.where(p > 0, p, 1)[:, None], 0), np.float64)
    return x.mean(0), x.std(0) / math.sqrt(n)


def test_energy_conservation():
    R = (0.9, 0.5, 0.1)
    for c in [1.0, 0.5, 0.05, 1e-3]:
        wo = direction(c, 0.7)
        m, _ = _albedo(mk(DIFFUSE, R=R), wo)  # white-furnace-like: exactly R per sample
        assert np.allclose(m, R, rtol=1e-5)
        for alpha in [(0.05, 0.05), (0.2, 0.2), (0.1, 0.5), (1.0, 1.0)]:
            for params in [mk(CONDUCTOR, alpha=alpha, **WHITE_METAL), mk(CONDUCTOR, alpha=alpha, **GOLD),
                           mk(COATED_DIFFUSE, R=(1, 1, 1), alpha=alpha, eta=(1.5,) * 3),
                           mk(COATED_DIFFUSE, R=(1, 1, 1), alpha=alpha, eta=(2.4,) * 3)]:
                m, se = _albedo(params, wo)
                assert np.all(m <= 1 + 4 * se + 1e-6), (params, c, m, se)
        # Smooth coat, white base: the albedo is exactly 1 − F(cosθo) (the internal series is closed).
        m, se = _albedo(mk(COATED_DIFFUSE, R=(1, 1, 1), alpha=(0, 0)), wo)
        expect = 1 - float(B.fresnel_dielectric(jnp.float32(c), jnp.float32(1.5)))
        assert np.all(np.abs(m - expect) < 4 * se + 1e-5), (c, m, expect, se)


# -------------------------------------------------------------------------------------- extremes

def _extreme_inputs():
    kinds = [DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC]
    alphas = [(0, 0), (1e-4, 1e-4), (1e-3, 1e-3), (5e-3, 5e-3), (1, 1), (1e-4, 1)]
    cos_o = [1e-6, 0.5, 1.0, 0.0, -0.5, -1e-6]
    rows = []
    for kd in kinds:
        for a in alphas:
            for co in cos_o:
                wo = direction(co, 0.4)
                for wi in [jnp.array([0.0, 0, 1]), wo * jnp.array([-1, -1, 1.0]), jnp.array([0.6, 0, -0.8]),
                           jnp.array([1.0, 0, 0]), direction(1e-6, 2.0)]:
                    for u in [jnp.zeros(3), jnp.full(3, 1 - 2 ** -24), jnp.array([0.5, 0, 1 - 2 ** -24])]:
                        rows.append((kd, a, wo, wi, u))
    kd, a, wo, wi, u = zip(*rows)
    f32 = lambda x: jnp.asarray(np.array(x), jnp.float32)  # noqa: E731
    return jnp.asarray(kd, jnp.int32), f32(a), jnp.stack(wo), f32(wi), jnp.stack(u)


def test_extremes_finite_values_and_gradients():
    kind, alpha, wo, wi, u = _extreme_inputs()

    def loss(R, alpha, kind, wo, wi, u):
        p = B.BSDFParams(kind=kind, reflectance=R, alpha=alpha, eta=jnp.array([1.5, 0.4, 0.2]),
                         k=jnp.array([0.0, 2.4, 3.9]))
        wi_s, pdf_s, f_s = B.sample(p, wo, u)
        out = jnp.concatenate([B.f(p, wo, wi), B.pdf(p, wo, wi)[None], wi_s, pdf_s[None], f_s])
        return jnp.sum(jnp.log1p(jnp.abs(out))), out  # log keeps the sum from overflowing

    g = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1), has_aux=True), in_axes=(None, 0, 0, 0, 0, 0)))
    (gR, ga), out = g(jnp.array([0.5, 0.7, 1.0]), alpha, kind, wo, wi, u)
    assert jnp.all(jnp.isfinite(out))
    assert jnp.all(jnp.isfinite(gR)) and jnp.all(jnp.isfinite(ga))
    assert jnp.all(out[:, :4] >= 0)
    assert jnp.all(out[:, 7] >= 0)


def test_raw_microfacet_finite_at_alpha_1e4():
    """Below ALPHA_SMOOTH the materials use a delta lobe, but the GGX pieces themselves stay finite."""
    a = jnp.float32([1e-4, 1e-4])
    wo = jnp.stack([direction(c, 0.2) for c in [1e-6, 1e-3, 0.5, 1.0]])
    u = jnp.array([[0, 0], [1 - 2 ** -24, 1 - 2 ** -24], [0.5, 0.25], [1e-7, 0.5]], jnp.float32)

    def run(alpha, wo, u):
        h = B.ggx_sample_vndf(wo, alpha, u)
        wi = B.ggx_reflection_sample(wo, alpha, u)
        vals = jnp.stack([B.ggx_D(h, alpha), B.ggx_visibility(wo, wi, alpha), B.ggx_reflection_pdf(wo, wi, alpha),
                          B.ggx_vndf_pdf(wo, h, alpha), B.smith_G1(wo, alpha)])
        return jnp.sum(jnp.log1p(vals)), jnp.concatenate([vals, h, wi])

    g, out = jax.jit(jax.vmap(jax.vmap(jax.grad(run, has_aux=True), in_axes=(None, None, 0)),
                              in_axes=(None, 0, None)))(a, wo, u)
    assert jnp.all(jnp.isfinite(out)) and jnp.all(jnp.isfinite(g))
    # D peaks at 1/(π α²) ≈ 3.2e7 at the normal.
    assert jnp.allclose(B.ggx_D(jnp.float32([0, 0, 1]), a), 1 / (math.pi * 1e-8), rtol=1e-5)


def test_smooth_lobes():
    wo, wi = direction(0.7, 0.1), direction(0.7, 0.1 + math.pi)  # the mirror direction
    cond = mk(CONDUCTOR, alpha=(5e-4, 2e-4), **GOLD)
    assert jnp.all(f1(cond, wo, wi) == 0) and pdf1(cond, wo, wi) == 0
    wi_s, p, fv = sample1(cond, wo, jnp.float32([0.3, 0.3, 0.3]))
    assert p == 0 and jnp.all(fv == 0) and jnp.allclose(wi_s, wi, atol=1e-6)
    coat = mk(COATED_DIFFUSE, alpha=(0.0, 0.0))
    assert B.coated_spec_weight(coat.reflectance, coat.alpha, coat.eta[0], wo) == 0
    diffuse_part = B.coated_f(coat.reflectance, coat.alpha, coat.eta[0], wo, direction(0.2))
    assert jnp.allclose(f1(coat, wo, direction(0.2)), diffuse_part)
    assert jnp.allclose(pdf1(coat, wo, direction(0.2)), 0.2 / math.pi)


def test_dielectric_and_unknown_kinds_are_black():
    wo, wi = random_upper(jax.random.PRNGKey(12), 512), random_upper(jax.random.PRNGKey(13), 512)
    u = jax.random.uniform(jax.random.PRNGKey(14), (512, 3))
    for kind in [DIELECTRIC, 7, -1]:
        p = mk(kind)
        assert jnp.all(f_b(p, wo, wi) == 0) and jnp.all(pdf_b(p, wo, wi) == 0)
        _, ps, fs = sample_b(p, wo, u)
        assert jnp.all(ps == 0) and jnp.all(fs == 0)


def test_hemispheres_and_two_sidedness():
    p = mk(COATED_DIFFUSE, alpha=(0.3, 0.3))
    wo, wi = direction(0.6, 0.2), direction(0.8, 2.0)
    flip = jnp.array([1.0, 1.0, -1.0])
    assert jnp.all(f1(p, wo, wi * flip) == 0) and pdf1(p, wo, wi * flip) == 0
    assert jnp.allclose(f1(p, wo * flip, wi * flip), f1(p, wo, wi))
    assert jnp.allclose(pdf1(p, wo * flip, wi * flip), pdf1(p, wo, wi))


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
    ids = jnp.arange(400, dtype=jnp.int32) % 4
    wo, wi = random_upper(jax.random.PRNGKey(15), 400), random_upper(jax.random.PRNGKey(16), 400)

    @jax.jit
    def batched(ids, wo, wi):
        return jax.vmap(lambda i, a, b: f1(B.params_from_table(mats, i), a, b))(ids, wo, wi)

    got = batched(ids, wo, wi)
    for m in range(4):
        want = f_b(B.params_from_table(mats, jnp.int32(m)), wo[ids == m], wi[ids == m])
        assert jnp.allclose(got[ids == m], want, rtol=1e-6)


_X64_SCRIPT = r"""
import json, sys, jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
from jaxmcv import bsdf as B
c = {k: jnp.asarray(v) for k, v in json.loads(sys.stdin.read()).items()}
p = B.BSDFParams(kind=c["kind"].astype(jnp.int32), reflectance=c["R"], alpha=c["alpha"], eta=c["eta"], k=c["k"])
fv = jax.jit(jax.vmap(B.f))(p, c["wo"], c["wi"])
pv = jax.jit(jax.vmap(B.pdf))(p, c["wo"], c["wi"])
ws, ps, fs = jax.jit(jax.vmap(B.sample))(p, c["wo"], c["u"])
out = [fv, pv, ws, ps, fs]
assert all(x.dtype == jnp.float64 for x in out), [x.dtype for x in out]
print(json.dumps([x.tolist() for x in out]))
"""


def test_float64_agrees_with_float32():
    """The kernels keep float64 end to end under jax_enable_x64 (run in a subprocess: the flag is
    global) and agree with float32 to ~1e-5 relative (1e-3 for sample's pdf and f, whose wi differs
    in the last float32 bits)."""
    rows = []
    for kind, kw in [(DIFFUSE, {}), (CONDUCTOR, dict(alpha=(0.1, 0.3), **GOLD)),
                     (COATED_DIFFUSE, dict(alpha=(0.2, 0.2))), (COATED_DIFFUSE, dict(alpha=(0.0, 0.0))),
                     (CONDUCTOR, dict(alpha=(0.005, 0.005), **GOLD))]:
        for co, ci, u in [(0.9, 0.7, (0.3, 0.2, 0.7)), (0.2, 0.95, (0.9, 0.5, 0.1)), (0.999, 0.999, (0.1, 0.01, 0.3))]:
            p = mk(kind, **kw)
            rows.append(dict(kind=kind, R=p.reflectance.tolist(), alpha=p.alpha.tolist(), eta=p.eta.tolist(),
                             k=p.k.tolist(), wo=direction(co, 0.3).tolist(), wi=direction(ci, 3.0).tolist(), u=u))
    cases = {key: [r[key] for r in rows] for key in rows[0]}
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", _X64_SCRIPT], input=json.dumps(cases), capture_output=True,
                         text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    fv, pv, ws, ps, fs = (np.array(x) for x in json.loads(res.stdout))
    c = {key: jnp.asarray(v, jnp.float32) for key, v in cases.items()}
    p = B.BSDFParams(kind=c["kind"].astype(jnp.int32), reflectance=c["R"], alpha=c["alpha"], eta=c["eta"], k=c["k"])
    assert np.allclose(jax.jit(jax.vmap(B.f))(p, c["wo"], c["wi"]), fv, rtol=1e-4, atol=1e-7)
    assert np.allclose(jax.jit(jax.vmap(B.pdf))(p, c["wo"], c["wi"]), pv, rtol=1e-4, atol=1e-7)
    ws32, ps32, fs32 = jax.jit(jax.vmap(B.sample))(p, c["wo"], c["u"])
    assert np.allclose(ws32, ws, atol=1e-5)
    assert np.allclose(ps32, ps, rtol=1e-3, atol=1e-7) and np.allclose(fs32, fs, rtol=1e-3, atol=1e-7)
