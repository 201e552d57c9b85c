"""Twins with an effect OUTSIDE the built-in library: what the diagnosis's discovery is
checked on.

Each effect is a final `Effect` (scalar fields are its parameters, zero is the nominal model;
torques divided by the motor gain, i.e. V-equivalent). `outside_data` simulates the QUBE-Servo
2 preset with one of them exactly like `sysid_jax.datasets.withheld_data` (10 s at 1 kHz, 2048
counts/rev with a random sub-count offset, angles and input only), so at `scale=0` it returns
the nominal twin of `withheld_data(None, seed=seed, kind=input)` sample for sample. A seed varies
what a real rig would: the input's frequencies (swing) or phases (multisine), the encoder
offsets and, for cogging, the phase of the ripple against the encoder's zero.

`TRUTH` is what the benchmark scores against: the joint the effect acts on and the variable
it depends on (one of "q1", "q2", "q1d", "q2d", "v").

Calibration (`OUTSIDE_MAGNITUDE`), measured 2026-12-16 on 2 shared x86_64 cores with the
diagnosis's own numbers (`calibrate`: a whole `diagnose(data)`, default settings). R is the
*fitted* nominal model's held-out k-step MSE over the noise-floor MSE, pooled over the joints
(the noise floor, a perfect model's k-step RMS, is 1.2-1.5 mrad on these twins, i.e. about half
an encoder count); "left" is R after the library's verdict, 1 + (R - 1)(1 - reduction): what
the discovery has to explain. The aim was R ~ 3 (gap 2x the floor), like
`REFERENCE_MAGNITUDE`, but several outside effects are largely absorbed by a library candidate
together with the refitted six parameters, so where that happens the magnitude is set so that
"left" stays >= ~2.5 on the weaker input, and the nominal R is larger (bold: the reference
magnitude; "fails": the best candidate, not selected):

| effect | magnitude | input, seed | R | verdict (reduction) | left |
|---|---|---|---|---|---|
| cogging | 0.05 | swing 0 | 13.1 | deadzone (0.11) | 11.8 |
| cogging | 0.05 | multisine 0 | 25.0 | input_offset (0.45) | 14.2 |
| cogging | 0.025 | swing 0 | 2.87 | - | 2.87 |
| cogging | 0.025 | multisine 0 | 6.26 | input_offset (0.39) | 4.2 |
| **cogging** | **0.03** | swing 0 | 5.10 | - | 5.1 |
| **cogging** | **0.03** | multisine 0 | 9.89 | input_offset (0.39) | 6.4 |
| amplifier_saturation | 0.08 | swing 0 | 9.40 | deadzone (0.98) | 1.17 |
| amplifier_saturation | 0.08 | multisine 0 | 17.0 | deadzone (0.62) | 7.1 |
| **amplifier_saturation** | **0.05** | multisine 0 | 7.84 | deadzone (0.61) | 3.65 |
| **amplifier_saturation** | **0.05** | multisine 1 | 6.71 | - (deadzone 0.46 fails) | 6.7 |
| arm_drag | 0.0003 | swing 0 | 6.62 | coulomb_arm (0.77) | 2.3 |
| arm_drag | 0.0003 | multisine 0 | 1.44 | coulomb_arm (1.0) | 1.0 |
| **arm_drag** | **0.0012** | swing 0 | 157 | coulomb_arm (0.85) | 25 |
| **arm_drag** | **0.0012** | multisine 0 | 14.1 | coulomb_arm, input_offset (0.76) | 4.2 |
| arm_stribeck | 0.2 | swing 0 | 7.47 | - | 7.5 |
| arm_stribeck | 0.2 | multisine 0 | 3.93 | - | 3.9 |
| arm_stribeck | 0.2 | swing 1 | 2.74 | - | 2.7 |
| arm_stribeck | 0.2 | multisine 1 | 47.2 | coulomb_arm (0.78) | 11.1 |
| **arm_stribeck** | **0.25** | swing 1 | 5.60 | - (coulomb_arm 0.27 fails) | 5.6 |
| **arm_stribeck** | **0.25** | multisine 1 | 88.1 | coulomb_arm (0.79) | 19.5 |
| pendulum_drag | 0.00015 | swing 0 | 6.07 | coulomb_pendulum (0.88) | 1.6 |
| pendulum_drag | 0.00015 | multisine 0 | 1.17 | coulomb_pendulum (1.0) | 1.0 |
| **pendulum_drag** | **0.0006** | swing 0 | 61.8 | pendulum_inertia (0.13) | 54 |
| **pendulum_drag** | **0.0006** | multisine 0 | 6.35 | coulomb_pendulum (0.69) | 2.7 |
| cable_torque | 0.00025 | multisine 0 | 64.2 | arm_spring (0.97) | 3.0 |
| cable_torque | 0.00025 | multisine 1 | 4.58 | arm_spring (0.90) | 1.35 |
| cable_torque | 0.0005 | swing 0 | 10192 | - | 10192 |
| cable_torque | 0.0005 | multisine 0 | 278 | arm_spring (0.965) | 10.7 |
| cable_torque | 0.0005 | multisine 1 | 10.7 | arm_spring (0.958) | 1.40 |
| **cable_torque** | **0.001** | multisine 0 | 1171 | arm_spring (0.957) | 51 |
| **cable_torque** | **0.001** | multisine 1 | 56.0 | arm_spring (0.929) | 4.9 |

What the table says about the library:

- Quadratic drag is mostly absorbed by Coulomb friction plus the refitted viscous damping
  (c w|w| ~ a sign(w) + b w over the speeds reached): 69-100 % of the gap. Only a large drag
  leaves a residual (on the pendulum, a swing's fast swings make it a pendulum_inertia-like
  error instead).
- The amplifier's compression above 2.5 V is taken for a deadzone (with the refitted gain): on
  the swing input, which is itself clipped at 4 V (nearly bang-bang), 98 %, so no remainder is
  left to discover; the benchmark runs it on multisine inputs only (`BENCH_INPUTS`). The
  deadzone the fit takes there is negative (-0.037 V on multisine seed 0: with a lower gain,
  it restores the small voltages); once the diagnosis bounds deadzone >= 0 (issue 14, item
  3), this deadzone is not selectable and the whole gap is left to the discovery.
- A cubic cable torque is 90-97 % a linear spring (arm_spring) over the arm's range. On the
  swing input the arm goes through two turns, q1^3 grows a hundredfold and the nominal
  model is off by 100x the floor in RMS (R ~ 10^4 at 0.0005, nothing selected): multisine
  only. Between multisine seeds the arm's range alone changes R twentyfold.
- Stribeck friction and cogging are the cleanest outside effects: no candidate passes in most
  cases (Coulomb friction takes 78 % of a strong Stribeck case; an input offset ~40 % of cogging
  on multisine, where the arm dwells near a few angles).
- Input and seed matter by up to 10x (the swing drives the arm faster and farther; the
  multisine's phases set how often the arm creeps), so one magnitude serves both inputs only
  roughly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import sysid_jax as sj
from sysid_jax._model.effects import COULOMB_EPS
from sysid_jax._simulate.withheld import COUNTS_PER_REV, _input
from sysid_jax.effects import Effect, EffectTerms


def _param():
    return eqx.field(default=0.0, converter=lambda x: jnp.asarray(x, dtype=float))


class Cogging(Effect):
    """Cogging of the motor: arm torque a_s sin(N q1) + a_c cos(N q1), N = 8 per turn.

    Two amplitudes rather than amplitude and phase: linear in its parameters, zero at zero,
    and every leaf a scalar parameter (as `Model` requires)."""

    cogging_sin: Float[Array, ""] = _param()
    cogging_cos: Float[Array, ""] = _param()
    PER_TURN: ClassVar[int] = 8
    name = "cogging"
    param_scales = (0.02, 0.02)
    description = "cogging: arm torque a_s sin(8 q1) + a_c cos(8 q1)"

    def terms(self, q, qd, u):
        angle = self.PER_TURN * q[0]
        return EffectTerms(u=u, arm_torque=self.cogging_sin * jnp.sin(angle)
                           + self.cogging_cos * jnp.cos(angle))


class AmplifierSaturation(Effect):
    """The amplifier's gain drops by `compression` above |v| = VSAT: the motor sees
    v - a (v - clip(v, -VSAT, VSAT)); a = 1 is a hard clip at VSAT (below the inputs'
    peaks: the swing input is clipped at 4 V, the multisine peaks at 3-4.5 V)."""

    compression: Float[Array, ""] = _param()
    VSAT: ClassVar[float] = 2.5
    name = "amplifier_saturation"
    param_scales = (0.2,)
    description = "the motor sees v - a (v - clip(v, -2.5, 2.5)) (amplifier saturation)"

    def terms(self, q, qd, u):
        return EffectTerms(u=u - self.compression * (u - jnp.clip(u, -self.VSAT, self.VSAT)))


class ArmDrag(Effect):
    """Quadratic (aerodynamic) drag on the arm: torque -c q1d |q1d|."""

    drag_arm: Float[Array, ""] = _param()
    name = "arm_drag"
    param_scales = (0.001,)
    description = "quadratic drag on the arm: torque -c q1d |q1d|"

    def terms(self, q, qd, u):
        return EffectTerms(u=u, arm_torque=-self.drag_arm * qd[0] * jnp.abs(qd[0]))


class ArmStribeck(Effect):
    """Stribeck friction on the arm: static friction above the Coulomb level that fades with
    speed, torque -Fs exp(-(q1d / VS)^2) tanh(q1d / eps), VS = 1 rad/s (eps the library's
    Coulomb smoothing, `COULOMB_EPS`)."""

    stribeck_arm: Float[Array, ""] = _param()
    VS: ClassVar[float] = 1.0
    name = "arm_stribeck"
    param_scales = (0.05,)
    description = "Stribeck friction on the arm: torque -Fs exp(-(q1d/1)^2) sign(q1d)"

    def terms(self, q, qd, u):
        w = qd[0]
        return EffectTerms(u=u, arm_torque=-self.stribeck_arm * jnp.exp(-((w / self.VS) ** 2))
                           * jnp.tanh(w / COULOMB_EPS))


class PendulumDrag(Effect):
    """Quadratic (aerodynamic) drag on the pendulum: torque -c q2d |q2d|."""

    drag_pendulum: Float[Array, ""] = _param()
    name = "pendulum_drag"
    param_scales = (0.0001,)
    description = "quadratic drag on the pendulum: torque -c q2d |q2d|"

    def terms(self, q, qd, u):
        return EffectTerms(u=u, pendulum_torque=-self.drag_pendulum * qd[1] * jnp.abs(qd[1]))


class CableTorque(Effect):
    """A cable that stiffens as it winds up: arm torque -c q1^3."""

    cable: Float[Array, ""] = _param()
    name = "cable_torque"
    param_scales = (0.005,)
    description = "a stiffening cable on the arm: torque -c q1^3"

    def terms(self, q, qd, u):
        return EffectTerms(u=u, arm_torque=-self.cable * q[0] ** 3)


@dataclass(frozen=True)
class Truth:
    """What a discovery should report for an effect: its joint and the variable it depends
    on."""

    joint: str
    feature: str


TRUTH: dict[str, Truth] = {
    "cogging": Truth("arm", "q1"),
    "amplifier_saturation": Truth("arm", "v"),
    "arm_drag": Truth("arm", "q1d"),
    "arm_stribeck": Truth("arm", "q1d"),
    "pendulum_drag": Truth("pendulum", "q2d"),
    "cable_torque": Truth("arm", "q1"),
}

#: Reference magnitude of each outside effect (its one size; see `outside_effect`): cogging's
#: amplitude [V-eq.], the saturation's compression a [-], the drags' c [V-eq. s^2/rad^2],
#: the Stribeck excess Fs [V-eq.], the cable's c [V-eq./rad^3]. Calibrated to R ~ 3 (module
#: doc).
OUTSIDE_MAGNITUDE: dict[str, float] = {
    "cogging": 0.03,
    "amplifier_saturation": 0.05,
    "arm_drag": 0.0012,
    "arm_stribeck": 0.25,
    "pendulum_drag": 0.0006,
    "cable_torque": 0.001,
}

#: The inputs each effect is benchmarked on (module doc): the swing input is itself clipped at
#: 4 V, so it shows an amplifier's clipping only as a smaller gain (a deadzone with the
#: refitted parameters absorbs it), and it drives the arm through several turns, where a
#: cubic cable torque grows a hundredfold.
BENCH_INPUTS: dict[str, tuple[str, ...]] = {
    name: ("multisine",) if name in ("amplifier_saturation", "cable_torque")
    else ("swing", "multisine") for name in OUTSIDE_MAGNITUDE}

def outside_effect(kind: str, magnitude: float, rng: np.random.Generator) -> Effect:
    """The effect `kind` at `magnitude` (cogging's phase drawn from `rng`)."""
    if kind == "cogging":
        phase = rng.uniform(0, 2 * np.pi)
        return Cogging(magnitude * np.cos(phase), magnitude * np.sin(phase))
    classes = {c.name: c for c in (AmplifierSaturation, ArmDrag, ArmStribeck, PendulumDrag,
                                   CableTorque)}
    if kind not in classes:
        raise ValueError(f"unknown outside effect {kind!r}; the outside effects are "
                         f"{sorted(OUTSIDE_MAGNITUDE)}.")
    return classes[kind](magnitude)


def outside_data(kind: str, *, seed: int = 0, scale: float = 1.0, input: str = "swing",
                 seconds: float = 10.0, rate: float = 1000.0) -> sj.Trajectory:
    """Angles-only, quantised data of the QUBE-Servo 2 preset with the outside effect `kind`
    at `scale` times its reference magnitude, shaped like `sysid_jax.datasets.withheld_data`.

    Needs `jax_enable_x64` (like `withheld_data`).

    **Arguments:**

    - `kind`: a key of `OUTSIDE_MAGNITUDE`.
    - `seed`: of the input's frequencies or phases, the encoder offsets and (cogging) the
      ripple's phase.
    - `scale`: multiplies the reference magnitude (0: the nominal twin).
    - `input`: "swing" (saturated two-sine) or "multisine".
    - `seconds`, `rate`: duration [s] and sample rate [Hz].

    **Returns:** a `Trajectory` of quantised angles and the input (no velocities).
    """
    if kind not in OUTSIDE_MAGNITUDE:
        raise ValueError(f"unknown outside effect {kind!r}; the outside effects are "
                         f"{sorted(OUTSIDE_MAGNITUDE)}.")
    # The same draws, in the same order, as `withheld_data`; the effect's own draws come from
    # a separate stream so that scale 0 reproduces the nominal twin exactly.
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    v = _input(input, t, rng)
    effect = outside_effect(kind, OUTSIDE_MAGNITUDE[kind] * scale,
                            np.random.default_rng([seed, 1]))
    traj = sj.simulate(sj.qube_servo2(), t, v, effects=[effect])
    step = 2 * np.pi / COUNTS_PER_REV
    q = sj.quantise(traj.q, step, offset=rng.uniform(0, step, size=2))
    return sj.Trajectory(traj.t, q, traj.v)


def nominal_ratio(data: sj.Trajectory) -> tuple[float, float]:
    """The diagnosis's first steps only (split, nominal shooting fit, noise floor; no
    candidates): the nominal model's held-out k-step MSE and the noise-floor MSE [rad^2],
    pooled over the joints, exactly as `diagnose` measures them with its defaults."""
    from sysid_jax._judge import diagnose as dg

    horizon, observe, holdout = 0.2, 0.05, 1 / 3
    inputs = dg._check_inputs(data, None, holdout, None)
    split = dg._split(inputs.trajs, holdout)
    bench = dg._bench(inputs.trajs, split.held, horizon, observe)
    refit = dg.Refit(split.fit, inputs.candidates, 0.25)
    nominal = dg._fit_nominal(refit, bench, inputs.candidates, None)
    floor = dg._noise_floor(nominal.fit.model, split.held, bench.windows, bench.zoh, horizon,
                            observe, bench.margin)
    return float(np.mean(nominal.err**2)), floor


def calibrate(kind: str | None, *, seed: int = 0, scale: float = 1.0,
              input: str = "swing") -> dict:
    """One calibration measurement: the diagnosis's nominal held-out k-step MSE over its noise
    floor (R, pooled over joints and per joint), and the library candidate of the first
    round with the largest gap reduction. `kind` None: the nominal twin."""
    import time

    from sysid_jax._judge.diagnose import diagnose

    data = (outside_data(kind, seed=seed, scale=scale, input=input) if kind else
            sj.datasets.withheld_data(None, seed=seed, kind=input))
    t0 = time.perf_counter()
    d = diagnose(data)
    rms = np.array([d.nominal["kstep_rms_rad"][j] for j in ("arm", "pendulum")])
    floor = d.nominal["noise_floor_kstep_rms_rad"]
    best = max(d.effects, key=lambda r: r["reduction"])
    return {"effect": kind, "input": input, "seed": seed, "scale": scale,
            "R": float(np.mean(rms**2) / floor**2),
            "R_per_joint": [float(x) for x in rms**2 / floor**2],
            "nominal_kstep_rms_rad": [float(x) for x in rms], "floor_kstep_rms_rad": floor,
            "verdict": d.verdict, "final_reduction": d.final["reduction"],
            "final_effects": d.final["effects"],
            "best_candidate": best["name"], "best_reduction": best["reduction"],
            "seconds": round(time.perf_counter() - t0, 1)}


if __name__ == "__main__":
    # python benchmarks/outside.py KIND[,KIND...] [SCALE [SEEDS]]: calibration lines (JSON),
    # seeds (default 0,1) of both inputs; KIND "none" is the nominal twin.
    import json
    import sys

    import jax

    jax.config.update("jax_enable_x64", True)
    scale = float(sys.argv[2]) if len(sys.argv) > 2 else 1.0
    seeds = [int(s) for s in sys.argv[3].split(",")] if len(sys.argv) > 3 else [0, 1]
    for kind in sys.argv[1].split(","):
        for input in BENCH_INPUTS.get(kind, ("swing", "multisine")):
            for seed in seeds:
                print(json.dumps(calibrate(None if kind == "none" else kind, seed=seed,
                                           scale=scale, input=input)), flush=True)
