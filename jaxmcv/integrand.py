"""The integrand every estimator shares: primary sample u -> path value (DESIGN §1–2).

A sample's path, stage by stage (each stage maps a batch of N samples to arrays, a wavefront):

1. `primary`: the camera ray through raster = pixel + u[JITTER], its closest hit, and the shading
   frame there (`Surface`). Emission seen directly by the camera is `Surface.Le`.
2. the caller chooses a light l with pmf p(l | x) from u[LIGHT_CHOICE] (uniform, power, light tree,
   or a light-tree cluster for MCV);
3. `light_contribution`: a point y on l, uniform by area from u[LIGHT_POS], one shadow ray, and
       F̂(x, l, y) = f(wo, wi) · Le(y → x) · |cos θ_x| |cos θ_y| / ‖y − x‖² · V(x, y) / pdf_A(y),
   an unbiased estimate of F(x, l) = ∫_l f Le G V dA (Eq. 21). Dividing by p(l | x) gives the MC
   sample of Eq. 23.
4. optionally `bsdf_contribution`: a BSDF-sampled ray from u[BSDF_LOBE], u[BSDF_DIR], for multiple
   importance sampling with step 3.

Geometry conventions: `ng` is flipped to the side the camera ray came from, and `ns` to the side of
`ng`; only reflection is evaluated (wi on the same geometric side as wo) but for diffuse
transmission, and dielectrics give no direct light, as in pbrt's direct-lighting integrator.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import bsdf as _bsdf
from .geometry import occluded, offset_origin, spawn_ray_to, surface_point, trace
from .lights._points import emitted, sample_point
from .sampling import BSDF_DIR, BSDF_LOBE, JITTER, LIGHT_POS
from .scene._camera import generate_ray
from .scene._model import DIELECTRIC, DIFFUSE_TRANSMISSION, Scene
from .scene._texture import lookup

class Surface(eqx.Module):
    """Primary hits of a batch (N,): position, normals, outgoing direction, BSDF, direct emission."""

    valid: Bool[Array, " N"]
    p: Float[Array, "N 3"]
    scale: Float[Array, " N"]  # magnitude the float error of p follows (jaxmcv.geometry.surface_point)
    ng: Float[Array, "N 3"]
    ns: Float[Array, "N 3"]
    wo: Float[Array, "N 3"]
    params: _bsdf.BSDFParams
    Le: Float[Array, "N 3"]
    primitive: Int[Array, " N"]


def _textured(scene: Scene, tex, uv, factor):
    """A material's RGB: ``factor`` times texture ``tex`` at uv, or ``factor`` itself (tex < 0)."""
    if scene.textures.offset.shape[0] == 0:
        return factor
    return jnp.where(tex >= 0, lookup(scene.textures, tex, uv) * factor, factor)


def _shade_one(scene: Scene, d, prim, bary, ng, mat):
    """Shading data of one hit (vmapped)."""
    T = scene.num_triangles
    hit = prim >= 0
    is_tri = hit & (prim < T)
    ti = jnp.clip(prim, 0, max(T - 1, 0))
    b = jnp.stack([1.0 - bary[0] - bary[1], bary[0], bary[1]])
    if T > 0:
        ns_tri = b @ scene.normals[ti]
        uv = b @ scene.uvs[ti]
    else:
        ns_tri, uv = jnp.zeros(3), jnp.zeros(2)
    wo = -d
    light = scene.light_of[jnp.maximum(prim, 0)]
    Le = jnp.where(hit & (light >= 0), emitted(scene.lights, jnp.maximum(light, 0), ng, wo), 0.0) \
        if scene.num_lights > 0 else jnp.zeros(3)
    ng = jnp.where(jnp.dot(ng, wo) < 0, -ng, ng)
    ns = jnp.where(is_tri, ns_tri, ng)
    ns = ns / jnp.maximum(jnp.linalg.norm(ns), 1e-20)
    ns = jnp.where(jnp.dot(ns, ng) < 0, -ns, ns)
    m = jnp.maximum(mat, 0)
    tex = scene.materials.texture[m]
    refl = _textured(scene, tex, uv, scene.materials.reflectance[m])
    trans = None
    if scene.materials.transmissive:
        trans = _textured(scene, scene.materials.transmittance_texture[m], uv, scene.materials.transmittance[m])
    params = _bsdf.params_from_table(scene.materials, m, refl, trans)
    return ng, ns, wo, params, Le


def primary(scene: Scene, raster: Float[Array, "N 2"]) -> Surface:
    """Stage 1 for a batch of raster positions (pixel + u[JITTER])."""
    o, d = jax.vmap(generate_ray, in_axes=(None, 0))(scene.camera, raster)
    hit = trace(scene, o, d)
    p, scale = surface_point(scene, hit, o, d)
    valid = hit.primitive >= 0
    ng, ns, wo, params, Le = jax.vmap(_shade_one, in_axes=(None, 0, 0, 0, 0, 0))(
        scene, d, hit.primitive, hit.barycentrics, hit.normal, hit.material)
    return Surface(valid=valid, p=jnp.where(valid[:, None], p, 0.0), scale=scale, ng=ng, ns=ns, wo=wo,
                   params=params, Le=Le, primitive=hit.primitive)


def _bsdf_cos(params, ns, ng, wo, wi):
    """f(wo, wi) |cos θ_i| in the shading frame; 0 for a dielectric, and for wi below the geometric
    surface unless the material transmits (DIFFUSE_TRANSMISSION)."""
    same_side = jnp.dot(ng, wi) > 0
    if params.transmittance is not None:
        same_side = same_side | (params.kind == DIFFUSE_TRANSMISSION)
    frame = _bsdf.frame(ns)
    f = _bsdf.f(params, _bsdf.to_local(frame, wo), _bsdf.to_local(frame, wi))
    ok = same_side & (params.kind != DIELECTRIC)
    return jnp.where(ok, f * jnp.abs(jnp.dot(ns, wi)), 0.0)


class LightSample(eqx.Module):
    """Step 3's result for a batch: F̂ (N, 3) and what MIS needs (solid-angle pdf of y given l)."""

    F: Float[Array, "N 3"]
    pdf_w: Float[Array, " N"]
    wi: Float[Array, "N 3"]


def light_contribution(scene: Scene, surf: Surface, light: Int[Array, " N"], u: Float[Array, "N DIM"]) -> LightSample:
    """F̂(x, l, y): one uniform-by-area point on light l and one shadow ray (see module docstring)."""
    y, ny, pdf_A = jax.vmap(sample_point, in_axes=(None, 0, 0))(scene.lights, light, u[:, LIGHT_POS])
    v = y - surf.p
    dist2 = jnp.sum(v * v, axis=-1)
    dist = jnp.sqrt(dist2)
    wi = v / jnp.maximum(dist, 1e-30)[:, None]
    cos_y = jnp.abs(jnp.sum(ny * wi, axis=-1))
    Le = jax.vmap(emitted, in_axes=(None, 0, 0, 0))(scene.lights, light, ny, -wi)
    fcos = jax.vmap(_bsdf_cos)(surf.params, surf.ns, surf.ng, surf.wo, wi)
    G = cos_y / jnp.maximum(dist2, 1e-30)
    F = fcos * Le * (G / pdf_A)[:, None]
    live = surf.valid & (dist2 > 0) & jnp.any(F > 0, axis=-1)
    scale_y = jnp.max(jnp.abs(y), axis=-1) + scene.lights.radius[light]
    origin, direction, tmax = spawn_ray_to(surf.p, surf.ng, y, ny, surf.scale, scale_y)
    blocked = occluded(scene, origin, direction, tmax)
    F = jnp.where((live & ~blocked)[:, None], F, 0.0)
    pdf_w = pdf_A * dist2 / jnp.maximum(cos_y, 1e-30)
    return LightSample(F=F, pdf_w=jnp.where(live, pdf_w, 0.0), wi=wi)


class BSDFSample(eqx.Module):
    """A BSDF-sampled ray's direct emission: f Le |cos| / pdf, the light it hit, and pdfs for MIS."""

    F: Float[Array, "N 3"]
    pdf_bsdf: Float[Array, " N"]
    light: Int[Array, " N"]
    y: Float[Array, "N 3"]
    dist2: Float[Array, " N"]
    cos_y: Float[Array, " N"]


def bsdf_contribution(scene: Scene, surf: Surface, u: Float[Array, "N DIM"]) -> BSDFSample:
    """Sample wi from the BSDF, cast one ray, and return the emission it reaches (MIS strategy 2)."""

    def sample_one(params, ns, ng, wo, ub):
        frame = _bsdf.frame(ns)
        wi_l, pdf, _ = _bsdf.sample(params, _bsdf.to_local(frame, wo), ub)
        wi = _bsdf.to_world(frame, wi_l)
        return wi, pdf

    ub = jnp.concatenate([u[:, BSDF_LOBE:BSDF_LOBE + 1], u[:, BSDF_DIR]], axis=-1)
    wi, pdf = jax.vmap(sample_one)(surf.params, surf.ns, surf.ng, surf.wo, ub)
    fcos = jax.vmap(_bsdf_cos)(surf.params, surf.ns, surf.ng, surf.wo, wi)
    origin = offset_origin(surf.p, surf.ng, wi, surf.scale)
    hit = trace(scene, origin, wi)
    light = jnp.where(hit.primitive >= 0, scene.light_of[jnp.maximum(hit.primitive, 0)], -1)
    lc = jnp.maximum(light, 0)
    Le = jax.vmap(emitted, in_axes=(None, 0, 0, 0))(scene.lights, lc, hit.normal, -wi)
    ok = surf.valid & (light >= 0) & (pdf > 0)
    F = jnp.where(ok[:, None], fcos * Le / jnp.maximum(pdf, 1e-30)[:, None], 0.0)
    y = origin + jnp.where(ok, hit.t, 0.0)[:, None] * wi
    dist2 = jnp.sum((y - surf.p) ** 2, axis=-1)
    cos_y = jnp.abs(jnp.sum(hit.normal * wi, axis=-1))
    return BSDFSample(F=F, pdf_bsdf=jnp.where(ok, pdf, 0.0), light=light, y=y, dist2=dist2, cos_y=cos_y)


def raster_positions(pixels: Int[Array, " N"], u: Float[Array, "N DIM"], width: int) -> Float[Array, "N 2"]:
    """Continuous raster position of each sample: the pixel's corner plus u[JITTER]."""
    ij = jnp.stack([pixels % width, pixels // width], axis=-1).astype(u.dtype)
    return ij + u[:, JITTER]
