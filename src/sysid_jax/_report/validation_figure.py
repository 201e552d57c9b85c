"""The validation figure: measured, simulated and k-step-predicted angles, residuals beneath,
and the residual tests (matplotlib, imported only when a figure is drawn; drawn on an Agg canvas,
without `pyplot`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def validation_figure(validation, path: str | os.PathLike, title: str | None = None) -> Path:
    """Draw `validation` (a `Validation` from `sysid_jax._judge.validate.validate`) to `path`.

    Layout, one column per joint (arm, pendulum): angles (measured, free run, k-step
    prediction, lab convention), the residuals used by the tests, and their autocorrelation
    and input cross-correlation against the confidence band.

    **Returns:** the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .figure import write_figure

    val = validation
    t = val.t - val.t[0]
    k = val.horizon_samples
    fig = Figure(figsize=(12, 11), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 2)
    joints = ("arm q1", "pendulum q2")
    for j, name in enumerate(joints):
        ax = axes[0, j]
        ax.plot(t, val.q_measured[:, j], color="k", lw=1.2, label="measured")
        ax.plot(t, val.q_simulated[:, j], color="tab:blue", lw=0.9,
                label=f"free run (fit {val.fit_simulation[j]:.1f} %)")
        ax.plot(t, val.q_predicted[:, j], color="tab:orange", lw=0.9, ls="--",
                label=f"{val.horizon:.3g} s ahead (fit {val.fit_prediction[j]:.1f} %)")
        lo, hi = np.nanmin(val.q_measured[:, j]), np.nanmax(val.q_measured[:, j])
        pad = 0.5 * (hi - lo) + 1e-3
        ax.set_ylim(lo - pad, hi + pad)  # a diverging free run must not hide the data
        ax.set_title(f"{name} [rad]")
        ax.legend(loc="upper right", fontsize=8)

        ax = axes[1, j]
        tr = t[k:] if val.residual_kind == "prediction" else t
        ax.plot(tr, val.residuals[:, j], color="tab:red", lw=0.7)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(f"{name}: {val.residual_kind} residual [rad]")
        ax.set_xlabel("time [s]")

        pos = val.lags >= 0
        ax = axes[2, j]
        ax.stem(val.lags[pos], val.autocorrelation[j, pos], basefmt=" ")
        ax.axhspan(-val.band, val.band, color="tab:green", alpha=0.2,
                   label=f"{100 * val.confidence:g} % band")
        ax.set_title(f"{name}: residual autocorrelation "
                     f"({'white' if val.white[j] else 'not white'})")
        ax.set_xlabel("lag [samples]")
        ax.legend(loc="upper right", fontsize=8)

        ax = axes[3, j]
        ax.stem(val.lags, val.crosscorrelation[j], basefmt=" ")
        ax.axhspan(-val.band, val.band, color="tab:green", alpha=0.2)
        ax.set_title(f"{name}: cross-correlation with the input "
                     f"({'independent' if val.independent[j] else 'correlated'})")
        ax.set_xlabel("lag [samples] (input leads residual for positive lags)")
    if title:
        fig.suptitle(title)
    return write_figure(fig, path)
