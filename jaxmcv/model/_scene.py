"""The device-side scene: frozen pytrees with static sizes and traced arrays.

Everything that fixes a shape is a static field or an array shape; everything else is a leaf, so a
`Scene` crosses `jax.jit` as an argument and two scenes of equal sizes share one compilation.

Primitive ids: triangles are ``0 .. T-1``; analytic shapes (spheres, disks) follow as
``T .. T+A-1``. `Hit.primitive` and `Lights.primitive` use this numbering.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

# Material kinds (Materials.kind).
DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC, DIFFUSE_TRANSMISSION = 0, 1, 2, 3, 4
MATERIAL_KINDS = {"diffuse": DIFFUSE, "conductor": CONDUCTOR, "coateddiffuse": COATED_DIFFUSE,
                  "dielectric": DIELECTRIC, "diffusetransmission": DIFFUSE_TRANSMISSION}

# Light / analytic shape kinds (Lights.kind, Shapes.kind).
TRIANGLE, SPHERE, DISK = 0, 1, 2


class Camera(eqx.Module):
    """Pinhole perspective camera (pbrt conventions).

    camera_to_world (4, 4); camera space looks down +z with +y up and +x to the image's right.
    tan_half_fov: tan(fov / 2) of the shorter image axis. resolution (W, H) is static.
    """

    camera_to_world: Float[Array, "4 4"]
    tan_half_fov: Float[Array, ""]
    resolution: tuple[int, int] = eqx.field(static=True)

    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]


class Materials(eqx.Module):
    """Material table, one row per material (struct of arrays).

    kind: one of DIFFUSE, CONDUCTOR, COATED_DIFFUSE, DIELECTRIC, DIFFUSE_TRANSMISSION. reflectance
    (M, 3) is the diffuse albedo, or the factor the texture's value is multiplied by where
    texture >= 0. alpha (M, 2) is the GGX (alpha_u, alpha_v). eta, k (M, 3): the conductor's
    complex IOR; eta[:, 0] is the coat's / dielectric's IOR. transmittance (M, 3) and
    transmittance_texture (M,) likewise for DIFFUSE_TRANSMISSION's T; both None when no material
    transmits (`transmissive`), so that such scenes compile no transmission code.

    kinds (static): the kinds the table holds, sorted, or None for "any kind". The BSDF dispatch
    compiles a branch only for these (vmapped, a switch evaluates every branch it has), so an
    all-diffuse scene evaluates no microfacet code. It must list every kind in ``kind``.
    """

    kind: Int[Array, " M"]
    reflectance: Float[Array, "M 3"]
    texture: Int[Array, " M"]
    alpha: Float[Array, "M 2"]
    eta: Float[Array, "M 3"]
    k: Float[Array, "M 3"]
    names: tuple[str, ...] = eqx.field(static=True)
    transmittance: Float[Array, "M 3"] | None = None
    transmittance_texture: Int[Array, " M"] | None = None
    kinds: tuple[int, ...] | None = eqx.field(static=True, default=None)

    @property
    def transmissive(self) -> bool:
        return self.transmittance is not None


class Textures(eqx.Module):
    """All image textures packed in one flat texel array (static total size).

    texel (P, 3) linear RGB; offset (X,), width (X,), height (X,) locate texture x in it, row-major
    with row 0 at v = 1 (image top). X may be 0. nearest (X,): look the texel up without
    interpolation (a checkerboard is a 2 x 2 nearest texture); None when no texture is.
    """

    texel: Float[Array, "P 3"]
    offset: Int[Array, " X"]
    width: Int[Array, " X"]
    height: Int[Array, " X"]
    nearest: Bool[Array, " X"] | None = None


class Shapes(eqx.Module):
    """Analytic shapes (spheres and disks), intersected exactly; A may be 0.

    center (A, 3), normal (A, 3) (disks: emitting side; spheres: +1/-1 in normal[:, 0] for
    outward/inward orientation), radius (A,), material (A,).
    """

    kind: Int[Array, " A"]
    center: Float[Array, "A 3"]
    normal: Float[Array, "A 3"]
    radius: Float[Array, " A"]
    material: Int[Array, " A"]


class Alpha(eqx.Module):
    """Alpha cut-outs (pbrt-v4's shape parameter "alpha"), one row per primitive (triangles, then
    analytic shapes); a `Scene` holds one only when some primitive has alpha < 1.

    texture (P,): the float texture giving a primitive's alpha at its uv (channel 0 of the
    `Textures` entry), or -1 for the constant ``value`` (P,) (1 for an opaque primitive). ``uvs``
    (T, 3, 2): the triangles' uvs for the alpha texture, where its uv mapping differs from the
    material's; None to read `Scene.uvs`. A hit is kept by pbrt-v4's stochastic test
    (`jaxmcv.geometry._alpha`).
    """

    texture: Int[Array, " P"]
    value: Float[Array, " P"]
    uvs: Float[Array, "T 3 2"] | None = None


class Lights(eqx.Module):
    """The light table: one row per light (docs/design.md §1), struct of arrays.

    kind: TRIANGLE, SPHERE or DISK. For triangles p (N, 3, 3) holds the vertices; for spheres and
    disks p[:, 0] is the centre, p[:, 1] the normal (disk) and ``radius`` the radius.
    area (N,) m². L (N, 3) RGB radiance. power (N,) = mean over RGB of Φ = π · L · area
    (· 2 when two-sided), pbrt's PowerLightSampler convention. Normal cone: axis (N, 3),
    theta_o, theta_e (radians; Conty Estevez & Kulla 2018). lo, hi (N, 3): bounds.
    primitive (N,): the primitive id the light is attached to.
    kinds (static): the kinds the table holds, sorted, or None for any; light sampling computes
    points only for these. It must list every kind in ``kind``.
    emitter_sampling (static): "solid_angle" (default; spherical triangles with the cosine warp and
    sphere cones, by area where pbrt-v4 falls back) or "area" (every light by area);
    `jaxmcv.lights._points` module doc.
    """

    kind: Int[Array, " N"]
    p: Float[Array, "N 3 3"]
    radius: Float[Array, " N"]
    area: Float[Array, " N"]
    L: Float[Array, "N 3"]
    power: Float[Array, " N"]
    axis: Float[Array, "N 3"]
    theta_o: Float[Array, " N"]
    theta_e: Float[Array, " N"]
    two_sided: Bool[Array, " N"]
    lo: Float[Array, "N 3"]
    hi: Float[Array, "N 3"]
    primitive: Int[Array, " N"]
    kinds: tuple[int, ...] | None = eqx.field(static=True, default=None)
    emitter_sampling: str = eqx.field(static=True, default="solid_angle")


class Scene(eqx.Module):
    """A whole scene on the device.

    Triangles: vertices (T, 3, 3); shading normals (T, 3, 3) (the geometric normal repeated where
    the file gave none); uvs (T, 3, 2); material (T,). ``light_of`` (T + A,) maps a primitive to its
    light index, -1 for none. ``bvh`` is the flattened BVH over the triangles (jaxmcv.geometry);
    ``power_table`` and ``light_tree`` drive power and light-tree selection (jaxmcv.lights).
    ``extra_lights``: infinite, distant, point and spot lights (outside the light table, sampled
    beside it), or None. ``alpha``: the cut-outs (`Alpha`), None when every primitive is opaque, so
    that such a scene compiles no alpha test. ``tracer`` ("jax" or "embree") and ``info`` (name, warnings, bounds) are
    static.
    """

    vertices: Float[Array, "T 3 3"]
    normals: Float[Array, "T 3 3"]
    uvs: Float[Array, "T 3 2"]
    material: Int[Array, " T"]
    shapes: Shapes
    materials: Materials
    textures: Textures
    lights: Lights
    light_of: Int[Array, " P"]
    camera: Camera
    bvh: eqx.Module
    power_table: eqx.Module | None = None  # jaxmcv.lights.PowerTable; None without lights
    light_tree: eqx.Module | None = None  # jaxmcv.lights.LightTree; None without lights
    extra_lights: eqx.Module | None = None  # jaxmcv.lights._infinite.ExtraLights; None without
    alpha: Alpha | None = None  # None: every primitive is opaque
    tracer: str = eqx.field(static=True, default="jax")
    info: "SceneInfo" = eqx.field(static=True, default=None)

    @property
    def num_triangles(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_shapes(self) -> int:
        return self.shapes.radius.shape[0]

    @property
    def num_lights(self) -> int:
        return self.lights.area.shape[0]

    @property
    def has_lights(self) -> bool:
        """Area lights or any other light: something to render."""
        return self.num_lights > 0 or self.extra_lights is not None

    @property
    def num_materials(self) -> int:
        return self.materials.kind.shape[0]

    @property
    def resolution(self) -> tuple[int, int]:
        return self.camera.resolution


class SceneInfo(eqx.Module):
    """Static, hashable metadata: where the scene came from and what the loader noticed."""

    name: str
    source: str
    warnings: tuple[str, ...]
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    handle: int = -1  # key of host-side resources (e.g. the Embree scene); -1 for none


def empty_i(n: int = 0):
    return jnp.zeros((n,), jnp.int32)


def for_jit(scene: Scene) -> Scene:
    """The scene with its static metadata reduced to what tracing needs (the tracer handle), so
    scenes of equal sizes share one compilation."""
    info = scene.info
    if info is None or (not info.name and not info.source and not info.warnings):
        return scene
    return dataclasses.replace(scene, info=SceneInfo(name="", source="", warnings=(), bounds=((0.0,) * 3,) * 2,
                                                     handle=info.handle))
