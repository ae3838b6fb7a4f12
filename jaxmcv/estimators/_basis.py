"""Orthonormal polynomial bases on the unit cube for the regression control variates.

The control variate of one pixel (RMC) or one cluster (MCV) is ``g(u) = c · φ(u)`` (paper Eq. 8),
a polynomial over the primary sample space ``u ∈ [0, 1]^D``. Salaün et al. write it in monomials;
we use tensor products of *shifted Legendre* polynomials instead (docs/design.md §4: order-3 monomials in
float32 give cond(XᵀX) ≈ 1e8 and integrals wrong by orders of magnitude).

Each 1-D factor is normalised to unit L2 norm under the uniform measure on [0, 1]::

    ψ_k(t) = √(2k + 1) · P_k(2t − 1),        ∫₀¹ ψ_j ψ_k dt = δ_jk,

and a feature is ``φ_α(u) = Π_d ψ_{α_d}(u_d)`` for a multi-index α with ``|α| ≤ order``. The
features are therefore orthonormal on [0, 1]^D, so XᵀX / n → I for uniform samples, and since
``φ_0 = 1`` and every other feature integrates to zero,

    ∫_{[0,1]^D} g(u) du = c[0]            (the analytic integral H = G of Eqs. 3–4, 13).

Multi-indices are graded: index 0 is the constant, indices 1..D are the linear terms ψ_1(u_d) in
dimension order, then degree 2, 3, … (within a degree, descending lexicographic).
"""

from __future__ import annotations

import itertools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["Basis", "features", "evaluate", "integral"]


def _multi_indices(dim: int, order: int) -> tuple[tuple[int, ...], ...]:
    rows = []
    for degree in range(order + 1):
        same = [a for a in itertools.product(range(degree + 1), repeat=dim) if sum(a) == degree]
        rows.extend(sorted(same, reverse=True))
    return tuple(rows)


class Basis(eqx.Module):
    """Tensor-product shifted-Legendre basis on [0, 1]^dim of total degree ≤ order (all static).

    ``num_coeffs = C(dim + order, order)``: 1, dim + 1, (dim + 1)(dim + 2)/2, … ; ``multi_index``
    is the (num_coeffs, dim) exponent table, row 0 being the constant.
    """

    dim: int = eqx.field(static=True)
    order: int = eqx.field(static=True)
    multi_index: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    def __init__(self, dim: int, order: int):
        if int(dim) != dim or dim < 1:
            raise ValueError(f"Basis: dim must be an integer >= 1, got {dim!r}")
        if int(order) != order or order < 0:
            raise ValueError(f"Basis: order must be an integer >= 0, got {order!r}")
        self.dim = int(dim)
        self.order = int(order)
        self.multi_index = _multi_indices(self.dim, self.order)

    @property
    def num_coeffs(self) -> int:
        return len(self.multi_index)

    @property
    def table(self) -> np.ndarray:
        """The multi-index table as an int array (num_coeffs, dim)."""
        return np.asarray(self.multi_index, dtype=np.int32).reshape(self.num_coeffs, self.dim)


def _legendre_1d(order: int, u: Float[Array, " D"]) -> Float[Array, "order1 D"]:
    """ψ_k(u_d) for k = 0..order: the Bonnet recurrence on t = 2u − 1, then the √(2k+1) norm."""
    t = 2.0 * u - 1.0
    P = [jnp.ones_like(t), t]
    for k in range(1, order):
        P.append(((2 * k + 1) * t * P[k] - k * P[k - 1]) / (k + 1))
    P = jnp.stack(P[: order + 1])
    norm = jnp.asarray([math.sqrt(2 * k + 1) for k in range(order + 1)], dtype=P.dtype)
    return P * norm[:, None]


def features(basis: Basis, u: Float[Array, " D"]) -> Float[Array, " K"]:
    """φ(u), the K orthonormal features of one sample point ``u ∈ [0, 1]^D`` (Eq. 8's φ_j)."""
    u = jnp.asarray(u)
    if u.shape != (basis.dim,):
        raise ValueError(f"features: expected u of shape ({basis.dim},), got {u.shape}")
    if not jnp.issubdtype(u.dtype, jnp.floating):
        u = u.astype(jnp.result_type(float))
    psi = _legendre_1d(basis.order, u)                      # (order + 1, D)
    alpha = basis.table                                     # (K, D), static
    dims = np.broadcast_to(np.arange(basis.dim), alpha.shape)
    return jnp.prod(psi[alpha, dims], axis=-1)


def evaluate(basis: Basis, coeffs: Float[Array, "*C K"], u: Float[Array, " D"]) -> Float[Array, "*C"]:
    """g(u) = c · φ(u) (Eq. 8), for one coefficient vector or a stack of them."""
    return jnp.asarray(coeffs) @ features(basis, u)


def integral(basis: Basis, coeffs: Float[Array, "*C K"]) -> Float[Array, "*C"]:
    """G = ∫_{[0,1]^D} c · φ(u) du = c[0] (orthonormal basis, φ_0 = 1): the H of Eqs. 3–4, 13."""
    coeffs = jnp.asarray(coeffs)
    if coeffs.shape[-1] != basis.num_coeffs:
        raise ValueError(f"integral: expected {basis.num_coeffs} coefficients, got {coeffs.shape[-1]}")
    return coeffs[..., 0]
