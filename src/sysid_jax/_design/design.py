"""Experiment design: the input that makes the model's quantities best determined, within the
rig's limits (optimal design by autodiff through the simulator).

**The input** is smooth by construction: a sum of K harmonics of the record's base frequency
1/T up to `bandwidth` [Hz], squashed into the voltage limit,

    v(t) = limit * tanh(s(t)),    s(t) = sum_k a_k cos(2 pi k t / T) + b_k sin(2 pi k t / T),

so the voltage limit holds for every choice of the 2K coefficients, and a large s gives a
smoothed switching (bang-bang) input. The rig plays it held at its sample rate.

**The criterion.** For the trajectory (shooting) fit it is built from the information of the
six parameters (and, when asked, the delay and named effects), with the initial state
profiled out, under the encoders' quantisation noise (`sysid_jax._design.information`). For
the energy fit it is built from the covariance of the fit's own estimate, linearised in the
rounding errors by autodiff through the fit (`sysid_jax._design.energy_information`). Three
kinds:

- "worst" (the default): minus the log of the power mean (exponent 4) of the relative
  variances, a smooth version of the least determined parameter's variance;
- "A": the same with the plain mean (A-optimal, on relative variances);
- "D": the log-determinant (D-optimal: the volume of the confidence ellipsoid; unit-free).

With both fits the objective is the sum of each one's criterion, in units of log(1 /
relative std). Why not D by default: it trades the least determined parameter (the pendulum
damping here) for the volume, and the energy fit's scatter, which the information does not
describe, pays for it; measured in `benchmarks/bench_design.py` and `docs/notes.md`.

**Constraints** that the parameterisation does not hold by itself (the arm's range, no full
pendulum turns, a slew rate) are quadratic penalties on their excess over a margin inside the
limit, evaluated on the solve's simulation (the energy term's grid when there is one, it is
the finer). After each solve the input is checked in the
adaptive, exact-switching simulator (`sysid_jax.simulate`); a violation multiplies the
penalty weight by ten and the solve goes on from where it stopped (at most `rounds` times).

**The solve** is optimistix's BFGS on the 2K coefficients. The criterion and its gradient
(reverse mode through the forward-mode Jacobian, and through the energy fit's reverse-mode
one) are evaluated on coarser grids than the rig's (`design_rate`, `energy_rate`: 125 and
250 Hz by default): the input is smooth, the information per sample nearly the same, and a
solve step costs about half what it does at 250 Hz and 1 kHz. The final input, its
predictions and its check are at the rig's rate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

from .._model.effects import get_effect
from .._model.model import FurutaParams, Model, as_model
from .._simulate.segments import simulate_segment
from .._simulate.simulate import simulate
from .energy_information import energy_estimate, energy_map
from .information import (
    COUNTS_PER_REV,
    angle_jacobian,
    angle_jacobian_jit,
    default_free,
    information,
    offset_covariance,
    quantisation_sigma,
    quantised_covariance,
    record_segment,
    setting,
    std_from,
    std_from_covariance,
    steps_of,
)

#: Rest, hanging (lab convention).
REST = (0.0, math.pi, 0.0, 0.0)
#: The design simulation's solver: Tsit5 with loops that reverse mode can differentiate.
_SOLVER = diffrax.Tsit5(scan_kind="bounded")


@dataclass(frozen=True)
class Limits:
    """What the rig allows.

    **Fields:**

    - `voltage`: the largest |v| [V].
    - `arm_range`: the largest |q1| [rad] from the start (a cable, an end stop).
    - `full_turns`: whether the pendulum may swing over the top (False keeps it within
      `turn_margin` of a half turn from hanging).
    - `slew`: the largest |dv/dt| [V/s], or None.
    - `margin`: the share of each limit the design aims inside it (0.93: 7 % to spare for
      the solve's coarser grid and what the design's model gets wrong); `turn_margin`: the
      share of a half turn the pendulum may swing without `full_turns`.
    """

    voltage: float
    arm_range: float
    full_turns: bool = True
    slew: float | None = None
    margin: float = 0.93
    turn_margin: float = 0.9

    def __post_init__(self):
        if not (np.isfinite(self.voltage) and self.voltage > 0):
            raise ValueError(f"`limits.voltage` must be a positive voltage, got {self.voltage!r}.")
        if not (np.isfinite(self.arm_range) and self.arm_range > 0):
            raise ValueError(f"`limits.arm_range` must be a positive angle [rad], got "
                             f"{self.arm_range!r}.")
        if self.slew is not None and not self.slew > 0:
            raise ValueError(f"`limits.slew` must be a positive rate [V/s] or None, got "
                             f"{self.slew!r}.")
        if not 0 < self.margin <= 1:
            raise ValueError(f"`limits.margin` must be in (0, 1], got {self.margin!r}.")

    def violations(self, t: np.ndarray, q: np.ndarray, v: np.ndarray) -> list[str]:
        """What a simulated record (lab angles `q`, input `v`) breaks, in words."""
        out = []
        arm = float(np.max(np.abs(q[:, 0] - q[0, 0])))
        if arm > self.arm_range:
            out.append(f"the arm reaches {arm:.3f} rad, beyond the range {self.arm_range:g}")
        if not self.full_turns:
            swing = float(np.max(np.abs(q[:, 1] - math.pi)))
            if swing >= math.pi:
                out.append("the pendulum swings over the top")
        if float(np.max(np.abs(v))) > self.voltage * (1 + 1e-9):
            out.append(f"the input reaches {np.max(np.abs(v)):.3f} V, beyond {self.voltage:g}")
        if self.slew is not None and len(t) > 1:
            rate = float(np.max(np.abs(np.diff(v) / np.diff(t))))
            if rate > self.slew * (1 + 1e-9):
                out.append(f"the input slews at {rate:.4g} V/s, beyond {self.slew:g}")
        return out


class DesignError(ValueError):
    """No input within the limits was found (the message says which limit and what to try)."""


@dataclass(frozen=True)
class Design:
    """A designed excitation.

    **Fields:**

    - `t`, `v`: sample times [s] and the input [V], to be played held.
    - `names`: the quantities the design is for; `std`: their expected standard deviation
      (physical units) for a trajectory fit at the rig's rate under the encoders' rounding
      (`predict`); `std_white`: the Cramer-Rao bound under white noise of the same
      variance; `energy_std`: the energy fit's six (None when not asked); `information`:
      the white-noise information (z units: log parameters, delay samples, effect scales).
    - `q`: the angles of the check simulation (lab convention), within the limits.
    - `criterion`: the objective reached (the sum over the fits of their criterion, in log(1
      / relative std), on the solve's grids); `start_criterion`: the start's.
    - `seconds_taken`: the design's wall time [s]; `steps`: BFGS steps in all; `rounds`:
      penalty rounds; `coefficients`: the harmonics' (a, b), with `frequencies` [Hz].
    """

    t: np.ndarray
    v: np.ndarray
    names: tuple[str, ...]
    std: np.ndarray
    std_white: np.ndarray
    energy_std: np.ndarray | None
    information: np.ndarray
    q: np.ndarray
    criterion: float
    start_criterion: float
    seconds_taken: float
    steps: int
    rounds: int
    frequencies: np.ndarray
    coefficients: np.ndarray
    limits: Limits
    counts: int
    model: Model = field(repr=False)

    def std_table(self) -> dict[str, float]:
        return dict(zip(self.names, map(float, self.std), strict=True))


def _basis(t: np.ndarray, freqs: np.ndarray) -> np.ndarray:
    arg = 2 * np.pi * t[:, None] * freqs[None, :]
    return np.concatenate([np.cos(arg), np.sin(arg)], axis=1)


def _penalty(q, v, rate, limits: Limits):
    """Mean squared relative excess of each soft limit over the record."""
    relu2 = lambda x: jnp.mean(jnp.maximum(x, 0.0) ** 2)  # noqa: E731
    arm = relu2(jnp.abs(q[:, 0] - q[0, 0]) / (limits.margin * limits.arm_range) - 1.0)
    out = arm
    if not limits.full_turns:
        out = out + relu2(jnp.abs(q[:, 1] - math.pi) / (limits.turn_margin * math.pi) - 1.0)
    if limits.slew is not None:
        out = out + relu2(jnp.abs(jnp.diff(v)) * rate / (limits.margin * limits.slew) - 1.0)
    return out


#: The power of the relative variances in the "worst" criterion's mean.
WORST_POWER = 4.0


def _log_precision(var, kind: str):
    """Minus half the log of a power mean of relative variances `var`: the mean ("A") or
    the mean of their `WORST_POWER`-th powers ("worst"), in units of log(1 / std)."""
    if kind == "A":
        return -0.5 * jnp.log(jnp.mean(var))
    p = WORST_POWER
    return -0.5 * jnp.log(jnp.mean((var / jnp.max(var)) ** p)) / p - 0.5 * jnp.log(jnp.max(var))


def _energy_term(model: Model, seconds, rate, limits, freqs, kind: str):
    """(The energy fit's criterion, the limits' penalty) as functions of the coefficients on
    a grid at `rate`: the criterion (`kind`, module doc) from the fit's covariance
    relative to the parameters under white rounding noise (whose scale only shifts it)."""
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    Phi = jnp.asarray(_basis(t, freqs))
    tj = jnp.asarray(t)
    _, margin, substeps, delayed = setting(model, rate, [])
    theta0 = model.params.to_vector()
    x0 = jnp.asarray(REST)

    def value(w):
        v = limits.voltage * jnp.tanh(Phi @ w)
        q = simulate_segment(model, x0, record_segment(tj, v, margin), margin=margin,
                             delayed=delayed, substeps=substeps, solver=_SOLVER)[:, :2]
        G = jax.jacrev(lambda qm: energy_estimate(t, v)(qm) / theta0)(q).reshape(6, -1)
        pen = _penalty(q, v, rate, limits)
        if kind == "D":
            return -jnp.linalg.slogdet(G @ G.T)[1] / 12.0, pen
        return _log_precision(jnp.sum(G**2, axis=1), kind), pen

    return value


def _problem(model: Model, free, seconds, rate, limits, freqs, counts):
    """w -> (log-determinant of the information per quantity, the limits' penalty, the
    information, the states) on a grid at `rate`."""
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    Phi = jnp.asarray(_basis(t, freqs))
    tj = jnp.asarray(t)
    unk, margin, substeps, delayed = setting(model, rate, free)
    sigma = quantisation_sigma(counts)
    x0 = jnp.asarray(REST)

    def evaluate(w):
        v = limits.voltage * jnp.tanh(Phi @ w)
        states, J = angle_jacobian(unk, tj, v, x0, margin=margin, substeps=substeps,
                                   delayed=delayed, solver=_SOLVER)
        F = information(J, sigma, unk.size)
        _, logdet = jnp.linalg.slogdet(F)
        return logdet / unk.size, _penalty(states[:, :2], v, rate, limits), F, states

    return evaluate


def design_excitation(
    model: Model | FurutaParams,
    seconds: float,
    rate: float,
    limits: Limits,
    *,
    effects: Sequence[str] = (),
    delay: bool = False,
    counts: int = COUNTS_PER_REV,
    bandwidth: float = 4.0,
    design_rate: float = 125.0,
    energy_rate: float = 250.0,
    max_steps: int = 150,
    rounds: int = 3,
    seed: int = 0,
    fits: Sequence[str] = ("shooting", "energy"),
    criterion: str = "worst",
    progress: Callable[[str], None] | None = None,
) -> Design:
    """An input maximising the design criterion for `model` within `limits` (module doc).

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `model`: the rig's model (a `Model` or `FurutaParams`, lab convention), e.g. a fit's or
      `qube_servo2()`; the design is local to it.
    - `seconds`, `rate`: the record's duration [s] and sample rate [Hz].
    - `limits`: a `Limits`.
    - `effects`: names of effects (`sysid_jax.EFFECTS`) whose parameters join the criterion
      (at the model's values, zero if it lacks them), e.g. ("coulomb_arm", "deadzone") for an
      input that tells the two apart.
    - `delay`: include the input delay.
    - `counts`: encoder counts per turn (the noise).
    - `bandwidth`: the highest harmonic [Hz]; `design_rate`, `energy_rate`: the grids [Hz]
      of the solve's trajectory and energy-fit terms (at most `rate`; the final predictions
      are at `rate`).
    - `max_steps`: BFGS steps per round; `rounds`: most penalty rounds; `seed`: of the start.
    - `fits`: the estimators the input is designed for: "shooting" (the information: the
      efficient estimate's bound) and "energy" (the energy fit's own scatter,
      `sysid_jax._design.energy_information`); with both, the objective is the sum.
    - `criterion`: "worst" (a power mean of the relative variances that the least
      determined parameter dominates), "A" (their mean) or "D" (the log-determinant: the
      D-optimal design), module doc.
    - `progress`: called with a line of text per round.

    **Returns:** a `Design`. Raises `DesignError` when the limits still fail after `rounds`.
    """
    began = time.perf_counter()
    say = progress or (lambda s: None)
    if not (seconds > 0 and rate > 0):
        raise ValueError(f"`seconds` and `rate` must be positive, got {seconds!r} and {rate!r}.")
    if not isinstance(limits, Limits):
        raise TypeError(f"`limits` must be a sysid_jax.Limits, got {type(limits).__name__}.")
    if int(round(seconds * rate)) < 10:
        raise ValueError(f"{seconds:g} s at {rate:g} Hz is under 10 samples; nothing to design.")
    model = as_model(model, effects=[get_effect(e) for e in effects])
    free = default_free(model, effects, delay)
    n_harm = int(math.floor(bandwidth * seconds + 1e-9))
    if n_harm < 2:
        raise ValueError(f"`bandwidth` {bandwidth:g} Hz over {seconds:g} s leaves {n_harm} "
                         "harmonics; give a longer record or a wider band.")
    freqs = np.arange(1, n_harm + 1) / seconds
    coarse = min(rate, design_rate)
    eval_c = _problem(model, free, seconds, coarse, limits, freqs, counts)

    bad = sorted(set(fits) - {"shooting", "energy"})
    if bad or not fits:
        raise ValueError(f"`fits` must name 'shooting' and/or 'energy', got {list(fits)}.")
    if criterion not in ("D", "A", "worst"):
        raise ValueError(f"`criterion` must be 'worst', 'A' or 'D', got {criterion!r}.")
    energy = (_energy_term(model, seconds, min(rate, energy_rate), limits, freqs, criterion)
              if "energy" in fits else None)

    def objective(w):
        """(criterion: the mean log(1 / std) over the fits asked for, penalty)."""
        total = 0.0
        if "shooting" in fits:
            crit, pen, F, _ = eval_c(w)
            if criterion != "D":
                crit = 2.0 * _log_precision(jnp.diag(jnp.linalg.inv(F)), criterion)
            total = 0.5 * crit
        if energy is not None:
            # The energy term's grid is the finer: its simulation gives the penalty.
            crit_e, pen = energy(w)
            total = total + crit_e
        return total, pen

    fwd = jax.jit(objective)

    def loss(w, weight):
        crit, pen = objective(w)
        return -crit + weight * pen

    solver = optx.BFGS(rtol=1e-6, atol=1e-6)
    w = _start(fwd, freqs, seed)
    start_crit = float(fwd(w)[0])
    weight = 1e4
    steps, done_rounds, fail = 0, 0, []
    for r in range(rounds):
        done_rounds = r + 1
        sol = optx.minimise(loss, solver, w, args=jnp.asarray(weight), max_steps=max_steps,
                            throw=False)
        w = sol.value
        steps += int(sol.stats["num_steps"])
        v = np.asarray(limits.voltage * np.tanh(_basis(np.arange(int(round(seconds * rate)) + 1)
                                                       / rate, freqs) @ np.asarray(w)))
        t = np.arange(v.size) / rate
        check = simulate(model, t, v, q0=REST[:2])
        fail = limits.violations(t, np.asarray(check.q), v)
        crit, pen = (float(x) for x in fwd(w))
        say(f"design round {r + 1}: criterion {crit:.3f} (start {start_crit:.3f}), "
            f"{int(sol.stats['num_steps'])} steps"
            + (f"; {'; '.join(fail)}" if fail else "; within the limits"))
        if not fail:
            break
        weight *= 10.0
    if fail:
        raise DesignError(
            "no input within the limits was found: " + "; ".join(fail) + ". Widen the arm "
            "range, lower the voltage limit or give a shorter record.")
    out = predict(model, t, v, free, counts)
    return Design(
        t=t, v=v, names=out["names"], std=out["std"], std_white=out["std_white"],
        energy_std=out["energy_std"], information=out["information"], q=np.asarray(check.q),
        criterion=crit, start_criterion=start_crit,
        seconds_taken=time.perf_counter() - began, steps=steps, rounds=done_rounds,
        frequencies=freqs, coefficients=np.asarray(w).reshape(2, -1), limits=limits,
        counts=counts, model=model)


def predict(model: Model, t: np.ndarray, v: np.ndarray, free: Sequence[str],
            counts: int = COUNTS_PER_REV, x0=REST, energy: bool = True) -> dict:
    """What a record of the input `v` at the uniform times `t` from `x0` lets each fit
    determine: `std` (the least-squares trajectory fit under rounding with a random grid
    offset, `quantised_covariance`), `std_white` (the Cramer-Rao bound under white noise of
    the same variance), `energy_std` (the energy fit's six, `energy_information`; None
    without `energy`), `information`, `names`, `q` (the simulated lab angles)."""
    rate = 1.0 / float(np.mean(np.diff(t)))
    unk, margin, substeps, delayed = setting(model, rate, free)
    states, J = angle_jacobian_jit(unk, jnp.asarray(t), jnp.asarray(v), jnp.asarray(x0),
                                   margin=margin, substeps=substeps, delayed=delayed)
    q = np.asarray(states)[:, :2]
    step = 2 * np.pi / counts
    F = np.asarray(information(J, quantisation_sigma(counts), unk.size))
    cov = quantised_covariance(np.asarray(J), q, step, unk.size)
    energy_std = None
    if energy:
        G = np.asarray(energy_map(t, q, v))
        energy_std = np.sqrt(np.clip(np.diag(offset_covariance(G, q, step)), 0.0, None))
    return {"names": unk.names, "std": std_from_covariance(cov, steps_of(unk)),
            "std_white": std_from(F, steps_of(unk)), "energy_std": energy_std, "information": F,
            "q": q}


def _start(fwd, freqs: np.ndarray, seed: int) -> Array:
    """Random phases with amplitudes falling as 1/f, scaled down (halving) until the start
    is inside the soft limits."""
    rng = np.random.default_rng(seed)
    amp = 1.0 / np.sqrt(freqs / freqs[0])
    phase = rng.uniform(0, 2 * np.pi, freqs.size)
    base = np.concatenate([amp * np.cos(phase), amp * np.sin(phase)])
    base *= 1.5 / np.sqrt(0.5 * np.sum(amp**2))  # RMS of s: 1.5 (tanh well into its bend)
    w = jnp.asarray(base)
    for _ in range(12):
        if float(fwd(w)[1]) == 0.0:
            break
        w = 0.5 * w
    return w


__all__ = ["Limits", "Design", "DesignError", "design_excitation", "predict", "REST"]
