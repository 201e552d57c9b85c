"""Saving a figure: matplotlib's Agg canvas, without `pyplot` (no global backend state, no
display needed), written all at once so that a failed save leaves no partial file."""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure

from .._data.files import atomic_write

MEASURED = "#1f77b4"
RESIMULATED = "#d62728"


def write_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Save `fig` (drawn on an Agg canvas) to `path`, format by suffix (PNG without one), all at
    once: a failed save leaves no partial file (`atomic_write`). The folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        # "tight": the saved area grows to every text drawn, so nothing is clipped
        fig.savefig(f, format=path.suffix[1:] or None, dpi=dpi, bbox_inches="tight")
    return path
