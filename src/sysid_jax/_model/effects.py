"""Unmodelled effects: extensions of the nominal model, each a small module owning its parameters.

An effect changes the model only through `terms(q, qd, u)` (`EffectTerms`: the voltage the motor
sees, extra joint torques divided by the motor gain, an extra pendulum inertia); a user's effect
is one final subclass of `Effect`. The delay is `Model.delay` (`InputDelay` is its marker), and
Coulomb friction's sign(w) is tanh(w / `COULOMB_EPS`).
"""

# No `from __future__ import annotations`: equinox must see AbstractClassVar unstringified.
import abc
import dataclasses
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .names import EFFECT_NAMES

#: Smoothing velocity of the Coulomb friction sign [rad/s]: tanh(w / eps).
COULOMB_EPS = 0.05


def _scalar(x) -> Array:
    return jnp.asarray(x, dtype=float)


def _param(default: float = 0.0):
    return eqx.field(default=default, converter=_scalar)


class EffectTerms(NamedTuple):
    """What an effect adds: applied voltage, extra torques (/k), extra pendulum inertia (/k)."""

    u: Float[Array, ""]
    arm_torque: Float[Array, ""] = 0.0
    pendulum_torque: Float[Array, ""] = 0.0
    pendulum_inertia: Float[Array, ""] = 0.0


class Effect(eqx.Module):
    """An extension of the nominal model (abstract). Subclasses are final; their fields are
    their parameters (scalars), zero for the nominal model.

    **Class attributes:**

    - `name`: the name the diagnosis and the command line use.
    - `param_scales`: typical magnitudes of the fields, in field order; they scale the fit's
      unknowns (not bounds).
    - `description`: one line for reports.
    - `shifts_input`: True only for the `InputDelay` marker (its parameter is `Model.delay`).
    - `settings`: names of fields that are data, not parameters (never estimated; arrays that
      change without recompiling, as the residual torque's feature choice,
      `sysid_jax._model.residual`). Default none.
    """

    name: eqx.AbstractClassVar[str]
    param_scales: eqx.AbstractClassVar[tuple[float, ...]]
    description: eqx.AbstractClassVar[str]
    shifts_input: ClassVar[bool] = False
    settings: ClassVar[tuple[str, ...]] = ()

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of the parameters: the fields that are not `settings`, in order."""
        return tuple(f.name for f in dataclasses.fields(self) if f.name not in self.settings)

    def leaf_kinds(self) -> tuple[str | None, ...]:
        """Per field, in pytree order: the parameter's name, or None for a setting."""
        return tuple(None if f.name in self.settings else f.name
                     for f in dataclasses.fields(self))

    def values(self) -> dict[str, float]:
        """The parameters as plain floats, by name (for printing and JSON)."""
        return {n: float(getattr(self, n)) for n in self.param_names}

    @abc.abstractmethod
    def terms(self, q: Float[Array, "2"], qd: Float[Array, "2"],
              u: Float[Array, ""]) -> EffectTerms:
        """The effect's contribution at one state, for the voltage `u` reaching the effect."""


def _smooth_sign(x, eps):
    return jnp.tanh(x / eps)


class CoulombArm(Effect):
    friction_arm: Float[Array, ""] = _param()
    name = "coulomb_arm"
    param_scales = (0.05,)
    description = "Coulomb friction on the arm: torque -Fc sign(q1d)"

    def terms(self, q, qd, u):
        return EffectTerms(u=u, arm_torque=-self.friction_arm * _smooth_sign(qd[0], COULOMB_EPS))


class CoulombPendulum(Effect):
    friction_pendulum: Float[Array, ""] = _param()
    name = "coulomb_pendulum"
    param_scales = (0.005,)
    description = "Coulomb friction on the pendulum: torque -Fc sign(q2d)"

    def terms(self, q, qd, u):
        return EffectTerms(
            u=u, pendulum_torque=-self.friction_pendulum * _smooth_sign(qd[1], COULOMB_EPS))


class InputDelay(Effect):
    """Marker: the motor sees v(t - tau). Its parameter is `Model.delay`, which the simulators
    apply themselves (exactly, as held steps that switch between samples)."""

    name = "input_delay"
    param_scales = ()
    description = "the motor sees v(t - tau)"
    shifts_input = True

    def terms(self, q, qd, u):
        return EffectTerms(u=u)


class Deadzone(Effect):
    deadzone: Float[Array, ""] = _param()
    name = "deadzone"
    param_scales = (0.1,)
    description = "the motor sees sign(v) max(|v| - v0, 0)"

    def terms(self, q, qd, u):
        # Exactly the identity at v0 = 0 (the nominal model is nested); piecewise linear in v0,
        # which is all Levenberg-Marquardt needs with a held (piecewise-constant) input.
        # v0 enters without abs(): the derivative at v0 = 0 is -sign(v), not 0, so a fit that
        # starts from the nominal model can move. A negative v0 is unphysical (reported as is).
        return EffectTerms(u=jnp.sign(u) * jnp.maximum(jnp.abs(u) - self.deadzone, 0.0))


class InputOffset(Effect):
    offset: Float[Array, ""] = _param()
    name = "input_offset"
    param_scales = (0.05,)
    description = "the motor sees v + v0"

    def terms(self, q, qd, u):
        return EffectTerms(u=u + self.offset)


class ArmSpring(Effect):
    stiffness: Float[Array, ""] = _param()
    rest_angle_times_stiffness: Float[Array, ""] = _param()
    name = "arm_spring"
    param_scales = (0.05, 0.05)
    description = "a spring on the arm (cable): torque -k (q1 - q1_0)"

    def terms(self, q, qd, u):
        # Linear parameterisation -k q1 + (k q1_0): well posed even when k is near zero.
        return EffectTerms(u=u, arm_torque=-self.stiffness * q[0]
                           + self.rest_angle_times_stiffness)


class PendulumInertia(Effect):
    extra_pendulum_inertia: Float[Array, ""] = _param()
    name = "pendulum_inertia"
    param_scales = (0.002,)
    description = "the q2d^2 inertia differs from the sin^2 one (thick pendulum)"

    def terms(self, q, qd, u):
        return EffectTerms(u=u, pendulum_inertia=self.extra_pendulum_inertia)


#: The built-in candidates, by name (each at its nominal, zero, parameters), in the order of
#: `EFFECT_NAMES` (`sysid_jax._model.names`, the list that the command line's help shows).
EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (CoulombArm(), CoulombPendulum(), InputDelay(), Deadzone(), InputOffset(),
              ArmSpring(), PendulumInertia())
}
if tuple(EFFECTS) != EFFECT_NAMES:  # a new effect must be named there too
    raise ImportError(f"sysid_jax._model.names.EFFECT_NAMES {EFFECT_NAMES} must list the "
                      f"built-in effects {tuple(EFFECTS)} in order.")


def get_effect(effect: "str | Effect") -> Effect:
    """An `Effect` from its name (at zero parameters), or itself."""
    if isinstance(effect, Effect):
        return effect
    if effect not in EFFECTS:
        raise ValueError(f"unknown effect {effect!r}; the built-in ones are {sorted(EFFECTS)} "
                         "(or pass an `Effect` instance of your own).")
    return EFFECTS[effect]


def with_values(effect: Effect, values) -> Effect:
    """`effect` with its parameters replaced by `values` (a sequence in field order, or a dict
    by name)."""
    names = effect.param_names
    if isinstance(values, dict):
        unknown = set(values) - set(names)
        if unknown:
            raise ValueError(f"effect {effect.name!r} has no parameters {sorted(unknown)}; "
                             f"its parameters are {list(names)}.")
        values = [values.get(n, getattr(effect, n)) for n in names]
    values = list(values)
    if len(values) != len(names):
        raise ValueError(f"effect {effect.name!r} takes {len(names)} parameter(s) {list(names)}, "
                         f"got {len(values)}.")
    return eqx.tree_at(lambda e: [getattr(e, n) for n in names], effect,
                       [_scalar(v) for v in values]) if names else effect
