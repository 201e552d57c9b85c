"""The designed excitation's figure: the input, the arm and pendulum it drives within the
limits, and the relative standard deviation per parameter against other inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._model.model import PARAM_NAMES


def design_figure(design, path, others: dict[str, np.ndarray] | None = None,
                  label: str = "designed", title: str = "") -> Path:
    """Four panels: the input [V] with its limit; the arm angle with its range; the pendulum
    angle from hanging; the relative standard deviation of each of the six parameters (log
    scale), the design's expected one and, from `others` ({name: relative std (6,)}), other
    inputs' (measured, say, by `benchmarks/bench_design.py`). Writes `path` (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .figure import write_figure

    d = design
    t = d.t - d.t[0]
    fig = Figure(figsize=(11, 9), layout="constrained")
    FigureCanvasAgg(fig)
    ax_v, ax_a, ax_p, ax_s = fig.subplots(4, 1, height_ratios=(1, 1, 1, 1.3))
    ax_v.plot(t, d.v, color="tab:blue", lw=0.8)
    for s in (-1, 1):
        ax_v.axhline(s * d.limits.voltage, color="tab:red", lw=0.8, ls="--")
    ax_v.set_ylabel("input [V]")
    ax_v.set_title(title or f"{label} input: {t[-1]:g} s at {1 / np.mean(np.diff(t)):.0f} Hz, "
                   f"limit {d.limits.voltage:g} V, arm range {d.limits.arm_range:g} rad")
    ax_a.plot(t, d.q[:, 0], color="k", lw=0.9)
    for s in (-1, 1):
        ax_a.axhline(s * d.limits.arm_range, color="tab:red", lw=0.8, ls="--")
    ax_a.set_ylabel("arm q1 [rad]")
    ax_p.plot(t, d.q[:, 1] - np.pi, color="k", lw=0.9)
    ax_p.set_ylabel("pendulum from\nhanging [rad]")
    ax_p.set_xlabel("time [s]")
    values = np.asarray(d.model.params.to_vector())
    series = {f"{label} (expected)": d.std[:6] / values, **(others or {})}
    width = 0.8 / len(series)
    x = np.arange(6)
    for i, (name, rel) in enumerate(series.items()):
        ax_s.bar(x + (i - (len(series) - 1) / 2) * width, np.asarray(rel) * 100, width,
                 label=name)
    ax_s.set_yscale("log")
    ax_s.set_xticks(x, [n.replace("_", "\n") for n in PARAM_NAMES], fontsize=8)
    ax_s.set_ylabel("relative std [%]")
    ax_s.legend(fontsize=8, ncols=min(len(series), 4))
    return write_figure(fig, path)


__all__ = ["design_figure"]
