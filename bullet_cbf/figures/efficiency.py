"""The paper's Fig. 3 for one representative paired seed of the efficiency experiment.

:func:`representative_figure` picks the paired seed of the efficiency scenario whose
paired gain is the median one (over the seeds where both egos finished), re-runs it
with each ego (the trials are deterministic: the same rows as the batch), and
writes ``figures/representative_seed.csv`` (per method, tick and car: speed,
command, nominal speed, distance to the ego) and the figure drawn from that file
(:func:`draw`): speed profiles, the other cars' command deviation u − ū, and the
distance to the ego with R_safe.  ``bullet-cbf plot`` redraws it from the CSV
without running anything.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

FIGURE_KEY = "hocbf/ramp_merge_cautious"
"""The grid key whose representative seed is drawn (when it was run)."""
CSV_NAME = "representative_seed.csv"
COLUMNS = ["method", "t", "vehicle", "speed", "cmd_speed", "nominal_speed", "distance_to_ego"]


def pick_seed(base: list[dict[str, Any]], other: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The base row of the seed with the median paired gain among seeds both finished."""
    mine = {r["index"]: r for r in other if r.get("task_time") is not None}
    pairs = [
        (r["task_time"] - mine[r["index"]]["task_time"], r["index"], r)
        for r in base
        if r.get("task_time") is not None and r["index"] in mine
    ]
    if not pairs:
        return None
    pairs.sort(key=lambda p: (p[0], p[1]))
    return pairs[(len(pairs) - 1) // 2][2]


def record(scenario: Any, seed: int, method: str, controllers: dict[str, str],
           duration: float | None) -> list[dict[str, Any]]:  # fmt: skip
    """Rows of ``COLUMNS`` for one run of ``scenario`` with ``controllers``."""
    from bullet_cbf.sim import Simulation, Tick

    out = []
    with Simulation(scenario, seed=seed, controllers=controllers, duration=duration) as sim:
        ego = sim.observer

        def rows_of(tick: Tick) -> None:
            rows = {r["vehicle"]: r for r in tick.rows}
            e = np.array([rows[ego]["x"], rows[ego]["y"]])
            for v, r in rows.items():
                dist = float(np.hypot(r["x"] - e[0], r["y"] - e[1]))
                out.append({
                    "method": method, "t": r["t"], "vehicle": v, "speed": r["speed"],
                    "cmd_speed": r["cmd_speed"], "nominal_speed": r["nominal_speed"],
                    "distance_to_ego": None if v == ego else dist,
                })  # fmt: skip

        sim.run(rows_of, keep=False)
        radius = sim.agents[ego].radius
        task = sim.summary()["completion_time"]["task"]
    for row in out:
        row["safety_radius"], row["task_time"] = radius, task
    return out


def representative_figure(
    out: Path, grid: dict[tuple[str, str], list[dict[str, Any]]], scenarios: dict[str, Any],
    methods: dict[str, dict[str, str]], duration: float | None = None,
) -> dict[str, Path]:  # fmt: skip
    """Re-run the representative seed with both egos (``methods``: method name →
    controller overrides, ``cbf_qp`` and ``impact_aware``); write the CSV and the figure."""
    from bullet_cbf.sim.output import rows_csv, write_atomic

    key = FIGURE_KEY if (FIGURE_KEY, "cbf_qp") in grid else next(iter(scenarios))
    if (key, "cbf_qp") not in grid or (key, "impact_aware") not in grid:
        return {}
    row = pick_seed(grid[key, "cbf_qp"], grid[key, "impact_aware"])
    if row is None:
        return {}
    rows = []
    for method, controllers in methods.items():
        rows += record(scenarios[key], row["trial_seed"], method, controllers, duration)
    folder = out / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    cols = [*COLUMNS, "safety_radius", "task_time"]
    write_atomic(folder / CSV_NAME, rows_csv(rows, cols))
    title = f"{key}, trial {row['index']} (seed {row['trial_seed']})"
    paths = draw(folder / CSV_NAME, folder, title)
    return {"figure_png": paths[0], "figure_pdf": paths[1], "figure_csv": folder / CSV_NAME}


def _read(path: Path) -> list[dict[str, Any]]:
    from bullet_cbf.figures.reading import read_table

    numbers = ("t", "speed", "cmd_speed", "nominal_speed", "safety_radius")
    return read_table(path, ("method", "vehicle", "distance_to_ego", *numbers), numbers)


def draw(path: Path, folder: Path, title: str = "") -> list[Path]:
    """Fig. 3 from a ``representative_seed.csv``: speeds, the others' command deviation,
    and the distance to the ego with R_safe (both egos, on the same seed)."""
    from bullet_cbf.figures.style import METHOD_COLOURS, STYLE, plt, save_figure

    data = _read(path)
    methods = list(dict.fromkeys(r["method"] for r in data))
    vehicles = list(dict.fromkeys(r["vehicle"] for r in data))
    ego = next(r["vehicle"] for r in data if r["distance_to_ego"] == "")
    radius = float(data[0]["safety_radius"])

    def series(method: str, vehicle: str, col: str) -> tuple[np.ndarray, np.ndarray]:
        sel = [r for r in data if r["method"] == method and r["vehicle"] == vehicle]
        return np.array([float(r["t"]) for r in sel]), np.array([float(r[col]) for r in sel])

    styles = {v: ls for v, ls in zip(vehicles, ["-", "--", ":", "-."] * 4, strict=False)}
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(3, 1, figsize=(6.4, 6.6), sharex=True)
        for m in methods:
            colour = METHOD_COLOURS.get(m, "0.3")
            task = next((r["task_time"] for r in data if r["method"] == m), "")
            for v in vehicles:
                t, s = series(m, v, "speed")
                label = f"{v} ({'ego: ' + m if v == ego else 'with ' + m + ' ego'})"
                axes[0].plot(t, s, color=colour, ls=styles[v], lw=1.3, label=label)
                if v != ego:
                    _, u = series(m, v, "cmd_speed")
                    _, nominal = series(m, v, "nominal_speed")
                    axes[1].plot(t, u - nominal, color=colour, ls=styles[v], lw=1.2,
                                 label=f"{v}, {m} ego")  # fmt: skip
                    _, d = series(m, v, "distance_to_ego")
                    axes[2].plot(t, d, color=colour, ls=styles[v], lw=1.3, label=f"{v}, {m} ego")
            if task:
                for ax in axes:
                    ax.axvline(float(task), color=colour, lw=0.8, alpha=0.6)
        axes[2].axhline(radius, color="k", ls="--", lw=1.0, label=f"R_safe = {radius:g} m")
        axes[0].set(ylabel="speed [m/s]", title=title)
        axes[1].set(ylabel="u − ū of the others [m/s]")
        axes[2].set(ylabel="distance to ego [m]", xlabel="time [s] (vertical lines: task done)")
        axes[2].set_ylim(bottom=0.0)
        for ax in axes:
            ax.legend(loc="best", framealpha=0.9, fontsize=7)
        fig.tight_layout()
        return save_figure(fig, folder, "representative_seed")
