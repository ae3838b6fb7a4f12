"""Lights at infinity and delta lights, sampled beside the area lights (pbrt-v4's "infinite",
"distant", "point" and "spot" LightSources).

- An infinite light is an RGB image over directions in pbrt-v4's equal-area square mapping
  (Clarberg 2008; a constant infinite light is a 1 x 1 image). A direction is drawn texel by
  texel in proportion to the texel's largest channel, then uniformly within the texel; as the map
  preserves area, every texel covers 4π / R² sr, so pdf(ω) = p_texel · R² / (4π). Radiance is the
  texel's (no interpolation), so the pdf is exactly proportional where the light is grey.
- Delta lights: distant (radiance L from direction w, pbrt-v4's L scaled by "scale"), point
  (intensity I at p) and spot (a point light with pbrt-v4's smoothstep falloff between
  cos_end and cos_start around the axis w). No BSDF sample can hit one, so their light samples
  take MIS weight 1.

`ExtraLights` holds them all; an estimator chooses among them uniformly, with the total
probability `p_extra` = E / (E + 1) (E of them, the area lights counting as one, as pbrt-v4's
BVHLightSampler treats the lights it keeps outside its tree); 1 where there is no area light.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

DISTANT, POINT, SPOT = 0, 1, 2


def square_to_sphere(x: Float[Array, ""], y: Float[Array, ""]) -> Float[Array, "3"]:
    """pbrt-v4's equal-area map of [0, 1]² onto the unit sphere (z > 0 inside the diamond
    |2x − 1| + |2y − 1| < 1)."""
    u, v = 2 * x - 1, 2 * y - 1
    au, av = jnp.abs(u), jnp.abs(v)
    sd = 1 - (au + av)
    r = 1 - jnp.abs(sd)
    phi = jnp.where(r == 0, 1.0, (av - au) / jnp.where(r == 0, 1.0, r) + 1) * (math.pi / 4)
    z = jnp.where(sd < 0, -1.0, 1.0) * (1 - r * r)
    s = r * jnp.sqrt(jnp.maximum(2 - r * r, 0.0))
    return jnp.stack([jnp.where(u < 0, -1.0, 1.0) * jnp.abs(jnp.cos(phi)) * s,
                      jnp.where(v < 0, -1.0, 1.0) * jnp.abs(jnp.sin(phi)) * s, z])


def sphere_to_square(d: Float[Array, "3"]):
    """The inverse of `square_to_sphere` for a unit d: (x, y) in [0, 1]²."""
    ax, ay, az = jnp.abs(d[0]), jnp.abs(d[1]), jnp.abs(d[2])
    r = jnp.sqrt(jnp.maximum(1 - az, 0.0))
    a, b = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    phi = jnp.arctan2(b, jnp.where(a == 0, 1.0, a)) * (2 / math.pi)
    phi = jnp.where(ax < ay, 1 - phi, phi)
    v = phi * r
    u = r - v
    u, v = jnp.where(d[2] < 0, 1 - v, u), jnp.where(d[2] < 0, 1 - u, v)
    u = jnp.where(d[0] < 0, -u, u)
    v = jnp.where(d[1] < 0, -v, v)
    return 0.5 * (u + 1), 0.5 * (v + 1)


class Environment(eqx.Module):
    """An infinite light: image (R, R, 3) (row r holds y in [r/R, (r+1)/R)), to_world (3, 3) (the
    light's frame: world = to_world @ local), and the texel distribution: pmf (R, R), the row CDF
    rows (R,) and the CDF within each row cols (R, R) (inclusive, ending at 1)."""

    image: Float[Array, "R R 3"]
    to_world: Float[Array, "3 3"]
    pmf: Float[Array, "R R"]
    rows: Float[Array, " R"]
    cols: Float[Array, "R R"]

    @property
    def resolution(self) -> int:
        return self.image.shape[0]


def build_environment(image: np.ndarray, to_world: np.ndarray, dtype) -> Environment:
    """Host build of the texel distribution (weights: each texel's largest channel)."""
    img = np.asarray(image, np.float64)
    R = img.shape[0]
    w = img.max(axis=-1)
    total = w.sum()
    row_sum = w.sum(axis=1)
    rows = np.cumsum(row_sum) / total
    safe = np.where(row_sum > 0, row_sum, 1.0)[:, None]
    cols = np.where(row_sum[:, None] > 0, np.cumsum(w, axis=1) / safe, (np.arange(R) + 1)[None, :] / R)
    rows[-1], cols[:, -1] = 1.0, 1.0
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return Environment(image=f(img), to_world=f(to_world), pmf=f(w / total), rows=f(rows), cols=f(cols))


def _pick(cdf: Float[Array, " R"], u: Float[Array, ""]):
    """(index, u rescaled to [0, 1) within that bin) of u in an inclusive CDF."""
    R = cdf.shape[0]
    i = jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, R - 1)
    lo = jnp.where(i > 0, cdf[jnp.maximum(i - 1, 0)], 0.0)
    width = cdf[i] - lo
    frac = jnp.clip((u - lo) / jnp.where(width > 0, width, 1.0), 0.0, 1.0 - 2.0 ** -24)
    return i, frac


def environment_sample(env: Environment, u: Float[Array, "2"]):
    """(ω world (3,), pdf (sr⁻¹), Le (3,)) of a direction drawn from the texel distribution."""
    R = env.resolution
    r, fy = _pick(env.rows, u[0])
    c, fx = _pick(env.cols[r], u[1])
    local = square_to_sphere((c + fx) / R, (r + fy) / R)
    w = env.to_world @ local
    pdf = env.pmf[r, c] * (R * R / (4 * math.pi))
    return w / jnp.linalg.norm(w), pdf, env.image[r, c]


def environment_lookup(env: Environment, w: Float[Array, "3"]):
    """(Le (3,), pdf (sr⁻¹)) of the infinite light along world direction w (unit)."""
    R = env.resolution
    x, y = sphere_to_square(env.to_world.T @ w)
    c = jnp.clip(jnp.floor(x * R).astype(jnp.int32), 0, R - 1)
    r = jnp.clip(jnp.floor(y * R).astype(jnp.int32), 0, R - 1)
    return env.image[r, c], env.pmf[r, c] * (R * R / (4 * math.pi))


class ExtraLights(eqx.Module):
    """The lights outside the area-light table (module doc): D delta lights (kind, L (D, 3): the
    distant light's radiance or the point/spot intensity, p (D, 3), w (D, 3): the unit direction
    towards a distant light, a spot's axis; cos_start, cos_end (D,)) and at most one infinite
    light. ``p_extra`` is the probability of choosing one of them."""

    kind: Int[Array, " D"]
    L: Float[Array, "D 3"]
    p: Float[Array, "D 3"]
    w: Float[Array, "D 3"]
    cos_start: Float[Array, " D"]
    cos_end: Float[Array, " D"]
    p_extra: Float[Array, ""]
    environment: Environment | None = None

    @property
    def num_delta(self) -> int:
        return self.kind.shape[0]

    @property
    def count(self) -> int:
        return self.num_delta + (self.environment is not None)

    def by_kind(self) -> dict:
        """{"distant" | "point" | "spot" | "infinite": how many} (kinds present only), on the host."""
        counts = np.bincount(np.asarray(self.kind), minlength=3) if self.num_delta else [0, 0, 0]
        out = {n: int(c) for n, c in zip(("distant", "point", "spot"), counts) if c}
        return out | ({"infinite": 1} if self.environment is not None else {})


def spot_falloff(cos_start, cos_end, cos_theta):
    """pbrt-v4's SpotLight falloff: smoothstep from cos_end (0) to cos_start (1)."""
    t = jnp.clip((cos_theta - cos_end) / jnp.maximum(cos_start - cos_end, 1e-12), 0.0, 1.0)
    return t * t * (3 - 2 * t)
