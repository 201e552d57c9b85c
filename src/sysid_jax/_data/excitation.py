"""Excitation signals for experiments and simulations (NumPy; sample times in, volts out)."""

from __future__ import annotations

import numpy as np

KINDS = ("swing", "multisine", "chirp", "step")


def swing(t, amplitude: float = 6.0, limit: float = 4.0, f_swing: float = 1.6,
          f_slow: float = 0.23) -> np.ndarray:
    """A saturated swinging input like the lab's: two sines, clipped at `limit` [V].

    The fast sine sits near the hanging pendulum's natural frequency (about 1.7 Hz on a
    QUBE-Servo 2), so the pendulum swings up to large angles; the slow one moves the arm both
    ways. Clipping makes the input switch hard, as a saturated amplifier does.
    """
    t = np.asarray(t, dtype=float)
    v = amplitude * np.sin(2 * np.pi * f_swing * t) + 0.5 * amplitude * np.sin(
        2 * np.pi * f_slow * t + 1.0
    )
    return np.clip(v, -limit, limit)


def multisine(t, amplitude: float = 2.0, freqs=(0.3, 0.7, 1.3, 1.7, 2.9, 4.1),
              seed: int = 0) -> np.ndarray:
    """A smooth sum of sines with random phases [V], peak scaled to `amplitude`."""
    t = np.asarray(t, dtype=float)
    phases = np.random.default_rng(seed).uniform(0, 2 * np.pi, len(freqs))
    v = sum(np.sin(2 * np.pi * f * t + p) for f, p in zip(freqs, phases))
    return amplitude * v / len(freqs) * 2.0


def chirp(t, amplitude: float = 2.0, f0: float = 0.2, f1: float = 5.0) -> np.ndarray:
    """A linear chirp from `f0` to `f1` Hz over the record [V]."""
    from scipy.signal import chirp as _chirp

    t = np.asarray(t, dtype=float)
    return amplitude * _chirp(t - t[0], f0, t[-1] - t[0], f1)


def step(t, amplitude: float = 1.0, t_on: float = 0.5, t_off: float | None = None) -> np.ndarray:
    """A voltage step of `amplitude` [V] from `t_on` (until `t_off`, if given)."""
    t = np.asarray(t, dtype=float)
    on = t >= t_on
    if t_off is not None:
        on &= t < t_off
    return amplitude * on.astype(float)


def make(kind: str, t, **options) -> np.ndarray:
    """The excitation named `kind` (one of `KINDS`) at times `t`."""
    funcs = {"swing": swing, "multisine": multisine, "chirp": chirp, "step": step}
    if kind not in funcs:
        raise ValueError(f"excitation must be one of {KINDS}, got {kind!r}.")
    return funcs[kind](t, **options)
