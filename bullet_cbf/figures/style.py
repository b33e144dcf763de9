"""The one style of every figure: rc parameters, the fixed colours, and how a figure is
saved (PNG at :data:`DPI` and PDF).  Headless: matplotlib's ``Agg`` backend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

DPI = 200
"""Resolution of the PNGs [dots per inch]."""

EGO_COLOUR = "#1f4fd8"
"""The ego's colour in every figure (blue, as in the top-down renders)."""

STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.bbox": "tight",
}


METHOD_COLOURS = {"impact_aware": EGO_COLOUR, "cbf_qp": "#d8401f"}
"""Fixed colours of the paper's two ego methods (the same in every figure)."""
OTHER_COLOURS = ["#2a9d3c", "#8c4fd8", "#c98a00", "#555555"]


def save_figure(fig: plt.Figure, out: Path, stem: str) -> list[Path]:
    """Save ``fig`` as ``out/stem.png`` (DPI) and ``out/stem.pdf``, close it, return both."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.png", out / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=DPI)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def others_colours(n: int) -> list[Any]:
    """``n`` colours for the cars other than the ego (tab10 without the ego's blue)."""
    cmap = plt.get_cmap("tab10")
    palette = [cmap(k) for k in (3, 1, 2, 4, 5, 6, 8, 9, 7)]  # tab10 without the ego's blue
    return [palette[k % len(palette)] for k in range(n)]
