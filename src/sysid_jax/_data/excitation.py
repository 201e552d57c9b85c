"""Excitation signals for experiments and simulations (NumPy; sample times in, volts out),
and the excitation file (`t,v` columns) that `sysid-jax design` writes and `record` and
`simulate` play."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

KINDS = ("swing", "multisine", "chirp", "step", "prbs")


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


def prbs(t, amplitude: float = 1.0, period: float = 0.05, order: int = 10) -> np.ndarray:
    """A pseudo-random binary sequence of +-`amplitude` [V], switching (or not) every
    `period` [s]: a maximum-length sequence of `order` bits (`scipy.signal.max_len_seq`)."""
    from scipy.signal import max_len_seq

    t = np.asarray(t, dtype=float)
    if not period > 0:
        raise ValueError(f"`period` must be a positive time [s], got {period!r}.")
    k = np.floor((t - t[0]) / period + 1e-9).astype(int)
    bits = max_len_seq(order, length=int(k[-1]) + 1, state=np.ones(order, dtype=int))[0]
    return amplitude * (2.0 * bits[k] - 1.0)


def make(kind: str, t, **options) -> np.ndarray:
    """The excitation named `kind` (one of `KINDS`) at times `t`."""
    funcs = {"swing": swing, "multisine": multisine, "chirp": chirp, "step": step,
             "prbs": prbs}
    if kind not in funcs:
        raise ValueError(f"excitation must be one of {KINDS}, got {kind!r}.")
    return funcs[kind](t, **options)


# ------------------------------------------------------------------- the excitation file

HEADER = "# sysid_jax excitation"


def write_excitation(path: str | os.PathLike, t, v, comment: str = "") -> Path:
    """Write sample times [s] and voltages [V] as a CSV file with the columns `t,v` (atomic:
    nothing half written). `comment` lines go after the header line, each behind `# `."""
    from .files import atomic_write

    t, v = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    _check(t, v, Path(path))
    lines = [HEADER] + [f"# {line}" for line in comment.splitlines() if line.strip()]
    body = "\n".join(f"{a:.9g},{b:.9g}" for a, b in zip(t, v, strict=True))
    with atomic_write(path, "w") as f:
        f.write("\n".join(lines) + "\nt,v\n" + body + "\n")
    return Path(path)


def read_excitation(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Sample times [s] and voltages [V] from a CSV file with columns `t` and `v` (others
    are ignored; `#` lines are comments): an excitation file, or a recording's input."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))
                    if r and any(x.strip() for x in r)]
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read it as a CSV excitation file ({e}).") from None
    if not rows:
        raise ValueError(f"{path}: no header line; an excitation file has the columns `t,v`.")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in ("t", "v") if c not in header]
    if missing:
        raise ValueError(f"{path}: no column {' or '.join(repr(c) for c in missing)} in the "
                         f"header {header}; an excitation file has the columns `t,v` (time "
                         "[s], voltage [V]).")
    it, iv = header.index("t"), header.index("v")
    t, v = [], []
    for n, r in enumerate(rows[1:], start=2):
        try:
            t.append(float(r[it]))
            v.append(float(r[iv]))
        except (ValueError, IndexError):
            raise ValueError(f"{path}: data row {n} ({','.join(r)!r}) does not have numbers "
                             "in the columns `t` and `v`.") from None
    t, v = np.asarray(t), np.asarray(v)
    _check(t, v, path)
    return t, v


def _check(t: np.ndarray, v: np.ndarray, path: Path) -> None:
    if t.ndim != 1 or t.shape != v.shape:
        raise ValueError(f"{path}: `t` and `v` must be 1-D of equal length, got {t.shape} and "
                         f"{v.shape}.")
    if t.size < 2:
        raise ValueError(f"{path}: an excitation needs at least two samples, got {t.size}.")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise ValueError(f"{path}: the columns `t` and `v` must be finite numbers.")
    if not np.all(np.diff(t) > 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"{path}: column `t` must increase; it does not after t = {t[k]:g} s "
                         f"(row {k + 1}).")


def held(t_file: np.ndarray, v_file: np.ndarray):
    """The excitation as a function of time [s]: the file's samples held (zero-order), 0 V
    after its end."""
    t_file, v_file = np.asarray(t_file, dtype=float), np.asarray(v_file, dtype=float)
    end = t_file[-1] + (t_file[-1] - t_file[-2])

    def v_of(t):
        t = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(t_file, t + 1e-9 * (end - t_file[0]), side="right") - 1,
                    0, t_file.size - 1)
        return np.where((t >= t_file[0]) & (t < end), v_file[k], 0.0)

    return v_of
