"""The diagnosis figure: where the gap lies, which effect closes it, and by how much."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

#: Most residual samples drawn per discovered-torque panel (a 10 s, 1 kHz log has 10 000).
MAX_SCATTER = 5000

#: Units of the variables a discovered torque can depend on.
_UNITS = {"q1": "rad", "q2": "rad", "q1d": "rad/s", "q2d": "rad/s", "v": "V"}


def diagnosis_figure(diag, path, title: str = "", *, advice=None) -> Path:
    """Four panels: held-out k-step error over time (nominal and final model); the gap by state
    region; its spectrum; the candidates' held-out gap reductions. Then one panel per
    discovered residual torque (`diag.unexplained["discovered"]`): the final model's residual
    against the variable it depends on most, with the discovered torque over it. Writes `path`
    (PNG). `advice` says a suggested setting in the title's conclusion (`Diagnosis.to_json`).
    """
    from .figure import write_figure

    return write_figure(_figure(diag, title, advice), path)


def _figure(diag, title: str, advice=None):
    """The figure of `diagnosis_figure`, not yet written."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    report = diag.to_json(advice)
    s = diag._series
    # Diagnoses from before discovery have no "discovered" series: the four panels alone.
    found = s.get("discovered", [])
    extra = (len(found) + 1) // 2
    W = s["windows"]
    t = W.t[:, W.observe + 1:]
    fig = Figure(figsize=(12, 8.5 + 3.6 * extra), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2 + extra, 2)
    ax = np.array([[fig.add_subplot(grid[i, j]) for j in range(2)] for i in range(2)])
    # Wrapped to the figure's width: a title line longer than it would be cut at the edges.
    head = textwrap.fill(f"sysid-jax diagnose{': ' + title if title else ''}", 150)
    fig.suptitle(head + "\n" + textwrap.fill(report["conclusion"], 150), fontsize=10)

    a = ax[0, 0]
    with_ = "with " + (" + ".join(report["verdict"]) or "nothing")
    for err, label, style in ((s["e_nominal"], "nominal model", "-"),
                              (s["e_final"], with_, "--")):
        rms = 1e3 * np.sqrt(np.mean(err**2, axis=(1, 2)))
        a.plot(t[:, 0], rms, style, marker="o", ms=3, label=label)
    a.set_xlabel("start of prediction [s] (held-out data)")
    a.set_ylabel("k-step error RMS [mrad]")
    a.set_title(f"held-out gap over time ({report['settings']['horizon_s']:g} s horizon)")
    a.set_yscale("log")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)

    a = ax[0, 1]
    regions = report["where"]["regions"][:10]
    if regions:
        labels = [f"{r['equation']}: {r['label']}" for r in regions][::-1]
        vals = [1e3 * r["mean"] for r in regions][::-1]
        colors = ["tab:red" if abs(r["z"]) > 3 else "tab:gray" for r in regions][::-1]
        a.barh(range(len(vals)), vals, color=colors)
        a.set_yticks(range(len(vals)), labels, fontsize=7)
    a.axvline(0, color="k", lw=0.8)
    a.set_xlabel("mean k-step error [mrad] (red: > 3 standard errors)")
    a.set_title("where: nominal model's gap by state region")
    a.grid(alpha=0.3, axis="x")

    a = ax[1, 0]
    freq = report["where"]["frequency"]
    width = 0.38
    for j, (joint, rows) in enumerate(freq.items()):
        x = np.arange(len(rows)) + (j - 0.5) * width
        a.bar(x, [100 * r["power_share"] for r in rows], width, label=joint)
    bands = next(iter(freq.values()))
    a.set_xticks(range(len(bands)), [f"{b['band_hz'][0]:g}-{b['band_hz'][1]:g} Hz"
                                     if b["band_hz"][1] else f"> {b['band_hz'][0]:g} Hz"
                                     for b in bands])
    a.set_ylabel("share of k-step error power [%]")
    a.set_title("where: frequency")
    a.legend(fontsize=8)
    a.grid(alpha=0.3, axis="y")

    a = ax[1, 1]
    eff = [e for e in report["effects"] if e["evidence"]["refitted"]]
    red = [100 * e["reduction"] for e in eff]
    colors = ["tab:green" if e["selected"] else ("tab:orange" if e["evidence"]["passes"]
                                                  else "tab:gray") for e in eff]
    a.barh(range(len(eff))[::-1], red, color=colors)
    a.set_yticks(range(len(eff))[::-1], [f"{e['name']} (z={e['evidence']['z']:.1f})"
                                         for e in eff], fontsize=8)
    a.axvline(100 * report["settings"]["min_reduction"], color="k", ls=":", lw=0.8)
    a.set_xlabel("held-out gap reduction once added [%] (green: selected)")
    a.set_title("which: candidate effects refitted in the first round")
    a.grid(alpha=0.3, axis="x")

    entries = report["unexplained"]["discovered"] if found else []
    if len(entries) != len(found):
        raise ValueError(f"`diag._series['discovered']` has {len(found)} items but "
                         f"`diag.unexplained['discovered']` {len(entries)}: they must be one "
                         "per discovered torque, in the same order")
    for i, (series, entry) in enumerate(zip(found, entries)):
        # An odd last panel spans both columns rather than leaving a blank beside it.
        cell = grid[2 + i // 2, :] if i == len(found) - 1 and i % 2 == 0 else \
            grid[2 + i // 2, i % 2]
        _discovered_panel(fig.add_subplot(cell), series, entry)
    return fig


def _discovered_panel(a, series: dict, entry: dict) -> None:
    """One discovered torque over the residual it explains, against its main variable."""
    x, torque = np.asarray(series["x"]), np.asarray(series["torque"])
    residual = np.asarray(series["residual"])
    if not x.shape == torque.shape == residual.shape or x.ndim != 1:
        raise ValueError("a discovered series needs `x`, `torque` and `residual` of one shape "
                         f"(samples,), got {x.shape}, {torque.shape} and {residual.shape}")
    # A fixed random subset rather than every k-th sample: a stride can alias with periodic
    # motion and draw only some phases of it.
    n = len(x)
    pick = (np.sort(np.random.default_rng(0).choice(n, MAX_SCATTER, replace=False))
            if n > MAX_SCATTER else np.arange(n))
    name = series["x_name"]
    a.plot(x[pick], residual[pick], ".", ms=2, color="tab:gray", alpha=0.25,
           label="final model's residual (filtered accelerations)")
    # The residual's mean per bin of x: the noise hides the shape a curve should follow.
    # 80 bins: 10 a period of a harmonic 8 per turn, when x spans a turn
    edges = np.linspace(x.min(), x.max(), 81)
    where = np.clip(np.digitize(x, edges) - 1, 0, len(edges) - 2)
    count = np.bincount(where, minlength=len(edges) - 1)
    sums = np.bincount(where, weights=residual, minlength=len(edges) - 1)
    full = count > 0
    centres = 0.5 * (edges[1:] + edges[:-1])
    a.plot(centres[full], sums[full] / count[full], "o", ms=3, color="k",
           label=f"residual, mean per bin of {name}")
    alone = list(entry["features"]) == [name]
    order = np.argsort(x)
    if alone:
        a.plot(x[order], torque[order], "-", color="tab:red", lw=1.8, label="discovered torque")
    else:
        # It depends on other variables too: against x alone it is a band, not a curve.
        others = ", ".join(f for f in entry["features"] if f != name)
        a.plot(x[pick], torque[pick], ".", ms=2, color="tab:red", alpha=0.5,
               label=f"discovered torque (also depends on {others})")
    unit = _UNITS.get(name)
    a.set_xlabel(f"{name} [{unit}]" if unit else name)
    a.set_ylabel(f"{series['joint']} generalised torque [V-equivalent]")
    a.set_title(textwrap.fill(f"{entry['joint']}: {entry['description']} (removes "
                              f"{100 * entry['reduction']:.0f} % of the remaining gap)", 80),
                fontsize=9)
    # The scatter's tails set no scale: the view follows the binned means and the torque.
    shown = np.concatenate([sums[full] / count[full], torque])
    lo, hi = np.percentile(np.concatenate([shown, residual[pick]]), [1, 99])
    lo, hi = min(lo, shown.min()), max(hi, shown.max())
    pad = 0.1 * (hi - lo) or 1.0
    a.set_ylim(lo - pad, hi + pad)
    a.legend(fontsize=7, loc="best")
    a.grid(alpha=0.3)
