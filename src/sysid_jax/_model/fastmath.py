"""A float64 cosine that XLA can vectorise on a CPU.

`cos` is plain arithmetic (range reduction, two polynomials, a select), so it fuses with its
neighbours into one vectorised loop, and stays within an ulp or two of `numpy.cos` for |x| up
to ~1.6e6 rad (beyond, the error grows like |x| eps). float32 input goes to `jnp.cos`.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

# pi/2 = _PIO2[0] + _PIO2[1] + _PIO2[2] (+ ~8e-32), each with at most 33 significant bits.
_PIO2 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21)
_COS = tuple((-1) ** k / math.factorial(2 * k) for k in range(9))
_SIN = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(9))


def _horner(coefficients, z):
    acc = coefficients[-1]
    for c in coefficients[-2::-1]:
        acc = acc * z + c
    return acc


def cos(x: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
    """cos(x) elementwise; float64 through vectorisable arithmetic (docs/design/model.md)."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        return jnp.cos(x)
    k = jnp.round(x * (2.0 / math.pi))
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    z = r * r
    c = _horner(_COS, z)
    s = r * _horner(_SIN, z)
    quadrant = k.astype(jnp.int64) & 3
    odd = jnp.where(quadrant == 1, -s, s)
    return jnp.where(quadrant == 0, c, jnp.where(quadrant == 2, -c, odd))
