"""Uniform and power light selection (pbrt-v4's UniformLightSampler / PowerLightSampler semantics).

Kernels for one choice; `u` is one uniform in [0, 1). Power selection inverts a CDF built once on
the host (float64, then cast): light l owns [cdf[l-1], cdf[l]) and its pmf is exactly that width,
so the reported pmf is the probability the sampler really realises. Zero-power lights own an empty
interval: pmf 0, never sampled. If every power is 0 (or the powers are not finite), the table
falls back to uniform selection, 1/N each.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..sampling import one_minus_epsilon


def uniform_sample(num_lights: int, u: Float[Array, ""]) -> tuple[Int[Array, ""], Float[Array, ""]]:
    """Uniform light choice: (floor(u · N) clamped to N − 1, 1 / N). num_lights (≥ 1) is static."""
    if num_lights < 1:
        raise ValueError(f"uniform_sample: num_lights must be >= 1, got {num_lights}")
    light = jnp.minimum(jnp.floor(u * num_lights).astype(jnp.int32), num_lights - 1)
    light = jnp.maximum(light, 0)
    return light, jnp.asarray(1.0 / num_lights, jnp.asarray(u).dtype)


def uniform_pmf(num_lights: int, light: Int[Array, ""]) -> Float[Array, ""]:
    """1 / N for a valid light index, 0 otherwise."""
    ok = (light >= 0) & (light < num_lights)
    return jnp.where(ok, 1.0 / num_lights, 0.0).astype(jnp.result_type(float))


class PowerTable(eqx.Module):
    """CDF over the lights' power (Lights.power); pmf[l] = cdf[l] − cdf[l − 1]."""

    cdf: Float[Array, " N"]
    pmf: Float[Array, " N"]

    @property
    def num_lights(self) -> int:
        return self.cdf.shape[0]


def power_table(power) -> PowerTable:
    """Build the `PowerTable` on the host from ``lights.power`` (N,) or a `Lights` table.

    Negative or non-finite powers count as 0; all-zero power falls back to uniform (module doc).
    """
    power = getattr(power, "power", power)
    dtype = jnp.asarray(power).dtype if jnp.issubdtype(jnp.asarray(power).dtype, jnp.floating) else jnp.float32
    phi = np.asarray(power, np.float64).reshape(-1)
    if phi.size == 0:
        raise ValueError("power_table: no lights")
    phi = np.where(np.isfinite(phi) & (phi > 0), phi, 0.0)
    if not phi.sum() > 0:
        phi = np.ones_like(phi)
    cdf = np.cumsum(phi)
    cdf = cdf / cdf[-1]  # exactly 1 from the last positive light on
    cdf = np.asarray(jnp.asarray(cdf, dtype), np.float64)  # the values the device compares u with
    pmf = np.diff(cdf, prepend=0.0)  # zero-power lights: equal neighbours, width 0
    return PowerTable(cdf=jnp.asarray(cdf, dtype), pmf=jnp.asarray(pmf, dtype))


def power_sample(table: PowerTable, u: Float[Array, ""]) -> tuple[Int[Array, ""], Float[Array, ""]]:
    """Light with probability proportional to its power: (light, pmf)."""
    u = jnp.clip(jnp.asarray(u, table.cdf.dtype), 0.0, one_minus_epsilon(table.cdf.dtype))
    light = jnp.searchsorted(table.cdf, u, side="right").astype(jnp.int32)
    light = jnp.minimum(light, table.num_lights - 1)
    return light, table.pmf[light]


def power_pmf(table: PowerTable, light: Int[Array, ""]) -> Float[Array, ""]:
    """pmf of `power_sample` for ``light`` (0 outside [0, N))."""
    ok = (light >= 0) & (light < table.num_lights)
    return jnp.where(ok, table.pmf[jnp.clip(light, 0, table.num_lights - 1)], 0.0)
