"""Where the shooting fit cuts the data: segments whose length follows the local instability,
and the windows it keeps out to judge itself.

`segment_layout` ends a segment where the integrated largest positive eigenvalue of the
linearised model reaches `GROWTH` (one e-fold), at `max_seconds` or at a stretch's end, never
shorter than `MIN_INTERVALS` samples; `held_windows` cuts out about `holdout` of each experiment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..._model.trajectory import Trajectory
from ..._signals.velocity import AbstractVelocitySetting, as_setting
from ..._signals.velocity import velocity as estimate

#: The growth (in e-folds) a segment may accumulate along the data.
GROWTH = 1.0
#: The fewest sample intervals in a segment.
MIN_INTERVALS = 8


@dataclass(frozen=True)
class Layout:
    """The segments and held-out windows of one fit (sample indices, NumPy).

    **Fields:**

    - `exp`, `start`, `length`: per segment, its experiment, first sample and number of
      sample intervals.
    - `linked`: per pair of consecutive segments, whether the first continues into the second.
    - `held`: per held-out window, (experiment, first sample, samples).
    """

    exp: tuple[int, ...]
    start: tuple[int, ...]
    length: tuple[int, ...]
    linked: tuple[bool, ...]
    held: tuple[tuple[int, int, int], ...] = ()

    @property
    def n_segments(self) -> int:
        return len(self.exp)

    def unlinked(self) -> Layout:
        """The same segments, none linked (the prediction-error objective)."""
        return Layout(self.exp, self.start, self.length, (False,) * len(self.linked),
                      self.held)


def held_windows(trajs: list[Trajectory], dt: float, *, holdout: float, seconds: float
                 ) -> tuple[tuple[int, int, int], ...]:
    """About `holdout` of each experiment in windows of `seconds`, spread evenly and away from
    its ends; none in an experiment shorter than 4 windows."""
    if holdout <= 0:
        return ()
    # A fifth longer than `seconds` at the mean interval: jittered stamps may make a
    # window's own mean interval shorter than the record's.
    w = max(int(round(1.2 * seconds / dt)), 2) + 1
    out = []
    for e, tr in enumerate(trajs):
        n = tr.n_samples
        k = int(holdout * n / w)
        if n < 4 * w or k < 1:
            continue
        centres = (np.arange(k) + 0.5) * n / k
        for c in centres:
            s0 = int(np.clip(round(c - w / 2), w, n - 2 * w))
            out.append((e, s0, w))
    return tuple(out)


def _pieces(n_samples: list[int], held) -> list[tuple[int, int, int]]:
    """The stretches (experiment, first sample, last sample) left once the held-out windows are
    cut out."""
    out = []
    for e, n in enumerate(n_samples):
        cuts = sorted((s, s + m - 1) for ee, s, m in held if ee == e)
        a = 0
        for s, b in cuts:
            if s - a >= 1:
                out.append((e, a, s))  # the window's first sample closes this stretch
            a = b
        if n - 1 - a >= 1:
            out.append((e, a, n - 1))
    return out


def velocities(tr: Trajectory, velocity: AbstractVelocitySetting) -> np.ndarray:
    """`tr`'s own velocities, else those `velocity` estimates from its angles."""
    if tr.qd is not None:
        return np.asarray(tr.qd)
    return estimate(np.asarray(tr.t, dtype=float), np.asarray(tr.q, dtype=float),
                    velocity.method, **velocity.options)


def growth_rates(trajs: list[Trajectory], model, velocity: AbstractVelocitySetting | str,
                 options: dict | None = None) -> list[np.ndarray]:
    """Per experiment, per sample: the largest positive real part of the eigenvalues of
    `model`'s linearised six-parameter dynamics at the data's state (angles, filtered
    velocities, input) [1/s]. `velocity`: a setting (`VelocitySetting`), or a method name
    with its `options`."""
    import jax
    import jax.numpy as jnp

    from ..._model.model import Model

    nominal = Model(model.params)
    jac = jax.jit(jax.vmap(jax.jacfwd(nominal.vector_field), in_axes=(0, 0)))
    velocity = as_setting(velocity, options)
    out = []
    for tr in trajs:
        q, v = (np.asarray(a, dtype=float) for a in (tr.q, tr.v))
        qd = velocities(tr, velocity)
        A = np.asarray(jac(jnp.asarray(np.concatenate([q, qd], axis=1)), jnp.asarray(v)))
        lam = np.max(np.linalg.eigvals(A).real, axis=1)
        out.append(np.where(np.isfinite(lam), np.maximum(lam, 0.0), 0.0))
    return out


def segment_layout(trajs: list[Trajectory], dt: float, *, max_seconds: float | None,
                   growth: list[np.ndarray] | None, held=(), linked: bool = True,
                   sparse: int | None = None) -> Layout:
    """Cut the experiments (minus the `held` windows) into segments.

    **Arguments:**

    - `max_seconds`: the longest segment [s]; None: one segment per stretch (single
      shooting).
    - `growth`: per experiment, the growth rate [1/s] at each sample (`growth_rates`), or
      None for segments of `max_seconds` throughout.
    - `linked`: link consecutive segments of a stretch.
    - `sparse`: take only this many segments per experiment, spread evenly, unlinked (the
      warm-up).
    """
    longest = 10**12 if max_seconds is None else max(int(round(max_seconds / dt)), 5)
    exp, start, length, link = [], [], [], []
    for e, a, b in _pieces([tr.n_samples for tr in trajs], held):
        segs = _cut(a, b, longest, None if growth is None else growth[e], dt)
        if sparse is not None:
            per = max(1, int(round(sparse * (b - a) / max(trajs[e].n_samples - 1, 1))))
            if per < len(segs):
                keep = np.unique(np.linspace(0, len(segs) - 1, per).round().astype(int))
                segs = [segs[k] for k in keep]
        for j, (s0, m) in enumerate(segs):
            exp.append(e)
            start.append(s0)
            length.append(m)
            link.append(linked and sparse is None and j < len(segs) - 1)
    return Layout(tuple(exp), tuple(start), tuple(length), tuple(link[:-1]), tuple(held))


def _cut(a: int, b: int, longest: int, rate: np.ndarray | None, dt: float
         ) -> list[tuple[int, int]]:
    """Segments (first sample, intervals) covering samples a..b: each ends where its growth
    reaches `GROWTH`, at `longest` intervals, or at b; a last piece shorter than
    `MIN_INTERVALS` joins the segment before it."""
    out = []
    s0 = a
    shortest = min(MIN_INTERVALS, longest)
    while s0 < b:
        if rate is None:
            m = min(longest, b - s0)
        else:
            acc = np.cumsum(rate[s0:b]) * dt
            m = int(np.searchsorted(acc, GROWTH)) + 1
            m = min(max(m, shortest), longest, b - s0)
        out.append((s0, m))
        s0 += m
    if len(out) > 1 and out[-1][1] < shortest:
        (p0, pm), (_, lm) = out[-2], out.pop()
        out[-1] = (p0, pm + lm)
    return out


def bucket(n: int, fine: int = 3, least: int = 8) -> int:
    """`n` rounded up to a few sizes, so that data of a similar size reuse one compiled
    program: a multiple of 2^(floor(log2 n) - `fine`) (at most 1 / 2^`fine` more), and at
    least `least`."""
    step = max(2 ** max(int(np.floor(np.log2(max(n, 1)))) - fine, 0), 1)
    return max(int(-(-n // step) * step), least)


@dataclass(frozen=True)
class Cut:
    """The data of a `Layout`, one row per segment, padded to the longest (NumPy).

    **Fields:** `t` (S, n1) sample times, a shorter segment's padding repeating its last time
    (zero-length steps); `vext` (S, margin + n1) the input from `margin` samples before the
    segment; `dt` (S,) the mean sample interval; `q` (S, n1, 2) angles; `w` (S, n1) angle
    weights (0 for padding and for a boundary sample the next segment owns); `X0` (S, 4)
    initial states from the data (angles, filtered velocities); `duration` (S,) [s];
    `where` per segment (experiment, start time [s]); `n_ang` the weighted angle samples;
    `n_real` the segments of the layout (the rows after them, up to `bucket`, are empty:
    no angles, no links, their states held).
    """

    t: np.ndarray
    vext: np.ndarray
    dt: np.ndarray
    q: np.ndarray
    w: np.ndarray
    X0: np.ndarray
    duration: np.ndarray
    where: list[tuple[int, float]]
    n_ang: int
    n_real: int


def cut(trajs: list[Trajectory], layout: Layout, margin: int,
        velocity: AbstractVelocitySetting, multiple: int = 1) -> Cut:
    """The per-segment arrays of `layout` (consecutive linked segments share their boundary
    sample, which belongs to the later one), padded to `bucket` sizes: samples per segment
    to a multiple of 8, segments to `bucket` of their number, then to a multiple of
    `multiple` (the devices they are split over)."""
    n1 = -(-(max(layout.length) + 1) // 8) * 8
    qds = {}
    t_s, v_s, q_s, w_s, x0_s, where, dur = [], [], [], [], [], [], []
    n_ang = 0
    links = list(layout.linked) + [False]
    for e, s0, m, linked in zip(layout.exp, layout.start, layout.length, links, strict=True):
        tr = trajs[e]
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        if e not in qds:
            qds[e] = velocities(tr, velocity)
        n = t.size
        idx = np.minimum(np.arange(s0, s0 + n1), s0 + m)  # padding repeats the last sample
        t_s.append(t[idx])
        q_s.append(q[idx])
        gi = np.clip(np.arange(s0 - margin, s0 + n1), 0, n - 1)
        gi = np.minimum(gi, s0 + m)
        v_s.append(v[gi])
        k = np.arange(n1)
        w = ((k < m) | ((k == m) & (not linked))).astype(float)
        w_s.append(w)
        n_ang += int(w.sum())
        x0_s.append(np.concatenate([q[s0], qds[e][s0]]))
        where.append((e, float(t[s0])))
        dur.append(float(t[s0 + m] - t[s0]))
    dts = np.array([np.mean(np.diff(np.asarray(tr.t))) for tr in trajs]).mean()
    n_real = len(t_s)
    rows = -(-bucket(n_real) // multiple) * multiple
    for _ in range(rows - n_real):  # empty rows: zero-length steps, no weight
        t_s.append(np.full(n1, t_s[-1][-1]))
        v_s.append(np.zeros_like(v_s[-1]))
        q_s.append(np.zeros_like(q_s[-1]))
        w_s.append(np.zeros(n1))
        x0_s.append(np.zeros(4))
        dur.append(0.0)
    return Cut(t=np.stack(t_s), vext=np.stack(v_s), dt=np.full(len(t_s), dts),
               q=np.stack(q_s), w=np.stack(w_s), X0=np.stack(x0_s),
               duration=np.array(dur), where=where, n_ang=n_ang, n_real=n_real)


__all__ = ["Layout", "Cut", "bucket", "GROWTH", "MIN_INTERVALS", "held_windows", "growth_rates",
           "segment_layout", "cut", "velocities"]
