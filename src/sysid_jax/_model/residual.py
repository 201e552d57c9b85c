"""A residual generalised torque from a dictionary of state and input features: what the
diagnosis fits when no library effect explains the gap (`sysid_jax._judge.discover`).

`ResidualTorque` holds up to `SLOTS` features, each a shape (`SHAPES`) of the `VARIABLES`
(lab convention) divided by its RMS on the data, so a coefficient is the torque's RMS in
volts-equivalent. The feature choice (`spec`) is data: another choice never recompiles.
"""

# No `from __future__ import annotations`: equinox must see the ClassVar unstringified.
from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .effects import COULOMB_EPS, Effect, EffectTerms

#: The variables a feature may depend on, in the order of `spec`'s variable indices.
VARIABLES: tuple[str, ...] = ("q1", "q2", "q1d", "q2d", "v")
#: The feature shapes, in the order of `spec`'s shape codes (formulas: docs/design/model.md).
SHAPES: tuple[str, ...] = ("harmonic", "stribeck", "drag", "cube", "saturation", "product")
#: The joints a feature may act on, in the order of `spec`'s joint codes.
JOINTS: tuple[str, ...] = ("arm", "pendulum")
#: How many features one `ResidualTorque` holds: enough for one periodic family (sine and
#: cosine) or two single features. Each slot costs every simulation step a few transcendental
#: functions, union model or not (the cost: docs/design/model.md).
SLOTS = 2


@dataclass(frozen=True)
class Feature:
    """One dictionary feature: `shape` of `variable` (and `other`, for a product), with the
    shape's parameter `a` (and phase `b`), on `joint`; `norm` divides its value."""

    shape: str
    variable: str
    joint: str
    a: float = 0.0
    b: float = 0.0
    other: str | None = None
    norm: float = 1.0

    @property
    def variables(self) -> tuple[str, ...]:
        return (self.variable,) if self.other is None else (self.variable, self.other)

    @property
    def name(self) -> str:
        x = self.variable
        if self.shape == "harmonic":
            n = f"{self.a:g} " if self.a != 1 else ""
            return f"{'cos' if self.b else 'sin'}({n}{x})"
        return {"stribeck": f"sign({x}) exp(-({x}/{self.a:g})^2)", "drag": f"{x}|{x}|",
                "cube": f"{x}^3", "saturation": f"clip({x}, +-{self.a:.3g}) - {x}",
                "product": f"{x}|{self.other}|"}[self.shape]

    def row(self) -> list[float]:
        """The feature as one row of `ResidualTorque.spec`."""
        b = VARIABLES.index(self.other) if self.shape == "product" else self.b
        return [float(SHAPES.index(self.shape)), float(VARIABLES.index(self.variable)),
                float(self.a), float(b), float(JOINTS.index(self.joint)), float(self.norm)]


def feature_values(spec: Float[Array, "slots 6"], q: Float[Array, "*n 2"],
                   qd: Float[Array, "*n 2"], u: Float[Array, "*n"]) -> Float[Array, "*n slots"]:
    """The value of each row of `spec` (a feature, `Feature.row`) at the states `q`, `qd`
    and inputs `u` (any leading shape), divided by its norm."""
    lead = u.shape
    slots = spec.shape[0]
    shape, var, a, b, norm = (jnp.broadcast_to(spec[:, i], lead + (slots,))
                              for i in (0, 1, 2, 3, 5))
    xs = [jnp.broadcast_to(v[..., None], lead + (slots,))
          for v in (q[..., 0], q[..., 1], qd[..., 0], qd[..., 1], u)]
    index = lambda i: i.astype(jnp.int32)  # noqa: E731
    # One select per choice (lax.select_n), over all slots at once: in the fits this was
    # faster than a one-hot sum and than a loop over the slots (docs/design/model.md).
    x = jax.lax.select_n(index(var), *xs)
    y = jax.lax.select_n(index(jnp.clip(b, 0, len(VARIABLES) - 1)), *xs)
    # Every branch is finite for any spec (safe parameters where a shape is not in use), so
    # the derivatives of the chosen one are not poisoned by the others'.
    sa = jnp.where((shape == 1) | (shape == 4), a, 1.0)
    value = jax.lax.select_n(index(shape), *(
        jnp.sin(a * x + b),
        x / jnp.sqrt(x**2 + COULOMB_EPS**2) / (1.0 + (x / sa) ** 2) ** 2,
        x * jnp.abs(x),
        x**3,
        jnp.clip(x, -sa, sa) - x,
        x * jnp.abs(y),
    ))
    return value / jnp.where(norm > 0, norm, 1.0)


def _coefficient():
    return eqx.field(default=0.0, converter=lambda x: jnp.asarray(x, dtype=float))


def _empty_spec():
    return eqx.field(default_factory=lambda: jnp.zeros((SLOTS, 6)),
                     converter=lambda x: jnp.asarray(x, dtype=float))


class ResidualTorque(Effect):
    """Up to `SLOTS` dictionary features, each times its coefficient, as torques on their
    joints. Final. `spec` (a setting): one `Feature.row` per slot; an all-zero row is
    sin(0) = 0, an empty slot."""

    c1: Float[Array, ""] = _coefficient()
    c2: Float[Array, ""] = _coefficient()
    spec: Float[Array, "2 6"] = _empty_spec()
    name = "residual"
    param_scales = (0.05,) * SLOTS
    description = "a residual torque from the feature dictionary"
    settings: ClassVar[tuple[str, ...]] = ("spec",)

    def terms(self, q, qd, u):
        c = jnp.stack([getattr(self, n) for n in self.param_names])
        torque = c * feature_values(self.spec, q, qd, u)
        on_arm = self.spec[:, 4] == 0
        return EffectTerms(u=u, arm_torque=jnp.sum(jnp.where(on_arm, torque, 0.0)),
                           pendulum_torque=jnp.sum(jnp.where(on_arm, 0.0, torque)))


def with_features(effect: ResidualTorque, features: "list[Feature]") -> ResidualTorque:
    """`effect` with its slots holding `features` (the rest empty) and every coefficient at
    zero."""
    if len(features) > SLOTS:
        raise ValueError(f"a ResidualTorque holds at most {SLOTS} features, got {len(features)}.")
    spec = np.zeros((SLOTS, 6))
    for i, f in enumerate(features):
        spec[i] = f.row()
    return ResidualTorque(spec=spec)


def slot_names(features: "list[Feature]") -> list[str]:
    """The coefficient names (`c1`, ...) of `features` placed by `with_features`."""
    return [f"c{i + 1}" for i in range(len(features))]



__all__ = ["Feature", "ResidualTorque", "feature_values", "with_features", "slot_names",
           "VARIABLES", "SHAPES", "JOINTS", "SLOTS"]
