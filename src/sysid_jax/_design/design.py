"""Experiment design: the input that makes the model's quantities best determined, within the
rig's limits (optimal design by autodiff through the simulator).

`design_excitation` returns a `Design`: v(t) = limit tanh(s(t)), s a sum of harmonics of 1/T up
to `bandwidth` [Hz], held at the rig's rate, maximising a criterion ("worst", "A" or "D") of the
shooting and/or energy fit's information; every limit is checked in the exact-switching simulator.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

from .._model.effects import get_effect
from .._model.model import FurutaParams, Model, as_model
from .._model.settings import moved_to
from .._signals.velocity import DEFAULT_VELOCITY, AbstractVelocitySetting
from .._simulate.simulate import simulate
from .energy_information import energy_map
from .information import (
    COUNTS_PER_REV,
    angle_jacobian_jit,
    default_free,
    information,
    offset_covariance,
    quantisation_sigma,
    quantised_covariance,
    setting,
    std_from,
    std_from_covariance,
    steps_of,
)
from .objective import REST, Problem, objective
from .settings import InputDesign, Limits, Spread

#: BFGS's relative and absolute tolerance on the coefficients.
_BFGS_TOL = 1e-6
#: The penalty's first weight, and its growth after a round that breaks a limit.
_START_WEIGHT, _WEIGHT_GROWTH = 1e4, 10.0
#: Fewest samples worth designing; fewest harmonics.
_MIN_SAMPLES, _MIN_HARMONICS = 10, 2
#: Halvings of the start's amplitude at most, to bring it inside the soft limits.
_START_HALVINGS = 12
#: The start's RMS of the squashed sum s(t): tanh well into its bend.
_START_RMS = 1.5
#: Slack in counting the harmonics below the band's edge.
_BAND_SLACK = 1e-9
#: `design_excitation`'s `method` when none is given (the defaults are `InputDesign`'s).
_DEFAULT_METHOD = InputDesign()


class DesignError(ValueError):
    """No input within the limits was found (the message says which limit and what to try)."""


class Design(eqx.Module):
    """A designed excitation. Final.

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
    - `limits`, `counts_per_rev`: the limits and the encoders' resolution it was designed for.
    - `spread`: the `Spread` of models it was designed for (one member: the model alone);
      `spread_std`, `spread_energy_std`: (members, ...) `std` and `energy_std` of each member
      (the first row is the nominal model's); `spread_arm`: (members,) each member's
      largest |arm angle| [rad] from the start in the check simulation.
    """

    t: np.ndarray
    v: np.ndarray
    names: tuple[str, ...] = eqx.field(static=True)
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
    counts_per_rev: int
    model: Model = eqx.field(repr=False)
    spread: Spread = eqx.field(static=True, default_factory=Spread.nominal)
    spread_std: np.ndarray | None = None
    spread_energy_std: np.ndarray | None = None
    spread_arm: np.ndarray | None = None

    def std_table(self) -> dict[str, float]:
        return dict(zip(self.names, map(float, self.std), strict=True))

    def relative_spread(self) -> dict[str, tuple[float, float]]:
        """Per quantity: the (smallest, largest) expected relative std of the trajectory fit
        over the spread's members (the energy fit's for the six parameters, where larger)."""
        from .information import value_of

        out = {}
        for i, n in enumerate(self.names):
            v = abs(value_of(self.model, n))
            scale = np.asarray([row[i] if i < 6 else 1.0 for row in self.spread.scales]) * v
            rel = np.asarray(self.spread_std)[:, i] / scale if v else np.full(len(scale), np.nan)
            if self.spread_energy_std is not None and i < 6:
                rel = np.maximum(rel, np.asarray(self.spread_energy_std)[:, i] / scale)
            out[n] = (float(np.min(rel)), float(np.max(rel)))
        return out


@moved_to(InputDesign, "method", renamed={"delay": "estimate_delay", "counts": "counts_per_rev"})
def design_excitation(
    model: Model | FurutaParams,
    seconds: float,
    rate: float,
    limits: Limits,
    *,
    method: InputDesign = _DEFAULT_METHOD,
    progress: Callable[[str], None] | None = None,
) -> Design:
    """An input maximising the design criterion for `model` within `limits`
    (docs/design/design-of-experiments.md).

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `model`: the rig's model (a `Model` or `FurutaParams`, lab convention), e.g. a fit's or
      `qube_servo2()`; the design is local to it.
    - `seconds`, `rate`: the record's duration [s] and sample rate [Hz].
    - `limits`: a `Limits`.
    - `method`: an `InputDesign`: the effects and delay the criterion is of, the encoders'
      resolution, the band, the solve's grids and steps, the fits and the criterion.
    - `progress`: called with a line of text per round.

    **Returns:** a `Design`. Raises `DesignError` when the limits still fail after
    `method.rounds`.
    """
    began = time.perf_counter()
    say = progress or (lambda s: None)
    problem = _problem(model, seconds, rate, limits, method)
    solved = _solve(problem, say)
    members = problem.members()
    outs = []
    for i, m in enumerate(members):
        if len(members) > 1:
            say(f"expected precision of member {i + 1} of {len(members)} of the spread")
        outs.append(predict(m, solved.t, solved.v, problem.free, method.counts_per_rev,
                            velocity=method.energy_velocity))
    out = outs[0]
    return Design(
        t=solved.t, v=solved.v, names=out["names"], std=out["std"], std_white=out["std_white"],
        energy_std=out["energy_std"], information=out["information"], q=solved.q,
        criterion=solved.criterion, start_criterion=solved.start_criterion,
        seconds_taken=time.perf_counter() - began, steps=solved.steps, rounds=solved.rounds,
        frequencies=problem.freqs, coefficients=np.asarray(solved.w).reshape(2, -1),
        limits=limits, counts_per_rev=method.counts_per_rev, model=problem.model,
        spread=problem.spread, spread_std=np.stack([o["std"] for o in outs]),
        spread_energy_std=np.stack([o["energy_std"] for o in outs]),
        spread_arm=np.asarray(solved.arms))


def _problem(model, seconds: float, rate: float, limits: Limits, method: InputDesign
             ) -> Problem:
    """The checked problem: the model with the effects asked for, and the harmonics."""
    if not isinstance(method, InputDesign):
        raise TypeError(f"`method` must be a sysid_jax.InputDesign, got "
                        f"{type(method).__name__}.")
    if not (seconds > 0 and rate > 0):
        raise ValueError(f"`seconds` and `rate` must be positive, got {seconds!r} and {rate!r}.")
    if not isinstance(limits, Limits):
        raise TypeError(f"`limits` must be a sysid_jax.Limits, got {type(limits).__name__}.")
    if int(round(seconds * rate)) < _MIN_SAMPLES:
        raise ValueError(f"{seconds:g} s at {rate:g} Hz is under {_MIN_SAMPLES} samples; "
                         "nothing to design.")
    model = as_model(model, effects=[get_effect(e) for e in method.effects])
    free = default_free(model, method.effects, method.estimate_delay)
    n_harm = int(math.floor(method.bandwidth * seconds + _BAND_SLACK))
    if n_harm < _MIN_HARMONICS:
        raise ValueError(f"`bandwidth` {method.bandwidth:g} Hz over {seconds:g} s leaves "
                         f"{n_harm} harmonics; give a longer record or a wider band.")
    freqs = np.arange(1, n_harm + 1) / seconds
    return Problem(model, tuple(free), seconds, rate, limits, freqs, method)


class _Solved(NamedTuple):
    w: Array
    t: np.ndarray
    v: np.ndarray
    q: np.ndarray
    criterion: float
    start_criterion: float
    steps: int
    rounds: int
    arms: list[float]


def _solve(problem: Problem, say: Callable[[str], None]) -> _Solved:
    """BFGS on the coefficients, in rounds of a growing penalty weight until the input's
    check in the adaptive simulator keeps every limit (docs/design/design-of-experiments.md)."""
    value = objective(problem)
    fwd = jax.jit(value)

    def loss(w, weight):
        crit, pen = value(w)
        return -crit + weight * pen

    method, limits = problem.method, problem.limits
    solver = optx.BFGS(rtol=_BFGS_TOL, atol=_BFGS_TOL)
    w = _start(fwd, problem.freqs, method.seed)
    start_crit = float(fwd(w)[0])
    weight, steps = _START_WEIGHT, 0
    for r in range(method.rounds):
        sol = optx.minimise(loss, solver, w, args=jnp.asarray(weight),
                            max_steps=method.max_steps, throw=False)
        w = sol.value
        steps += int(sol.stats["num_steps"])
        v = problem.voltage(w)
        t = np.arange(v.size) / problem.rate
        fail, arms, q = [], [], None
        for i, m in enumerate(problem.members()):
            qm = np.asarray(simulate(m, t, v, q0=REST[:2]).q)
            q = qm if q is None else q
            arms.append(float(np.max(np.abs(qm[:, 0] - qm[0, 0]))))
            who = "" if problem.spread.size == 1 else (
                "the nominal model: " if i == 0 else f"member {i + 1} of the spread: ")
            fail += [who + f for f in limits.violations(t, qm, v)]
        crit = float(fwd(w)[0])
        say(f"design round {r + 1}: criterion {crit:.3f} (start {start_crit:.3f}), "
            f"{int(sol.stats['num_steps'])} steps"
            + (f"; {'; '.join(fail)}" if fail else "; within the limits"))
        if not fail:
            return _Solved(w, t, v, q, crit, start_crit, steps, r + 1, arms)
        weight *= _WEIGHT_GROWTH
    raise DesignError(
        "no input within the limits was found: " + "; ".join(fail) + ". Widen the arm "
        "range, lower the voltage limit or give a shorter record.")


def predict(model: Model, t: np.ndarray, v: np.ndarray, free: Sequence[str],
            counts_per_rev: int = COUNTS_PER_REV, x0=REST, energy: bool = True,
            velocity: str | AbstractVelocitySetting = DEFAULT_VELOCITY) -> dict:
    """What a record of the input `v` at the uniform times `t` from `x0` lets each fit
    determine: `std` (the least-squares trajectory fit under rounding with a random grid
    offset, `quantised_covariance`), `std_white` (the Cramer-Rao bound under white noise of
    the same variance), `energy_std` (the energy fit's six with velocities by `velocity`,
    `energy_information`; None without `energy`), `information`, `names`, `q` (the
    simulated lab angles)."""
    rate = 1.0 / float(np.mean(np.diff(t)))
    unk, margin, substeps, delayed = setting(model, rate, free)
    states, J = angle_jacobian_jit(unk, jnp.asarray(t), jnp.asarray(v), jnp.asarray(x0),
                                   margin=margin, substeps=substeps, delayed=delayed)
    q = np.asarray(states)[:, :2]
    step = 2 * np.pi / counts_per_rev
    F = np.asarray(information(J, quantisation_sigma(counts_per_rev), unk.size))
    cov = quantised_covariance(np.asarray(J), q, step, unk.size)
    energy_std = None
    if energy:
        G = np.asarray(energy_map(t, q, v, velocity))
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
    base *= _START_RMS / np.sqrt(0.5 * np.sum(amp**2))
    w = jnp.asarray(base)
    for _ in range(_START_HALVINGS):
        if float(fwd(w)[1]) == 0.0:
            break
        w = 0.5 * w
    return w


__all__ = ["Limits", "InputDesign", "Spread", "Design", "DesignError", "design_excitation",
           "predict",
           "REST"]
