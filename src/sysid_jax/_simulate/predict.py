"""k-step-ahead prediction with the state estimated from the samples just before it.

For every window of held-out data the state at its start is fitted to its first `observe`
samples' angles (Gauss-Newton on the four initial states), and the model predicts the next
`horizon` samples with `sysid_jax._simulate.segments.simulate_segment`. The prediction errors
over those samples are the *k-step errors*.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .._jit.persistent import persistent_jit
from .._model.model import FurutaParams, Model
from .._model.trajectory import Trajectory
from .._signals.velocity import velocity as estimate
from .segments import Segment, fit_state, simulate_segment, substeps_for


@dataclass(frozen=True)
class Windows:
    """Prediction windows cut from one or more trajectories (NumPy arrays)."""

    t: np.ndarray  # (W, observe + horizon + 1)
    q: np.ndarray  # (W, observe + horizon + 1, 2)
    vext: np.ndarray  # (W, margin + observe + horizon + 1)
    x0: np.ndarray  # (W, 4) initial guess (angles, filtered velocities)
    experiment: np.ndarray  # (W,) which trajectory
    dt: float
    observe: int
    horizon: int
    margin: int


def cut_windows(trajs: list[Trajectory], *, horizon: float = 0.2, observe: float = 0.05,
                step: float | None = None, margin: int = 0) -> Windows:
    """Windows of `observe` + `horizon` seconds every `step` (default horizon / 2) seconds.

    Trajectories are converted to the lab convention. `margin` samples of input before each
    window are kept for a delayed input.
    """

    t_w, q_w, v_w, x_w, e_w = [], [], [], [], []
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    n_obs = max(int(round(observe / dt)), 5)
    k = max(int(round(horizon / dt)), 1)
    s = max(int(round((horizon / 2 if step is None else step) / dt)), 1)
    length = n_obs + k + 1
    for i, tr in enumerate(trajs):
        tr = tr.to_lab()
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        if t.size < length:
            continue
        qd = estimate(t, q, "savgol")
        vpad = np.concatenate([np.full(margin, v[0]), v])
        for s0 in range(0, t.size - length + 1, s):
            t_w.append(t[s0:s0 + length])
            q_w.append(q[s0:s0 + length])
            v_w.append(vpad[s0:s0 + margin + length])
            x_w.append(np.concatenate([q[s0], qd[s0]]))
            e_w.append(i)
    if not t_w:
        raise ValueError(
            f"the held-out data is too short for one {observe + horizon:.3g} s prediction window; "
            "give more data or a shorter `horizon`."
        )
    return Windows(np.stack(t_w), np.stack(q_w), np.stack(v_w), np.stack(x_w), np.array(e_w),
                   dt, n_obs, k, margin)


def _as_model(model) -> Model:
    """A `Model` from a `Model` or bare `FurutaParams` (nominal, no delay)."""
    if isinstance(model, Model):
        return model
    if isinstance(model, FurutaParams):
        return Model(model)
    raise TypeError(f"`model` must be a Model or FurutaParams, got {type(model).__name__}.")


@persistent_jit
def _predict(model, t, q, vext, x0, dt, n_obs, margin, zoh, iterations, substeps, delayed):
    kw = dict(margin=margin, zoh=zoh, substeps=substeps, delayed=delayed)

    def one(t, q, vext, x0):
        obs = Segment(t[: n_obs + 1], vext[: margin + n_obs + 1], dt)
        x = fit_state(model, x0, obs, q[: n_obs + 1], jnp.ones(n_obs + 1),
                      iterations=iterations, **kw)
        return simulate_segment(model, x, Segment(t, vext, dt), **kw)[:, :2]

    return jax.vmap(one)(t, q, vext, x0)


def predict(model: Model | FurutaParams, windows: Windows, *, zoh: bool = True,
            iterations: int = 6) -> np.ndarray:
    """Predicted angles for every window (lab convention).

    **Arguments:**

    - `model`: the `Model` (its delay and effects included) or bare `FurutaParams`.
    - `windows`: from `cut_windows`; their `margin` must cover the model's delay plus one
      sample.
    - `zoh`: zero-order-hold input (else linear between samples).
    - `iterations`: Gauss-Newton iterations of the state estimate.

    **Returns:** (W, observe + horizon + 1, 2) angles [rad].
    """
    w = windows
    model = _as_model(model)
    delay = float(model.delay)
    if delay != 0.0 and w.margin < int(np.ceil(abs(delay) / w.dt)) + 1:
        raise ValueError(
            f"the windows keep {w.margin} input samples before each start, too few for the "
            f"model's delay of {delay:.3g} s at dt = {w.dt:.3g} s; cut them with "
            f"`margin` >= {int(np.ceil(abs(delay) / w.dt)) + 1}."
        )
    # Without a delay the intervals are not split (half the solver steps); with one, each is
    # split exactly at the delayed switch.
    return np.asarray(_predict(model, jnp.asarray(w.t), jnp.asarray(w.q), jnp.asarray(w.vext),
                               jnp.asarray(w.x0), jnp.asarray(w.dt), w.observe, w.margin, zoh,
                               iterations, substeps_for(w.dt, delay != 0.0), delay != 0.0))


def kstep_errors(model: Model | FurutaParams, windows: Windows, **kwargs) -> np.ndarray:
    """k-step errors, measured minus predicted angles over each window's horizon: (W, k, 2).

    Keyword arguments as `predict`."""
    pred = predict(model, windows, **kwargs)
    return (windows.q - pred)[:, windows.observe + 1:, :]


def nrmse(errors: np.ndarray, windows: Windows) -> np.ndarray:
    """Per-joint RMS of the k-step errors over the spread (std) of the measured angles."""
    y = windows.q[:, windows.observe + 1:, :].reshape(-1, 2)
    spread = np.std(y, axis=0)
    return np.sqrt(np.mean(errors.reshape(-1, 2) ** 2, axis=0)) / np.where(spread > 0, spread, 1)
