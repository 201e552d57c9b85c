"""The demo's figure: the measured angles against the identified model's re-simulation."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .figure import MEASURED, RESIMULATED, write_figure


def demo_figure(
    path: str | Path,
    t: np.ndarray,
    q_measured: np.ndarray,
    q_resimulated: np.ndarray,
    names: Sequence[str],
    relative_error: np.ndarray,
    fit_percent: Sequence[float],
    horizon: float | None = None,
    tolerance: float = 0.1,
) -> Path:
    """Write the demo's figure: measured vs re-simulated angles, and relative errors.

    **Arguments:**

    - `path`: PNG file to write (its folder is created).
    - `t`: sample times [s], shape (time,).
    - `q_measured`, `q_resimulated`: angles [rad], lab convention, shape (time, 2).
    - `names`, `relative_error`: parameter names and identified / true - 1, shape (6,).
    - `fit_percent`: fit % of the re-simulation for (arm, pendulum).
    - `horizon`: time [s] at which the re-simulation first departs by more than `tolerance`
      [rad]; the rest of the record is shaded. None: no shading.

    **Returns:** the path written.
    """
    fig = Figure(figsize=(10, 9), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 1, height_ratios=[1, 1, 1.15])
    ax_arm = fig.add_subplot(grid[0])
    ax_pend = fig.add_subplot(grid[1], sharex=ax_arm)
    ax_err = fig.add_subplot(grid[2])

    labels = ("arm angle $q_1$ [rad]", "pendulum angle $q_2$ [rad]\n(0 = upright)")
    for j, (ax, label) in enumerate(zip((ax_arm, ax_pend), labels, strict=True)):
        ax.plot(t, q_measured[:, j], color=MEASURED, lw=2.2, alpha=0.6,
                label="measured (quantised, 2048 counts/rev)")
        ax.plot(t, q_resimulated[:, j], color=RESIMULATED, lw=1.0, ls="--",
                label="re-simulated with the identified parameters")
        if horizon is not None and horizon < t[-1]:
            ax.axvspan(horizon, t[-1], color="0.9", lw=0, zorder=0,
                       label=f"off by > {tolerance:g} rad (from {horizon:.2f} s)")
        ax.text(0.995, 0.03, f"free-run fit {fit_percent[j]:.1f} %", transform=ax.transAxes,
                ha="right", va="bottom", fontsize=9,
                bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.margins(x=0.01, y=0.14)  # room for the fit box below the curves
    ax_arm.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, fontsize=8.5,
                  frameon=False, borderaxespad=0.2)
    both = np.concatenate([q_measured[:, 1], q_resimulated[:, 1]])
    if both.max() - both.min() > np.pi:
        # Mark the upright positions (multiples of 2 pi) when the pendulum goes over the top.
        for k in range(int(np.ceil(both.min() / (2 * np.pi))),
                       int(np.floor(both.max() / (2 * np.pi))) + 1):
            ax_pend.axhline(2 * np.pi * k, color="0.45", lw=0.8, ls=":", zorder=1)
            ax_pend.annotate("upright", (t[0], 2 * np.pi * k), xytext=(2, 2),
                             textcoords="offset points", ha="left", va="bottom",
                             fontsize=8, color="0.35")
    ax_arm.tick_params(labelbottom=False)
    ax_pend.set_xlabel("time [s]")
    ax_arm.set_title("Measured angles vs re-simulation with the identified parameters",
                     pad=22)

    err = np.abs(np.asarray(relative_error, dtype=float))
    shown = np.maximum(err, 1e-12)  # a log axis cannot show an exact zero
    x = np.arange(len(names))
    ax_err.bar(x, 100 * shown, color="#4c72b0", width=0.6)
    for xi, e in zip(x, err, strict=True):
        ax_err.annotate(f"{100 * e:.2g} %", (xi, 100 * max(e, 1e-12)), ha="center",
                        va="bottom", xytext=(0, 2), textcoords="offset points", fontsize=9)
    ax_err.set_yscale("log")
    ax_err.set_ylim(100 * shown.min() / 5, 100 * shown.max() * 5)
    ax_err.set_xticks(x, [n.replace("_", " ") for n in names])
    ax_err.set_ylabel("|relative error| [%]")
    ax_err.set_title("Identified vs true parameters (energy method, Savitzky-Golay velocities)")
    ax_err.grid(axis="y", which="both", alpha=0.3)

    fig.suptitle("sysid-jax demo: simulated QUBE-Servo 2, 10 s at 1 kHz, saturated swing input",
                 fontsize=12, fontweight="bold")
    return write_figure(fig, path)
