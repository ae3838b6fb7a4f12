"""Solid-angle sampling of emitters (`jaxmcv.lights._points.sample_from` / `pdf_from`): the
samples follow their pdf (chi-square), the pdf integrates to 1 over the emitter's solid angle,
`pdf_from(sample) ==` the sampler's own density, the points lie on the emitter, the means match
the analytic irradiance, a receiver touching an emitter panel has bounded sample weights, and
degenerate emitters give finite zero-or-small weights.

Fixed keys throughout. Tolerances, and why:
- chi-square: p-value > 1e-3 per case (8 cases, 64 bins of ~1500 samples each: a correct
  sampler fails one with probability < 1%); the expected counts integrate `pdf_from` over each
  bin by a 24×24 midpoint rule, whose error is far below the ±2.5% a bin's Poisson noise
  resolves (the rule's total, ∫ pdf dω, is checked to 5e-3 in the same test).
- `pdf_from(sample)` against the sampler's density: rtol 2e-3 for triangles (float32 round trip
  through the inversion of the spherical map; measured max 1e-4), 1e-6 for the cone (constant).
- points on the emitter: 1e-5 (float32 rounding of coordinates of order 1).
- normalisation: ∫ pdf dω by a 1024² midpoint rule in the area coordinates: |∫ − 1| < 5e-3
  (the rule's error, measured 1e-4–2e-3 for the nearest point, whose integrand peaks under x).
- means: 4 standard errors (a Gaussian beyond 4σ in any of the 8 cases: p < 5e-4).
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from jaxmcv import load_scene
from jaxmcv.colour import luminance
from jaxmcv.errors import SceneError
from jaxmcv.estimators._mc import MC
from jaxmcv.estimators._mcv import MCV
from jaxmcv.lights._points import pdf_from, sample_from
from jaxmcv.lights._spherical import MIN_SPHERICAL_AREA, spherical_triangle_area
from jaxmcv.model import SPHERE, TRIANGLE, Lights
from jaxmcv.sampling import DIM, pixel_samples, stream_seed
from jaxmcv.scene import RawCamera, RawMaterial, RawMesh, RawScene, build_scene, look_at
from test_light_tree import chi2_pvalue
from test_render_mc import polygon_irradiance

f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
TRI = np.array([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 1.0]])   # in the plane y = 1, area 1/2
CENTRE, RADIUS = np.array([0.0, 0.0, 0.0]), 0.5

sample_v = jax.jit(jax.vmap(sample_from, in_axes=(None, None, None, None, 0)))
pdf_v = jax.jit(jax.vmap(pdf_from, in_axes=(None, None, None, None, 0)))


def triangle_lights(P, sampling="solid_angle"):
    P = np.asarray(P, float)
    cr = np.cross(P[1] - P[0], P[2] - P[0])
    nrm = np.linalg.norm(cr)
    return Lights(kind=jnp.array([TRIANGLE], jnp.int32), p=f32(P[None]), radius=f32([0.0]), area=f32([0.5 * nrm]),
                  L=f32([[1.0, 1.0, 1.0]]), power=f32([1.0]), axis=f32((cr / (nrm if nrm > 0 else 1.0))[None]),
                  theta_o=f32([np.pi]), theta_e=f32([np.pi / 2]), two_sided=jnp.array([True]),
                  lo=f32(P.min(0)[None]), hi=f32(P.max(0)[None]), primitive=jnp.array([0]), kinds=(TRIANGLE,),
                  emitter_sampling=sampling)


def sphere_lights(c=CENTRE, r=RADIUS):
    p = np.zeros((1, 3, 3))
    p[0, 0], p[0, 1, 0] = c, 1.0
    return Lights(kind=jnp.array([SPHERE], jnp.int32), p=f32(p), radius=f32([r]), area=f32([4 * np.pi * r * r]),
                  L=f32([[1.0, 1.0, 1.0]]), power=f32([1.0]), axis=f32([[0, 0, 1]]), theta_o=f32([np.pi]),
                  theta_e=f32([np.pi / 2]), two_sided=jnp.array([False]), lo=f32([c - r]), hi=f32([c + r]),
                  primitive=jnp.array([0]), kinds=(SPHERE,))


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


# (name, x, n): near (0.1 above the interior, facing it), far but spherical (Ω ≈ 8e-4), very far
# (Ω < 3e-4: the area fallback), grazing (beside an edge, just above the plane, the normal tilted
# so the triangle lies near its horizon), and no normal (no cosine warp).
TRI_CASES = [
    ("near", [0.3, 0.9, 0.3], [0, 1, 0]),
    ("far", [0.3, 1 - 18.0, 0.3], unit([0.3, 1, 0.2])),
    ("very far", [0.3, 1 - 60.0, 0.3], [0, 1, 0]),
    ("grazing", [1.2, 0.97, 0.4], unit([-1, 0.05, 0])),
    ("no normal", [0.2, 0.7, 0.2], [0, 0, 0]),
]
# (name, x): near, far (sin²θmax < 6.9e-4, where pbrt-v4 switches to its series), grazing (a
# receiver whose horizon cuts the cone: the cone pdf ignores n), inside (area sampling)
SPH_CASES = [("near", [0.0, 0.0, 0.62]), ("far", [12.0, 15.0, -14.0]), ("grazing", [0.0, 1.5, 0.0])]

K = 8   # bins per axis


def _tri_area_coords(y):
    """(s, t) in [0, 1)² of points on TRI: the inverse of the square-root warp."""
    e1, e2 = TRI[1] - TRI[0], TRI[2] - TRI[0]
    d = np.asarray(y, float) - TRI[0]
    b1, b2 = d @ e1 / (e1 @ e1), d @ e2 / (e2 @ e2)   # TRI's edges are orthogonal
    su = np.clip(b1 + b2, 0, 1)
    return su * su, np.where(su > 0, b2 / np.where(su > 0, su, 1), 0.0)


def _tri_points(s, t):
    su = np.sqrt(s)
    b1, b2 = su * (1 - t), su * t
    return TRI[0] + b1[..., None] * (TRI[1] - TRI[0]) + b2[..., None] * (TRI[2] - TRI[0])


def _tri_bin_probs(lights, x, n, m):
    """∫ pdf_ω dω over each (s, t) bin of the area coordinates: pdf_ω(y) |cos θ_y| / d² dA, dA =
    area ds dt, by an m×m midpoint rule per bin."""
    g = (np.arange(K * m) + 0.5) / (K * m)
    s, t = np.meshgrid(g, g, indexing="ij")
    y = _tri_points(s.ravel(), t.ravel())
    v = y - x
    d2 = np.sum(v * v, -1)
    cos_y = np.abs(v[:, 1]) / np.sqrt(d2)
    p = np.asarray(pdf_v(lights, 0, f32(x), f32(n), f32(y)), float)
    dens = (p * cos_y / d2 * 0.5).reshape(K, m, K, m)
    return dens.mean(axis=(1, 3)) / K ** 2


@pytest.mark.parametrize("name,x,n", TRI_CASES, ids=[c[0] for c in TRI_CASES])
def test_triangle_samples_follow_the_pdf(name, x, n):
    lights = triangle_lights(TRI)
    x, n = np.asarray(x, float), np.asarray(n, float)
    N = 100_000
    u = jax.random.uniform(jax.random.key(11), (N, 2))
    y, ny, pdf, w = (np.asarray(a, float) for a in sample_v(lights, 0, f32(x), f32(n), u))
    # on the emitter: in its plane, inside it
    assert np.abs(y[:, 1] - 1).max() < 1e-5
    assert (y[:, 0] >= -1e-6).all() and (y[:, 2] >= -1e-6).all() and (y[:, 0] + y[:, 2] <= 1 + 1e-5).all()
    # the weight is 1/pdf computed in float32: a product within a few ulps (1e-5 ≈ 80 float32 ulps)
    assert (pdf > 0).all() and np.allclose(w * pdf, 1, rtol=1e-5)
    # pdf_from(sample) is the sampler's own density (float32 round trip through the inversion:
    # measured max relative difference 1e-4 near the vertices)
    back = np.asarray(pdf_v(lights, 0, f32(x), f32(n), f32(y)), float)
    np.testing.assert_allclose(back, pdf, rtol=2e-3)
    # chi-square on the area coordinates
    s, t = _tri_area_coords(y)
    obs, _, _ = np.histogram2d(s, t, bins=K, range=[[0, 1], [0, 1]])
    probs = _tri_bin_probs(lights, x, n, 24)
    assert abs(probs.sum() - 1) < 5e-3, probs.sum()
    p = chi2_pvalue(obs.ravel(), N * probs.ravel())
    assert p > 1e-3, f"{name}: chi-square p = {p:.2e}"


@pytest.mark.parametrize("name,x,n", TRI_CASES, ids=[c[0] for c in TRI_CASES])
def test_triangle_pdf_integrates_to_one(name, x, n):
    lights = triangle_lights(TRI)
    x = np.asarray(x, float)
    m = 1024
    g = (np.arange(m) + 0.5) / m
    s, t = np.meshgrid(g, g, indexing="ij")
    y = _tri_points(s.ravel(), t.ravel())
    v = y - x
    d2 = np.sum(v * v, -1)
    p = np.asarray(pdf_v(lights, 0, f32(x), f32(n), f32(y)), float)
    total = float(np.mean(p * np.abs(v[:, 1]) / np.sqrt(d2) / d2) * 0.5)
    assert abs(total - 1) < 5e-3, f"{name}: ∫ pdf dω = {total}"


def _sph_frame(x):
    a = unit(CENTRE - x)
    t = unit(np.cross(a, [0.3, 0.2, 0.9]))
    return a, t, np.cross(a, t)


@pytest.mark.parametrize("name,x", SPH_CASES, ids=[c[0] for c in SPH_CASES])
def test_sphere_samples_follow_the_pdf(name, x):
    lights = sphere_lights()
    x = np.asarray(x, float)
    n = unit(np.cross(CENTRE - x, [0, 0, 1]) + 1e-3) if name == "grazing" else unit(CENTRE - x)
    N = 100_000
    u = jax.random.uniform(jax.random.key(12), (N, 2))
    y, ny, pdf, w = (np.asarray(a, float) for a in sample_v(lights, 0, f32(x), f32(n), u))
    d = np.linalg.norm(x - CENTRE)
    # on the sphere, to float32 rounding of the point (1e-5 ≈ 80 ulps)
    np.testing.assert_allclose(np.linalg.norm(y - CENTRE, axis=1), RADIUS, rtol=1e-5)
    np.testing.assert_allclose(np.sum(ny * (y - CENTRE), -1) / RADIUS, 1.0, rtol=1e-4)   # outward normal
    back = np.asarray(pdf_v(lights, 0, f32(x), f32(n), f32(y)), float)
    np.testing.assert_allclose(back, pdf, rtol=1e-6)
    # bins over the visible cap: z = cos(angle at the centre from the axis towards x) ∈ [r/d, 1], φ
    a, t, b = _sph_frame(x)
    m_ = (y - CENTRE) / RADIUS
    z = m_ @ (-a)
    phi = np.arctan2(m_ @ b, m_ @ t) % (2 * np.pi)
    z0 = RADIUS / d
    assert z.min() > z0 - 1e-4      # only the part seen from x
    obs, _, _ = np.histogram2d(np.clip(z, z0, 1), phi, bins=K, range=[[z0, 1], [0, 2 * np.pi]])
    # expected: pdf_ω |cos θ_y| / d_y² dA over each bin, dA = r² dz dφ (midpoint rule)
    mq = 24
    gz = z0 + (1 - z0) * (np.arange(K * mq) + 0.5) / (K * mq)
    gp = 2 * np.pi * (np.arange(K * mq) + 0.5) / (K * mq)
    Z, P = np.meshgrid(gz, gp, indexing="ij")
    S = np.sqrt(1 - Z ** 2)
    M = (-a) * Z[..., None] + t * (S * np.cos(P))[..., None] + b * (S * np.sin(P))[..., None]
    Y = CENTRE + RADIUS * M
    V = Y - x
    d2 = np.sum(V * V, -1)
    cos_y = np.abs(np.sum(M * V, -1)) / np.sqrt(d2)
    pq = np.asarray(pdf_v(lights, 0, f32(x), f32(n), f32(Y.reshape(-1, 3))), float).reshape(Z.shape)
    dens = pq * cos_y / d2 * RADIUS ** 2 * (1 - z0) * 2 * np.pi
    probs = dens.reshape(K, mq, K, mq).mean(axis=(1, 3)) / K ** 2
    assert abs(probs.sum() - 1) < 5e-3, probs.sum()     # the pdf integrates to 1 over the cone
    p = chi2_pvalue(obs.ravel(), N * probs.ravel())
    assert p > 1e-3, f"sphere {name}: chi-square p = {p:.2e}"


@pytest.mark.parametrize("sampling", ["solid_angle", "area"])
def test_means_match_analytic_irradiance(sampling):
    """E(x) = ∫ |cos θ_x| dω, estimated by mean(|cos θ_x| / pdf_ω): Lambert's formula for the
    triangle, π sin²θmax for a sphere wholly above x's horizon; 4 standard errors."""
    N = 50_000
    u = jax.random.uniform(jax.random.key(13), (N, 2))
    cases = [(triangle_lights(TRI, sampling), x, n, polygon_irradiance(np.asarray(x, float), np.asarray(n, float), np.asarray(TRI, float)))
             for _, x, n in TRI_CASES if np.any(np.asarray(n) != 0)]
    lights = sphere_lights()
    if sampling == "area":
        import dataclasses
        lights = dataclasses.replace(lights, emitter_sampling="area")
    for x in ([0.0, 0.0, 0.8], [3.0, 2.0, -4.0]):
        x = np.asarray(x, float)
        cases.append((lights, x, unit(CENTRE - x), math.pi * RADIUS ** 2 / np.sum((x - CENTRE) ** 2)))
    for lights, x, n, truth in cases:
        y, _, _, w = (np.asarray(a, float) for a in sample_v(lights, 0, f32(x), f32(n), u))
        v = y - x
        cos_x = np.abs(v @ np.asarray(n, float)) / np.linalg.norm(v, axis=1)
        if lights.kind[0] == SPHERE:   # the sphere's far side is not seen (area sampling picks it)
            cos_x = np.where(np.sum((y - CENTRE) * v, -1) < 0, cos_x, 0.0)
        est = cos_x * w
        z = (est.mean() - truth) / (est.std(ddof=1) / math.sqrt(N))
        assert abs(z) < 4, f"{sampling} x={x}: {est.mean():.6g} vs {truth:.6g} ({z:.2f} SE)"


def test_solid_angle_thresholds():
    """The spherical map is used inside pbrt-v4's thresholds, area sampling outside: the far
    case's density is the spherical one (≈ bilinear / Ω), the very far case's the area one."""
    for name, x, n in TRI_CASES[1:3]:
        x = np.asarray(x, float)
        R = [unit(q - x) for q in TRI]
        omega = float(spherical_triangle_area(*(f32(r) for r in R)))
        u = jax.random.uniform(jax.random.key(14), (1000, 2))
        y, _, pdf, _ = (np.asarray(a, float) for a in sample_v(triangle_lights(TRI), 0, f32(x), f32(n), u))
        v = y - x
        d2 = np.sum(v * v, -1)
        pdf_area = d2 / (0.5 * np.abs(v[:, 1]) / np.sqrt(d2))
        if omega >= MIN_SPHERICAL_AREA:
            assert name == "far" and not np.allclose(pdf, pdf_area, rtol=1e-3)
        else:
            assert name == "very far"
            np.testing.assert_allclose(pdf, pdf_area, rtol=1e-3)


def test_degenerate_emitters_give_zero_or_small_weights():
    """Zero-area and sliver triangles, a shading point on the emitter or in its plane, an emitter
    seen edge-on, a point on (and at the centre of) a sphere, a zero-radius sphere: every sample
    and pdf finite, the weight (|cos θ_x| / pdf_ω, the factor of f Le) at most 4π (a whole sphere
    of directions: the centre of a sphere sampled by area) and ≤ 1e-3 where Ω is ~0."""
    u = jax.random.uniform(jax.random.key(15), (4096, 2))
    cases = [
        ("zero-area", triangle_lights([[0, 1, 0], [1, 1, 0], [2, 1, 0]]), [0.3, 0.5, 0.1], [0, 1, 0], True),
        ("sliver", triangle_lights([[0, 1, 0], [1, 1, 0], [2, 1, 1e-7]]), [0.3, 0.5, 0.1], [0, 1, 0], True),
        ("on the emitter", triangle_lights(TRI), [0.2, 1.0, 0.2], [0, 1, 0], True),
        ("in its plane", triangle_lights(TRI), [1.5, 1.0, 1.5], [0, 1, 0], True),
        ("edge-on", triangle_lights(TRI), [-40.0, 1.0, 0.3], [1, 0, 0], True),
        ("on a vertex", triangle_lights(TRI), [0.0, 1.0, 0.0], [0, 1, 0], True),
        ("sphere surface", sphere_lights(), [0.0, 0.0, RADIUS], [0, 0, 1], False),
        ("sphere centre", sphere_lights(), [0.0, 0.0, 0.0], [0, 0, 1], False),
        ("zero-radius sphere", sphere_lights(r=0.0), [0.0, 0.0, 1.0], [0, 0, -1], True),
    ]
    for name, lights, x, n, tiny in cases:
        x, n = np.asarray(x, float), np.asarray(n, float)
        y, ny, pdf, w = (np.asarray(a, float) for a in sample_v(lights, 0, f32(x), f32(n), u))
        back = np.asarray(pdf_v(lights, 0, f32(x), f32(n), f32(y)), float)
        for what, a in (("y", y), ("ny", ny), ("pdf", pdf), ("weight", w), ("pdf_from", back)):
            assert np.isfinite(a).all(), f"{name}: {what} not finite"
        assert (pdf >= 0).all() and (w >= 0).all() and (back >= 0).all(), name
        v = y - x
        dist = np.linalg.norm(v, axis=1)
        cos_x = np.abs(v @ n) / np.where(dist > 0, dist, 1)
        contrib = cos_x * w
        bound = 1e-3 if tiny else 4 * np.pi * (1 + 1e-5)
        assert contrib.max() <= bound, f"{name}: weight {contrib.max():.3g} > {bound:g}"


def test_emitter_sampling_option():
    assert load_scene("cornell-box:lights=4", resolution=(4, 4)).lights.emitter_sampling == "solid_angle"
    assert load_scene("cornell-box:lights=4,emitter_sampling=area",
                      resolution=(4, 4)).lights.emitter_sampling == "area"
    assert load_scene("cornell-box:lights=4", resolution=(4, 4),
                      emitter_sampling="area").lights.emitter_sampling == "area"
    with pytest.raises(SceneError, match="emitter_sampling"):
        load_scene("cornell-box:lights=4", resolution=(4, 4), emitter_sampling="cone")


# --- a receiver touching an emitter panel -------------------------------------------------------

RHO, L_PANEL = 0.5, 4.0


def touching_scene(sampling):
    """A diffuse floor y = 0 with a 1×1 one-sided emitter panel standing on it (its lower edge on
    the floor, facing +z), the camera looking down at the floor right in front of the panel."""
    floor = RawMesh(np.array([[-3, 0, -3], [3, 0, -3], [3, 0, 3], [-3, 0, 3]], float),
                    np.array([[0, 2, 1], [0, 3, 2]]), 0, source="floor")
    panel = RawMesh(np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.5, 1, 0], [-0.5, 1, 0]], float),
                    np.array([[0, 1, 2], [0, 2, 3]]), 1, emission=(L_PANEL,) * 3, source="panel")
    # straight down at the floor strip z ∈ [0.01, 0.45]: every pixel sees lit floor, none the panel
    cam = RawCamera(look_at((0, 0.6, 0.23), (0, 0, 0.23), (0, 0, -1)), 40.0, (8, 8))
    mats = [RawMaterial("diffuse", name="floor", reflectance=(RHO,) * 3),
            RawMaterial("diffuse", name="black", reflectance=(0, 0, 0))]
    return build_scene(RawScene([floor, panel], mats, cam, source="touching"), emitter_sampling=sampling)


@pytest.fixture(scope="module")
def touching_ratios():
    """max over samples / pixel mean, per estimator and sampling, over the pixels that see the
    floor: 8×8 pixels × 512 samples."""
    out = {}
    S = 512
    for sampling, sels in (("solid_angle", ("uniform", "tree")), ("area", ("uniform",))):
        scene = touching_scene(sampling)
        W, H = scene.resolution
        pix = jnp.arange(W * H)
        u = jax.vmap(lambda p: pixel_samples(stream_seed(jax.random.key(21)), p, jnp.arange(S)))(pix)
        for sel in sels:
            v = np.asarray(jax.jit(MC(light_sampler=sel, sampler="independent").sample_values)(scene, pix, u), float)
            y = v.mean(-1).reshape(W * H, S)
            mean = y.mean(1)
            ok = mean > 1e-3 * mean.max()
            out[sampling, sel] = (y.max(1)[ok] / mean[ok]).max()
            assert np.isfinite(v).all()
    # MCV in its light-tree regime (per_light_max=0: the panel's 2 triangles are cut and clustered,
    # not one cluster each): a 1-spp render is one sample, y / (V_c p(l | c)) in the Horvitz–Thompson
    # form (no CV can be fitted from one sample), so S keys give the pixel's S sample weights.
    scene = touching_scene("solid_angle")
    render1 = jax.jit(jax.vmap(lambda k: luminance(jaxmcv.render(scene, MCV(per_light_max=0, sampler="independent"), spp=1, key=k).rgb)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # no CV fitted, no variance at 1 spp: known, not under test
        y = np.asarray(render1(jax.random.split(jax.random.key(21), S)), float).reshape(S, -1).T
    mean = y.mean(1)
    ok = mean > 1e-3 * mean.max()
    out["solid_angle", "mcv"] = (y.max(1)[ok] / mean[ok]).max()
    assert np.isfinite(y).all()
    return out


@pytest.mark.parametrize("sel", ["uniform", "tree", "mcv"])
def test_touching_panel_sample_weights_bounded(touching_ratios, sel):
    """With solid-angle sampling a sample is (ρ/π) L |cos θ_x| / (p(l) pdf_ω), pdf_ω = 4 bilerp(u′, w)
    / (Σw Ω), so F_l ≤ (ρ/π) L Ω Σw / (4 min w) ≤ (ρ/π) L · 6.22 · 75 (Ω ≤ 6.22 sr, weights in
    [0.01, 1]) whatever the distance: bounded by the BSDF and the radiance, never by 1/d². Against
    the pixel's mean, F_l / E_l is the mismatch cos θ_x Σw / (4 bilerp(u′)) / mean(cos over Ω) of
    the bilinear interpolation of the vertex cosines against the cosine itself; with 2 lights of
    p(l) ≈ 1/2 the max sample / pixel mean is about 2 × that mismatch. Here the panel's
    foot vertices have cos θ_x = 0 (weight 0.01), so the warp under-samples the directions just
    above the foot: measured 9.2 (uniform and tree alike; MCV's clusters, 9.5, as its cluster
    weights are near 1/2 each, V_c p(l | c) ≈ p(l)). Bound: 30 (3× margin). Area sampling's
    ratio grows as 1/distance² at the foot (measured 185 with 512 samples, and unbounded as the
    footprint reaches the foot); it must exceed ours by 5× here."""
    sa, area = touching_ratios["solid_angle", sel], touching_ratios["area", "uniform"]
    assert sa < 30, f"{sel}: solid-angle max sample / mean {sa:.3g}"
    assert area > 5 * sa, f"{sel}: area {area:.3g} vs solid angle {sa:.3g}"


def test_solid_angle_sampling_computes_the_kinds_present_only():
    """`Lights.kinds` restricts `sample_from` / `pdf_from` to the kinds the table holds; the results
    equal those of the all-kinds code (kinds=None) exactly, on a triangle-only and a sphere scene."""
    import dataclasses

    for lights in (load_scene("cornell-box:lights=40", resolution=(4, 4)).lights,
                   load_scene("veach-mis", resolution=(4, 4)).lights):
        u = jax.random.uniform(jax.random.key(3), (256, 2))
        idx = jnp.arange(256, dtype=jnp.int32) % lights.kind.shape[0]
        x = jax.random.uniform(jax.random.key(4), (256, 3), minval=-1.0, maxval=1.0)
        n = jax.random.normal(jax.random.key(5), (256, 3))
        n = n / jnp.linalg.norm(n, axis=1, keepdims=True)
        run = jax.jit(jax.vmap(sample_from, in_axes=(None, 0, 0, 0, 0)))
        back = jax.jit(jax.vmap(pdf_from, in_axes=(None, 0, 0, 0, 0)))
        every = dataclasses.replace(lights, kinds=None)
        got, ref = run(lights, idx, x, n, u), run(every, idx, x, n, u)
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(r))
        np.testing.assert_array_equal(np.asarray(back(lights, idx, x, n, got[0])),
                                      np.asarray(back(every, idx, x, n, got[0])))
