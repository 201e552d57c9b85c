"""Parameter uncertainty of the energy fit: a parametric bootstrap.

`energy_bootstrap` re-measures the fitted model through the quantiser with random sub-count
offsets and refits; the replicates' mean offset is the bias (removed), their spread the
uncertainty (`EnergyBootstrap`). The shooting fit's is in `sysid_jax._estimate.covariance`.
"""

from __future__ import annotations

import functools
import sys

import equinox as eqx
import jax
import numpy as np
from tqdm.auto import tqdm

from .._estimate.energy import fit_energy
from .._model.experiments import experiments
from .._model.model import FurutaParams, Model
from .._model.trajectory import Trajectory
from .._signals.quantise import encoder_step, quantise
from .._signals.velocity import velocity as estimate
from .._simulate.segments import Segment, simulate_segment, substeps_for
from .velocity_choice import choose_velocity


class EnergyBootstrap(eqx.Module):
    """Result of `energy_bootstrap` (plain NumPy; lab convention). Final.

    - `theta`: the bias-corrected estimate theta_hat - bias.
    - `theta_raw`: the energy fit's own estimate theta_hat.
    - `bias`: mean(theta*) - theta_hat over the replicates (the velocity filter's bias).
    - `covariance`: spread of the replicates plus the uncertainty of the bias estimate.
    - `replicates`: (n, 6) refitted parameters; `step`: quantisation step used [rad].
    """

    theta: np.ndarray
    theta_raw: np.ndarray
    bias: np.ndarray
    covariance: np.ndarray
    replicates: np.ndarray
    step: float

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))


@functools.partial(jax.jit, static_argnums=(3, 4))
def _simulate_many(theta, x0s, seg, zoh, substeps):
    """The nominal model at `theta` (six parameters, no delay) from each initial state."""

    model = Model(FurutaParams.from_vector(theta))
    return jax.vmap(lambda x0: simulate_segment(model, x0, seg, margin=1, zoh=zoh,
                                                delayed=False, substeps=substeps))(x0s)


def energy_bootstrap(data, *, n: int = 20, step: float | None = None, noise_std: float = 0.0,
                     seed: int = 0, progress: bool = False, **fit_options) -> EnergyBootstrap:
    """Parametric bootstrap of the energy fit: bias-corrected estimate and honest spread.

    Cumulative rows share every error before them, so the OLS covariance is optimistic; worse,
    the velocity filter biases the estimate (with quantised angles the bias of the default
    Savitzky-Golay fit exceeds its scatter). Both show in a parametric bootstrap: the fitted
    model is simulated under the measured input from the measured initial state (one exact
    zero-order-hold simulation), measured again `n` times through a quantiser with a random
    sub-step offset (plus optional white noise), and refitted. The replicates' mean minus the
    estimate is the bias (removed from the returned estimate); their covariance (plus that of
    the bias estimate, /n) is the uncertainty.

    **Arguments:**

    - `data`: one unbatched `Trajectory` of angles without velocities (they are estimated as in
      `fit_energy`).
    - `n`: number of replicates; `seed`: of the offsets and noise; `progress`: a progress bar
      over the replicates on stderr.
    - `step`: quantisation step [rad]; default detected from the angles (`encoder_step`).
    - `noise_std`: additional white angle noise [rad] per replicate.
    - `fit_options`: passed to `fit_energy` (`rows`, `velocity`, ...).

    **Returns:** an `EnergyBootstrap`.
    """
    import jax.numpy as jnp


    (tr,) = experiments(data, single=True)
    if n < 2:
        raise ValueError(f"`n` must be at least 2 replicates, got {n}.")
    if tr.qd is not None:
        # The replicates are angles only; fitting the data with its own velocities would
        # compare two different analyses.
        raise ValueError(
            "`data` has velocities, but energy_bootstrap models velocities estimated from the "
            "angles; pass `data.with_velocities(None)` to bootstrap that fit."
        )
    t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
    step = encoder_step(q) if step is None else float(step)
    if fit_options.get("velocity", "auto") == "auto":
        # Chosen once, on the data, scored with the same fit settings as the fits it serves
        # (as fit_energy does); the replicates are refitted with that choice.

        settings = {k: o for k, o in fit_options.items() if k not in ("velocity",
                                                                        "velocity_options")}
        choice = choose_velocity(tr, fit_options=settings)
        fit_options = {**fit_options, "velocity": choice.method,
                       "velocity_options": dict(choice.options)}
    fit = fit_energy(tr, **fit_options)
    theta_hat = np.asarray(fit.theta, dtype=float)
    method = fit_options["velocity"] or "savgol"
    vopts = fit_options.get("velocity_options") or {}
    qd0 = estimate(t, q, method, **vopts)[0]
    dt = float(np.mean(np.diff(t)))
    seg = Segment(jnp.asarray(t), jnp.asarray(np.append(v[:1], v)), jnp.asarray(dt))
    zoh = tr.hold == "zoh"
    theta_sim = jnp.asarray(theta_hat)

    def simulate(x0s):
        return np.asarray(_simulate_many(theta_sim, jnp.asarray(np.asarray(x0s)), seg, zoh,
                                         substeps_for(dt)))

    base = simulate(np.concatenate([q[0], qd0])[None])[0]
    rng = np.random.default_rng(seed)

    def measure(qm):
        qb = qm + noise_std * rng.standard_normal(qm.shape)
        if step > 0:
            off = rng.uniform(-0.5, 0.5, 2) * step
            qb = quantise(qb, step, offset=-off)
        return qb

    # Each replicate starts from its own initial state: ours plus a fresh draw of the initial
    # velocity's estimation error (the estimator's error at the first sample of a re-measured
    # base trajectory, whose true velocity is known). Over 10 s the swinging pendulum forgets
    # its start, so one simulated trajectory is a single draw from the trajectories the data
    # could have come from, and its quantisation bias is not the data's; replicates that share
    # one trajectory under-spread, replicates on their own trajectories spread like the data.
    # (The angle starts likewise, from its own quantisation error.)
    head = min(len(t), 500)
    starts = []
    for _ in range(n):
        qb = measure(base[:head, :2])
        err = estimate(t[:head], qb, method, **vopts)[0] - base[0, 2:]
        starts.append(np.concatenate([q[0] + qb[0] - base[0, :2], qd0 + err]))
    trajectories = simulate(starts)
    reps = []
    for xs in tqdm(trajectories, desc="bootstrap", unit="replicate", file=sys.stderr,
                   disable=not progress, leave=False):
        rep = Trajectory(t, measure(xs[:, :2]), v, hold=tr.hold)
        reps.append(np.asarray(fit_energy(rep, allow_unphysical=True, **fit_options).theta))
    reps = np.array(reps)
    bias = reps.mean(axis=0) - theta_hat
    cov = np.cov(reps.T) * (1.0 + 1.0 / n)
    return EnergyBootstrap(theta_hat - bias, theta_hat, bias, cov, reps, step)
