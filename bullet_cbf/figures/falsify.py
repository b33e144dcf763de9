"""Figures of a falsify folder, from its files alone (``evaluations.csv``, ``manifest.json``
and the run folders ``counterexamples/01/`` and ``counterexamples/unperturbed/``): no
scenario is loaded and no controller imported.

* ``convergence`` — every evaluation's objective (violations red) and the best so far
  against the number of evaluations, with the violation threshold (0: h = 0, d = R,
  TTC = 0, STL robustness 0) marked;
* ``counterexample`` — the worst evaluation's trial beside the unperturbed scenario at
  the same seed: top-down paths with the cars' footprints at the closest moment, and
  h of that pair over time in both.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf.figures.style import DPI, EGO_COLOUR, STYLE, others_colours, plt, save_figure

THRESHOLD = {
    "min_h": "h = 0 (d = R)",
    "min_distance": "d = R",
    "min_ttc": "TTC = 0",
    "stl": "robustness 0",
}
UNITS = {"min_h": "min h [-]", "min_distance": "min d − R [m]", "min_ttc": "min TTC [s]"}


def _number(v: Any) -> float:
    if v is None or v == "":
        return math.nan
    return float(v)


def convergence_figure(rows: list[dict[str, Any]], objective: str, title: str) -> plt.Figure:
    """The convergence figure of evaluation rows (dicts, or evaluations.csv's text cells)."""
    rows = sorted(rows, key=lambda r: int(r["number"]))
    n = np.arange(1, len(rows) + 1)
    value = np.array([_number(r["objective"]) for r in rows])
    bad = np.array([str(r["violation"]).lower() == "true" for r in rows])
    best = np.fmin.accumulate(np.where(np.isnan(value), np.inf, value))
    best[np.isinf(best)] = np.nan
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(6.4, 3.4))
        ax.plot(n[~bad], value[~bad], ".", color="0.55", ms=4, label="an evaluation")
        if bad.any():
            ax.plot(n[bad], value[bad], "x", color="#d8401f", ms=5, mew=1.5, label="a violation")
        ax.step(n, best, where="post", color=EGO_COLOUR, lw=1.8, label="best so far")
        ax.axhline(0.0, color="k", ls="--", lw=1.0, label=THRESHOLD.get(objective, "0"))
        finite = value[np.isfinite(value)]
        if finite.size:
            lo, hi = float(finite.min()), float(np.percentile(finite, 95))
            pad = 0.08 * max(hi - min(lo, 0.0), 1e-3)
            ax.set_ylim(min(lo, 0.0) - pad, max(hi, 0.0) + pad)
        ax.set(
            xlabel="evaluations",
            ylabel=UNITS.get(objective, f"objective ({objective})"),
            title=f"Falsification — {title}",
        )
        ax.set_xlim(0.5, max(len(rows), 1) + 0.5)
        ax.legend(loc="upper right", framealpha=0.9)
        fig.tight_layout()
    return fig


def save_convergence(rows: list[dict[str, Any]], objective: str, title: str, path: Path) -> Path:
    """The convergence figure as one PNG at ``path`` (a falsify folder's convergence.png)."""
    fig = convergence_figure(rows, objective, title)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def counterexample_figure(cx: Path, base: Path, title: str) -> plt.Figure:
    """Counterexample 01's run folder ``cx`` beside the unperturbed run ``base``."""
    from bullet_cbf.figures.reading import read_trajectory

    runs = [("unperturbed scenario", base), ("counterexample 01", cx)]
    data = [
        (label, read_trajectory(f), json.loads((f / "summary.json").read_text()))
        for label, f in runs
    ]
    pair = data[1][2].get("min_h_pair") or list(data[1][1])[:2]
    limits = _limits([(traj, summary) for _, traj, summary in data])
    dx, dy = (hi - lo for lo, hi in limits)
    panel = 4.6  # width of one top-down panel [in]; its height keeps the aspect 1:1
    tall = min(max(panel * dy / dx, 1.6), panel)
    with plt.rc_context(STYLE):
        fig = plt.figure(figsize=(2 * panel + 0.6, tall + 3.4))
        grid = fig.add_gridspec(2, 2, height_ratios=[tall + 0.6, 2.4])
        h_ax = fig.add_subplot(grid[1, :])
        xy_axes = [fig.add_subplot(grid[0, k]) for k in range(2)]
        for k, (ax, (label, traj, summary)) in enumerate(zip(xy_axes, data, strict=True)):
            _paths(ax, traj, summary, summary.get("min_h_pair") or pair)  # its own closest pair
            ax.set(
                xlim=limits[0],
                ylim=limits[1],
                xlabel="x [m]",
                ylabel="y [m]" if k == 0 else None,
                title=f"{label}: min h {summary.get('min_h', math.nan):.3f} "
                f"({'-'.join(summary.get('min_h_pair') or [])}, t = {summary.get('min_h_t')} s)",
            )
            ax.set_aspect("equal", adjustable="box")
            style = "--" if k == 0 else "-"
            h_ax.plot(
                *_pair_h(traj, summary, pair),
                style,
                color="0.25" if k == 0 else "#d8401f",
                lw=1.5,
                label=label,
            )
        h_ax.axhline(0.0, color="k", ls=":", lw=1.0, label="h = 0 (d = R)")
        h_ax.set(
            xlabel="time t [s]",
            ylabel=f"h of {pair[0]}–{pair[1]} [-]",
            title="counterexample 01's closest pair: h = (d² − R²)/R² in both runs (above: "
            "each run's closest pair at its closest moment)",
        )
        hs = [_pair_h(traj, s, pair)[1] for _, traj, s in data]
        # up to 4, or far enough to show the unperturbed run's closest value of that pair
        top = min(float(np.nanmax(np.concatenate(hs))), max(4.0, 1.3 * float(np.nanmin(hs[0]))))
        h_ax.set_ylim(min(-0.1, float(np.nanmin(np.concatenate(hs))) - 0.1), top)
        if top > 6.0:  # far apart in one run: linear near the boundary, logarithmic above
            h_ax.set_yscale("symlog", linthresh=1.0, linscale=2.0)
        h_ax.legend(loc="upper right", framealpha=0.9)
        xy_axes[1].legend(loc="best", framealpha=0.9, fontsize=7)
        fig.suptitle(title)
        fig.tight_layout()
    return fig


WINDOW = 2.0
"""The top-down panels show where the cars were within this long of each run's closest
approach [s] (the interaction, not the whole route)."""


def _limits(runs: list[tuple[dict[str, Any], dict[str, Any]]]) -> tuple[tuple[float, float], ...]:
    xs, ys = [], []
    for traj, summary in runs:
        t0 = summary.get("min_h_t")
        for c in traj.values():
            near = np.ones(len(c["t"]), bool) if t0 is None else np.abs(c["t"] - t0) <= WINDOW
            xs.append(c["x"][near])
            ys.append(c["y"][near])
    x, y = np.concatenate(xs), np.concatenate(ys)
    pad = 8.0  # [m]: a safety radius and a half car around the paths
    return (
        (float(np.nanmin(x)) - pad, float(np.nanmax(x)) + pad),
        (float(np.nanmin(y)) - pad, float(np.nanmax(y)) + pad),
    )


def _paths(ax: plt.Axes, traj: dict[str, Any], summary: dict[str, Any], pair: list[str]) -> None:
    from matplotlib.patches import Polygon

    from bullet_cbf.metrics import footprint_corners
    from bullet_cbf.world.vehicle import CarParams

    car = CarParams()
    ids = list(traj)
    colours = dict(zip(ids[1:], others_colours(len(ids) - 1), strict=True)) | {ids[0]: EGO_COLOUR}
    t_min = summary.get("min_h_t")
    for vid, c in traj.items():
        ax.plot(c["x"], c["y"], color=colours[vid], lw=1.6 if vid in pair else 0.8, label=vid)
        ax.plot(c["x"][0], c["y"][0], "o", color=colours[vid], ms=3)
        if t_min is None:
            continue
        k = int(np.argmin(np.abs(c["t"] - t_min)))
        corners = footprint_corners(
            c["x"][k : k + 1], c["y"][k : k + 1], c["yaw"][k : k + 1], car.length, car.width
        )[0]
        ax.add_patch(Polygon(corners, closed=True, fc=colours[vid], ec="k", lw=0.6, alpha=0.8))
    if t_min is not None and pair[0] in traj and pair[1] in traj:
        a, b = traj[pair[0]], traj[pair[1]]
        ka, kb = (int(np.argmin(np.abs(c["t"] - t_min))) for c in (a, b))
        radius = (summary.get("safety_radius") or {}).get(pair[0])
        if radius:
            ax.add_patch(
                plt.Circle((a["x"][ka], a["y"][ka]), radius, fill=False, ls="--", lw=0.8, ec="k")
            )
        ax.plot([a["x"][ka], b["x"][kb]], [a["y"][ka], b["y"][kb]], "k-", lw=0.8)


def _pair_h(
    traj: dict[str, Any], summary: dict[str, Any], pair: list[str]
) -> tuple[np.ndarray, np.ndarray]:
    a, b = traj[pair[0]], traj[pair[1]]
    n = min(len(a["t"]), len(b["t"]))
    radii = summary.get("safety_radius") or {}
    r = min(radii.get(pair[0], 6.0), radii.get(pair[1], 6.0))
    d2 = (a["x"][:n] - b["x"][:n]) ** 2 + (a["y"][:n] - b["y"][:n]) ** 2
    return a["t"][:n], (d2 - r * r) / (r * r)


def read_evaluations(folder: Path) -> list[dict[str, str]]:
    """A falsify folder's ``evaluations.csv`` as text cells."""
    import csv

    from bullet_cbf.falsify.folder import EVALUATIONS

    with open(Path(folder) / EVALUATIONS, newline="") as fh:
        return list(csv.DictReader(fh))


def plot_falsify_folder(folder: Path, out: Path) -> list[Path]:
    """``bullet-cbf plot`` of a falsify folder: convergence, and the counterexample
    beside the unperturbed scenario when the folder holds their run folders."""
    from bullet_cbf.falsify.folder import COUNTEREXAMPLES, UNPERTURBED, read_manifest

    manifest = read_manifest(folder)
    ident = manifest["identity"]
    title = f"{ident['space']} ({ident['sampler']}, seed {ident['seed']})"
    written = save_figure(
        convergence_figure(read_evaluations(folder), manifest["objective"], title),
        out,
        "convergence",
    )
    cx, base = folder / COUNTEREXAMPLES / "01", folder / COUNTEREXAMPLES / UNPERTURBED
    if (cx / "trajectory.csv").exists() and (base / "trajectory.csv").exists():
        fig = counterexample_figure(cx, base, f"Counterexample 01 of {title}")
        written += save_figure(fig, out, "counterexample")
    return written


SAMPLER_COLOURS = {"random": "0.45", "tpe": EGO_COLOUR, "cmaes": "#d8401f"}


def save_convergence_by_sampler(
    curves: dict[str, list[list[float]]], objective: str, title: str, out: Path
) -> Path:
    """Best objective so far per sampler: the median over its searches and the min–max
    band, into ``out/figures/convergence_by_sampler.png`` (and ``.pdf``)."""
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        for sampler, runs in curves.items():
            if not runs:
                continue
            n = min(len(r) for r in runs)
            y = np.array([r[:n] for r in runs], dtype=float)
            x = np.arange(1, n + 1)
            colour = SAMPLER_COLOURS.get(sampler, "0.2")
            ax.fill_between(x, np.nanmin(y, 0), np.nanmax(y, 0), color=colour, alpha=0.15, lw=0)
            label = f"{sampler} (median of {len(runs)})"
            ax.step(x, np.nanmedian(y, 0), where="post", color=colour, lw=1.8, label=label)
        ax.axhline(0.0, color="k", ls="--", lw=1.0, label=THRESHOLD.get(objective, "0"))
        ax.set(
            xlabel="evaluations",
            ylabel=f"best so far: {UNITS.get(objective, objective)}",
            title=f"Falsification — {title}",
        )
        ax.legend(loc="upper right", framealpha=0.9)
        fig.tight_layout()
        return save_figure(fig, out / "figures", "convergence_by_sampler")[0]
