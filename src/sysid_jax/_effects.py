"""Unmodelled effects: extensions of the nominal model, each a small module with its own
parameters (REFERENCE.md section 4).

An effect changes the model through one method, `terms(p, q, qd, u)`, which returns the
voltage the motor actually sees, extra generalised torques on the two joints (divided by the
motor gain k, like every parameter) and an extra pendulum inertia on the q2d^2 term. The
simulator (`sysid_jax._segments`) and the diagnosis call nothing else, so a user's own effect
is one final subclass of `Effect`:

    class Backlash(Effect):
        name = "backlash"
        param_names = ("width",)
        param_scales = (0.01,)

        def terms(self, p, q, qd, u):
            ...
            return EffectTerms(u=u_seen, arm_torque=..., pendulum_torque=0.0)

The input delay is special: it shifts the input in time, which the segment simulator does
itself (`shifts_input = True`, its one parameter is the delay in seconds).

Coulomb friction sign(w) is smoothed as tanh(w / eps); eps is a class constant reported with
the result (`COULOMB_EPS`).
"""

# No `from __future__ import annotations`: equinox must see AbstractClassVar unstringified.
import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

#: Smoothing velocity of the Coulomb friction sign [rad/s]: tanh(w / eps).
COULOMB_EPS = 0.05


class EffectTerms(NamedTuple):
    """What an effect adds: applied voltage, extra torques (/k), extra pendulum inertia (/k)."""

    u: Float[Array, ""]
    arm_torque: Float[Array, ""] = 0.0
    pendulum_torque: Float[Array, ""] = 0.0
    pendulum_inertia: Float[Array, ""] = 0.0


class Effect(eqx.Module):
    """An extension of the nominal model (abstract). Subclasses are final and stateless: their
    parameters are passed in as a vector `p` so that the fit can estimate them.

    **Class attributes:**

    - `name`: the name the diagnosis reports.
    - `param_names`: names of its parameters (in the order of `p`).
    - `param_scales`: typical magnitudes, used to scale the fit's unknowns (not bounds).
    - `shifts_input`: True only for the input delay (handled by the simulator).
    - `description`: one line for reports.
    """

    name: eqx.AbstractClassVar[str]
    param_names: eqx.AbstractClassVar[tuple[str, ...]]
    param_scales: eqx.AbstractClassVar[tuple[float, ...]]
    description: eqx.AbstractClassVar[str]
    shifts_input: ClassVar[bool] = False

    @abc.abstractmethod
    def terms(self, p: Float[Array, " k"], q: Float[Array, "2"], qd: Float[Array, "2"],
              u: Float[Array, ""]) -> EffectTerms:
        """The effect's contribution at one state, for parameters `p` and commanded voltage `u`."""


def _smooth_sign(x, eps):
    return jnp.tanh(x / eps)


class CoulombArm(Effect):
    name = "coulomb_arm"
    param_names = ("friction_arm",)
    param_scales = (0.05,)
    description = "Coulomb friction on the arm: torque -Fc sign(q1d)"

    def terms(self, p, q, qd, u):
        return EffectTerms(u=u, arm_torque=-p[0] * _smooth_sign(qd[0], COULOMB_EPS))


class CoulombPendulum(Effect):
    name = "coulomb_pendulum"
    param_names = ("friction_pendulum",)
    param_scales = (0.005,)
    description = "Coulomb friction on the pendulum: torque -Fc sign(q2d)"

    def terms(self, p, q, qd, u):
        return EffectTerms(u=u, pendulum_torque=-p[0] * _smooth_sign(qd[1], COULOMB_EPS))


class InputDelay(Effect):
    name = "input_delay"
    param_names = ("delay",)
    param_scales = (0.002,)
    description = "the motor sees v(t - tau)"
    shifts_input = True

    def terms(self, p, q, qd, u):
        return EffectTerms(u=u)  # the simulator shifts the input by p[0] seconds


class Deadzone(Effect):
    name = "deadzone"
    param_names = ("deadzone",)
    param_scales = (0.1,)
    description = "the motor sees sign(v) max(|v| - v0, 0)"

    def terms(self, p, q, qd, u):
        # Exactly the identity at v0 = 0 (the nominal model is nested); piecewise linear in v0,
        # which is all Levenberg-Marquardt needs with a held (piecewise-constant) input.
        # v0 enters without abs(): the derivative at v0 = 0 is -sign(v), not 0, so a fit that
        # starts from the nominal model can move. A negative v0 is unphysical (reported as is).
        return EffectTerms(u=jnp.sign(u) * jnp.maximum(jnp.abs(u) - p[0], 0.0))


class InputOffset(Effect):
    name = "input_offset"
    param_names = ("offset",)
    param_scales = (0.05,)
    description = "the motor sees v + v0"

    def terms(self, p, q, qd, u):
        return EffectTerms(u=u + p[0])


class ArmSpring(Effect):
    name = "arm_spring"
    param_names = ("stiffness", "rest_angle_times_stiffness")
    param_scales = (0.05, 0.05)
    description = "a spring on the arm (cable): torque -k (q1 - q1_0)"

    def terms(self, p, q, qd, u):
        # Linear parameterisation -k q1 + (k q1_0): well posed even when k is near zero.
        return EffectTerms(u=u, arm_torque=-p[0] * q[0] + p[1])


class PendulumInertia(Effect):
    name = "pendulum_inertia"
    param_names = ("extra_pendulum_inertia",)
    param_scales = (0.002,)
    description = "the q2d^2 inertia differs from the sin^2 one (thick pendulum)"

    def terms(self, p, q, qd, u):
        return EffectTerms(u=u, pendulum_inertia=p[0])


#: The built-in candidates, by name.
EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (CoulombArm(), CoulombPendulum(), InputDelay(), Deadzone(), InputOffset(),
              ArmSpring(), PendulumInertia())
}


def get_effect(effect: str | Effect) -> Effect:
    """An `Effect` from its name (or itself)."""
    if isinstance(effect, Effect):
        return effect
    if effect not in EFFECTS:
        raise ValueError(f"unknown effect {effect!r}; the built-in ones are {sorted(EFFECTS)} "
                         "(or pass an `Effect` instance of your own).")
    return EFFECTS[effect]
