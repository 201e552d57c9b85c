"""The Furuta pendulum model: six base parameters, the energy and the equations of motion.

The one source of the physics for the simulator, the energy regressor and the shooting fit.
Lab convention: q1 the arm angle, q2 the pendulum angle (0 upright) [rad]; the input v is the
motor voltage, positive v accelerating q1 positively. The six parameters are divided by the motor
gain k (torque per volt), so the input power is v * q1dot. Other conventions: `Convention`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import fastmath as fastmath
from .effects import Effect, EffectTerms, get_effect, with_values

#: Gravitational acceleration [m/s^2] used everywhere in the package.
G = 9.81

#: Names of the six base parameters, in the lab's order.
PARAM_NAMES: tuple[str, ...] = (
    "arm_inertia",
    "pendulum_inertia",
    "coupling",
    "gravity_moment",
    "arm_damping",
    "pendulum_damping",
)

#: Units of the six base parameters (k is the motor gain in N m / V).
PARAM_UNITS: tuple[str, ...] = (
    "kg m^2 / (N m/V)",
    "kg m^2 / (N m/V)",
    "kg m^2 / (N m/V)",
    "kg m / (N m/V)",
    "N m s / (N m/V)",
    "N m s / (N m/V)",
)


class FurutaParams(eqx.Module):
    """The six base parameters of the Furuta pendulum, each divided by the motor gain k.

    Every field is a JAX scalar (or an array with a common leading batch shape, for a batch of
    rigs). Construct from a vector with `FurutaParams.from_vector`, from physical quantities with
    `from_physical`, or take the QUBE-Servo 2 preset `qube_servo2()`.

    **Fields** (lab convention, q2 = 0 upright):

    - `arm_inertia`: (J_arm + m_p L_r^2) / k, multiplies 1/2 q1d^2 in the energy.
    - `pendulum_inertia`: J_p,pivot / k, multiplies 1/2 (sin^2 q2 q1d^2 + q2d^2).
    - `coupling`: m_p L_r l_c / k, multiplies cos q2 q1d q2d.
    - `gravity_moment`: m_p l_c / k, multiplies g cos q2.
    - `arm_damping`: (b_1 + k_t k_m / R_m) / k: viscous friction and back-EMF together.
    - `pendulum_damping`: b_2 / k.
    """

    arm_inertia: Float[Array, "*batch"]
    pendulum_inertia: Float[Array, "*batch"]
    coupling: Float[Array, "*batch"]
    gravity_moment: Float[Array, "*batch"]
    arm_damping: Float[Array, "*batch"]
    pendulum_damping: Float[Array, "*batch"]

    def __init__(
        self,
        arm_inertia: ArrayLike,
        pendulum_inertia: ArrayLike,
        coupling: ArrayLike,
        gravity_moment: ArrayLike,
        arm_damping: ArrayLike,
        pendulum_damping: ArrayLike,
    ):
        self.arm_inertia = jnp.asarray(arm_inertia, dtype=float)
        self.pendulum_inertia = jnp.asarray(pendulum_inertia, dtype=float)
        self.coupling = jnp.asarray(coupling, dtype=float)
        self.gravity_moment = jnp.asarray(gravity_moment, dtype=float)
        self.arm_damping = jnp.asarray(arm_damping, dtype=float)
        self.pendulum_damping = jnp.asarray(pendulum_damping, dtype=float)

    @classmethod
    def from_vector(cls, theta: Float[ArrayLike, "*batch 6"] | Sequence[float]) -> FurutaParams:
        """Build from a vector `theta` in the lab's order (`PARAM_NAMES`)."""
        theta = jnp.asarray(theta, dtype=float)
        if theta.shape[-1:] != (6,):
            raise ValueError(
                f"`theta` must have a last axis of length 6 (the parameters {PARAM_NAMES}), "
                f"got shape {theta.shape}."
            )
        return cls(*(theta[..., i] for i in range(6)))

    def to_vector(self) -> Float[Array, "*batch 6"]:
        """The parameters as a vector in the lab's order (`PARAM_NAMES`)."""
        return jnp.stack(
            [
                self.arm_inertia,
                self.pendulum_inertia,
                self.coupling,
                self.gravity_moment,
                self.arm_damping,
                self.pendulum_damping,
            ],
            axis=-1,
        )

    def as_dict(self) -> dict[str, float]:
        """Plain Python floats keyed by parameter name (for printing and JSON)."""
        vec = np.asarray(self.to_vector())
        if vec.ndim != 1:
            raise ValueError("`as_dict` needs the parameters of a single rig, not a batch.")
        return {name: float(x) for name, x in zip(PARAM_NAMES, vec)}


def energy_basis(
    q: Float[ArrayLike, "*time 2"], qd: Float[ArrayLike, "*time 2"]
) -> Float[Array, "*time 4"]:
    """The four functions of the state that the energy is linear in.

    H = theta[:4] . energy_basis(q, qd), lab convention (q2 = 0 upright).
    """
    q = jnp.asarray(q)
    qd = jnp.asarray(qd)
    c = fastmath.cos(q[..., 1])  # XLA's float64 cos is scalar on a CPU (see _fastmath)
    # sin^2 as 1 - cos^2: one transcendental per sample instead of two (they dominate the
    # energy regressor's cost on a CPU); the absolute error stays ~eps, which is what the
    # regressor column (s^2 q1d^2) sees.
    s2 = 1.0 - c * c
    w1 = qd[..., 0]
    w2 = qd[..., 1]
    return jnp.stack(
        [0.5 * w1**2, 0.5 * (s2 * w1**2 + w2**2), c * w1 * w2, G * c],
        axis=-1,
    )


def energy(
    params: FurutaParams, q: Float[ArrayLike, "*time 2"], qd: Float[ArrayLike, "*time 2"]
) -> Float[Array, "*time"]:
    """Total energy H(q, qd) divided by the motor gain, in J / (N m/V)."""
    return energy_basis(q, qd) @ params.to_vector()[:4]


def mass_and_forces(
    params: FurutaParams,
    q: Float[ArrayLike, " 2"],
    qd: Float[ArrayLike, " 2"],
    v: Float[ArrayLike, ""] | float,
    arm_torque: Float[ArrayLike, ""] | float = 0.0,
    pendulum_torque: Float[ArrayLike, ""] | float = 0.0,
    extra_pendulum_inertia: Float[ArrayLike, ""] | float = 0.0,
) -> tuple[Float[Array, "2 2"], Float[Array, " 2"]]:
    """The equations of motion as M(q) qdd = f(q, qd, v): the mass matrix and the right side.

    Extra generalised forces (divided by k) and extra q2d^2 inertia (a thick pendulum) are the
    hooks through which model extensions (`sysid_jax._model.effects`) enter.
    """
    a1, a2, a3, a4, a5, a6 = (
        params.arm_inertia,
        params.pendulum_inertia,
        params.coupling,
        params.gravity_moment,
        params.arm_damping,
        params.pendulum_damping,
    )
    s = jnp.sin(q[1])
    c = jnp.cos(q[1])
    w1, w2 = qd[0], qd[1]
    m11 = a1 + a2 * s**2
    m12 = a3 * c
    m22 = a2 + extra_pendulum_inertia
    f1 = v - a5 * w1 - 2.0 * a2 * s * c * w1 * w2 + a3 * s * w2**2 + arm_torque
    f2 = -a6 * w2 + a2 * s * c * w1**2 + a4 * G * s + pendulum_torque
    return jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])]), jnp.stack([f1, f2])


def accelerations(
    params: FurutaParams,
    q: Float[ArrayLike, " 2"],
    qd: Float[ArrayLike, " 2"],
    v: Float[ArrayLike, ""] | float,
    arm_torque: Float[ArrayLike, ""] | float = 0.0,
    pendulum_torque: Float[ArrayLike, ""] | float = 0.0,
    extra_pendulum_inertia: Float[ArrayLike, ""] | float = 0.0,
) -> Float[Array, " 2"]:
    """Joint accelerations (q1dd, q2dd) from the Euler-Lagrange equations (lab convention).

    Arguments as `mass_and_forces`.
    """
    M, f = mass_and_forces(params, q, qd, v, arm_torque, pendulum_torque, extra_pendulum_inertia)
    # The 2x2 mass matrix is symmetric positive definite for physical parameters; Cramer's rule
    # is exact and cheaper than a general solve inside the ODE right-hand side.
    m11, m12, m22 = M[0, 0], M[0, 1], M[1, 1]
    det = m11 * m22 - m12**2
    return jnp.stack([(m22 * f[0] - m12 * f[1]) / det, (m11 * f[1] - m12 * f[0]) / det])


class Model(eqx.Module):
    """The whole model the estimators fit: the six parameters, the input delay and the
    unmodelled effects, each effect owning its parameters. Final.

    One pytree, so that a fit can hold any part fixed with an `eqx.partition` mask (see
    `sysid_jax._estimate.unknowns`) and every simulator reads the physics from `vector_field`.

    **Fields:**

    - `params`: the six base parameters (`FurutaParams`, lab convention).
    - `delay`: input delay [s]: the motor sees v(t - delay).
    - `effects`: the `Effect`s the nominal model is extended with (at most one of each name).
    """

    params: FurutaParams
    delay: Float[Array, ""] = eqx.field(default=0.0, converter=lambda x: jnp.asarray(x, float))
    effects: tuple[Effect, ...] = ()

    def __check_init__(self):
        names = [e.name for e in self.effects]
        if len(set(names)) != len(names):
            raise ValueError(f"`effects` repeats an effect: {names}.")
        if any(e.shifts_input for e in self.effects):
            raise ValueError("the input delay is `Model.delay`, not an entry of `effects`.")

    def vector_field(self, x: Float[Array, " 4"], u: Float[Array, ""]) -> Float[Array, " 4"]:
        """d/dt (q1, q2, q1d, q2d) at state `x` when the (already delayed) voltage `u` is
        commanded: the effects, in order, then the Euler-Lagrange equations."""
        q, qd = x[:2], x[2:]
        u, tau1, tau2, extra = self.effect_terms(q, qd, u)
        return jnp.concatenate([qd, accelerations(self.params, q, qd, u, tau1, tau2, extra)])

    def effect_terms(self, q: Float[Array, " 2"], qd: Float[Array, " 2"],
                     u: Float[Array, ""]) -> EffectTerms:
        """The effects' sum at one state: the voltage the motor sees (each effect passes its
        `u` to the next, in order), the extra torques and the extra pendulum inertia."""
        tau1 = tau2 = extra = 0.0
        for effect in self.effects:
            terms = effect.terms(q, qd, u)
            u = terms.u
            tau1 = tau1 + terms.arm_torque
            tau2 = tau2 + terms.pendulum_torque
            extra = extra + terms.pendulum_inertia
        return EffectTerms(u, tau1, tau2, extra)

    def effect_values(self) -> dict[str, dict[str, float]]:
        """`{effect name: {parameter: value}}` (for JSON and printing)."""
        return {e.name: e.values() for e in self.effects}


def as_model(model: Model | FurutaParams, *, delay: float | None = None,
             effects: Sequence = ()) -> Model:
    """A `Model` from a `Model` or bare `FurutaParams`, with the delay and effects given.

    `effects` holds `Effect`s or names (at zero parameters) or `(name, values)` pairs; the
    name `"input_delay"` is skipped (the delay is `delay`)."""
    base = model if isinstance(model, Model) else Model(model)
    out = []
    for e in effects:
        if isinstance(e, tuple):
            e = with_values(get_effect(e[0]), e[1])
        e = get_effect(e)
        if not e.shifts_input:
            out.append(e)
    have = {e.name: e for e in base.effects}
    for e in out:
        have.setdefault(e.name, e)
    return Model(base.params, base.delay if delay is None else delay, tuple(have.values()))


class PhysicalParams(eqx.Module):
    """Physical quantities recovered from the base parameters (SI units; None where unknown).
    Final."""

    motor_gain: float
    arm_inertia_total: float
    pendulum_inertia_pivot: float
    pendulum_mass_times_com: float
    pendulum_mass_arm_com: float
    pendulum_damping: float
    arm_damping_total: float
    arm_length: float | None
    arm_viscous_friction: float | None
    pendulum_mass: float | None
    pendulum_com: float | None
    pendulum_length: float | None = None
    arm_inertia_own: float | None = None

    def as_dict(self) -> dict[str, float | None]:
        """The quantities keyed by name, in field order (for printing and JSON)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def from_physical(
    *,
    pendulum_mass: float,
    arm_length: float,
    pendulum_length: float,
    arm_inertia: float,
    kt: float,
    km: float,
    Rm: float,
    pendulum_com: float | None = None,
    pendulum_inertia: float | None = None,
    arm_viscous_friction: float = 0.0,
    pendulum_viscous_friction: float = 0.0,
) -> FurutaParams:
    """Base parameters from physical quantities (SI units), voltage-driven DC motor.

    The motor gain is k = kt / Rm (torque per volt at stall); back-EMF adds km to the arm damping.

    **Arguments:**

    - `pendulum_mass`: m_p [kg].
    - `arm_length`: L_r, motor axis to pendulum pivot [m].
    - `pendulum_length`: L_p [m]; with the defaults below the pendulum is a uniform rod.
    - `arm_inertia`: J_arm, the arm alone about the motor axis [kg m^2].
    - `kt`, `km`, `Rm`: torque constant [N m/A], back-EMF constant [V s/rad], resistance [ohm].
    - `pendulum_com`: l_c, pivot to centre of mass [m]; default L_p / 2.
    - `pendulum_inertia`: J_p about the pivot [kg m^2]; default m_p L_p^2 / 3.
    - `arm_viscous_friction`, `pendulum_viscous_friction`: b_1, b_2 [N m s/rad].
    """
    for name, value in (("pendulum_mass", pendulum_mass), ("arm_length", arm_length),
                        ("pendulum_length", pendulum_length), ("kt", kt), ("Rm", Rm)):
        if not value > 0:
            raise ValueError(f"`{name}` must be positive, got {value}.")
    lc = pendulum_length / 2 if pendulum_com is None else pendulum_com
    jp = pendulum_mass * pendulum_length**2 / 3 if pendulum_inertia is None else pendulum_inertia
    k = kt / Rm
    return FurutaParams(
        arm_inertia=(arm_inertia + pendulum_mass * arm_length**2) / k,
        pendulum_inertia=jp / k,
        coupling=pendulum_mass * arm_length * lc / k,
        gravity_moment=pendulum_mass * lc / k,
        arm_damping=arm_viscous_friction / k + km,
        pendulum_damping=pendulum_viscous_friction / k,
    )


def to_physical(
    params: FurutaParams,
    *,
    kt: float,
    Rm: float,
    km: float | None = None,
) -> PhysicalParams:
    """Physical quantities that the base parameters determine, given the motor constants.

    With kt and Rm the gain k = kt/Rm undoes the scaling. The arm length follows from
    coupling / gravity_moment; with km the arm's viscous friction separates from back-EMF
    (without current measurement the data cannot do this on its own). The pendulum mass and
    centre of mass separate only for a uniform rod (J_p = m_p L_p^2/3 = 4/3 m_p l_c^2); they are
    reported under that assumption, and with them the pendulum's length (2 l_c) and the arm's
    own inertia (the total less m_p L_r^2). The arm's mass never enters the dynamics (only its
    inertia does).
    """
    p = params.as_dict()
    k = kt / Rm
    lr = p["coupling"] / p["gravity_moment"] if p["gravity_moment"] != 0 else None
    # Uniform rod: J_p = 4/3 m l_c^2 and m l_c known, so l_c = 3/4 J_p / (m l_c).
    mlc = p["gravity_moment"] * k
    jp = p["pendulum_inertia"] * k
    lc = 0.75 * jp / mlc if mlc > 0 else None
    return PhysicalParams(
        motor_gain=k,
        arm_inertia_total=p["arm_inertia"] * k,
        pendulum_inertia_pivot=jp,
        pendulum_mass_times_com=mlc,
        pendulum_mass_arm_com=p["coupling"] * k,
        pendulum_damping=p["pendulum_damping"] * k,
        arm_damping_total=p["arm_damping"] * k,
        arm_length=lr,
        arm_viscous_friction=None if km is None else (p["arm_damping"] - km) * k,
        pendulum_mass=None if lc is None else mlc / lc,
        pendulum_com=lc,
        pendulum_length=None if lc is None else 2 * lc,
        # the arm alone: the total less the pendulum's mass at the arm's tip
        arm_inertia_own=None if lc is None or lr is None else
        p["arm_inertia"] * k - mlc / lc * lr**2,
    )


def qube_servo2() -> FurutaParams:
    """Nominal QUBE-Servo 2 parameters (lab convention), from Quanser's published values.

    Rm 8.4 ohm, kt = km 0.042; arm 0.095 kg, 0.085 m (J about its pivot m L^2 / 12 as in
    Quanser's workbook); pendulum 0.024 kg, 0.129 m, a uniform rod pivoting at its end.
    Published damping values disagree by more than 10x between sources, so the viscous friction
    here (arm 5e-4, pendulum 3e-5 N m s/rad) is a plausible placeholder, not a measured value.
    """
    return from_physical(
        pendulum_mass=0.024,
        arm_length=0.085,
        pendulum_length=0.129,
        arm_inertia=0.095 * 0.085**2 / 12,
        kt=0.042,
        km=0.042,
        Rm=8.4,
        arm_viscous_friction=5e-4,
        pendulum_viscous_friction=3e-5,
    )
