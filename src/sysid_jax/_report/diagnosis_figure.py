"""The diagnosis figure: where the gap lies, which effect closes it, and by how much."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np


def diagnosis_figure(diag, path, title: str = "") -> Path:
    """Four panels: held-out k-step error over time (nominal and final model); the gap by state
    region; its spectrum; the candidates' held-out gap reductions. Writes `path` (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .demo_figure import write_figure

    s = diag._series
    W = s["windows"]
    t = W.t[:, W.observe + 1:]
    fig = Figure(figsize=(12, 8.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(2, 2)
    # Wrapped to the figure's width: a title line longer than it would be cut at the edges.
    head = textwrap.fill(f"sysid-jax diagnose{': ' + title if title else ''}", 150)
    fig.suptitle(head + "\n" + textwrap.fill(diag.conclusion, 150), fontsize=10)

    a = ax[0, 0]
    for err, label, style in ((s["e_nominal"], "nominal model", "-"),
                              (s["e_final"], "with " + (" + ".join(diag.verdict) or "nothing"),
                               "--")):
        rms = 1e3 * np.sqrt(np.mean(err**2, axis=(1, 2)))
        a.plot(t[:, 0], rms, style, marker="o", ms=3, label=label)
    a.set_xlabel("start of prediction [s] (held-out data)")
    a.set_ylabel("k-step error RMS [mrad]")
    a.set_title(f"held-out gap over time ({diag.settings['horizon_s']:g} s horizon)")
    a.set_yscale("log")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)

    a = ax[0, 1]
    regions = diag.where["regions"][:10]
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
    freq = diag.where["frequency"]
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
    eff = diag.effects
    red = [100 * e["reduction"] for e in eff]
    colors = ["tab:green" if e["selected"] else ("tab:orange" if e["evidence"]["passes"]
                                                  else "tab:gray") for e in eff]
    a.barh(range(len(eff))[::-1], red, color=colors)
    a.set_yticks(range(len(eff))[::-1], [f"{e['name']} (z={e['evidence']['z']:.1f})"
                                         for e in eff], fontsize=8)
    a.axvline(100 * diag.settings["min_reduction"], color="k", ls=":", lw=0.8)
    a.set_xlabel("held-out gap reduction once added [%] (green: selected)")
    a.set_title("which: candidate effects, first round")
    a.grid(alpha=0.3, axis="x")
    return write_figure(fig, path)
