"""Paper-style figures (matplotlib, headless) from run, batch and reproduce folders.

* A **run** folder (``trajectory.csv`` + ``summary.json``, from ``bullet-cbf run``):
  ``control_deviation`` — commanded minus nominal speed over time per car [m/s]
  (paper Fig. 3c/4c, top); ``distance`` — ego-to-car distance over time [m] with
  the safety radius R_safe dashed and collisions marked (Fig. 3c/4c, bottom);
  ``causality`` — the paper's Fig. 1 (right), the ego learner's CMS index per
  neighbour of the target over time with the truly active intervals shaded, when
  the run wrote ``causality.csv`` (:func:`bullet_cbf.experiments.causality_eval.figure_cms`).
* A **batch** folder (``results.jsonl``) or a **reproduce** folder
  (``<scenario>/<method>/results.jsonl``): ``completion_times`` — the task
  completion time distribution per method (violin, box and every trial as a
  point), the paper's mean ± std beside each method when known.
* A **reproduce alpha-table** folder (``alpha_table.json``, ``trials/results.jsonl``):
  ``alpha_errors`` — every trial's squared α error per method
  (:func:`bullet_cbf.experiments.alpha_table.figures.plot_errors`).

Every figure is written as PNG (200 dpi) and PDF into ``FOLDER/figures``.  Plots are
drawn from the folder's files alone (``summary.json`` records each car's safety radius):
a scenario is never loaded here, because loading imports the controller files it names,
and plotting a results folder someone sent must not run their code.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf.figures.reading import (
    PlotError,
    read_json,
    read_trajectory,
)
from bullet_cbf.figures.style import (  # noqa: F401 (re-exported: the figures' style)
    DPI,
    EGO_COLOUR,
    METHOD_COLOURS,
    OTHER_COLOURS,
    STYLE,
    others_colours,
    plt,
    save_figure,
)


# -- run folders ----------------------------------------------------------------------------
def safety_radius(folder: Path, summary: dict[str, Any], ego: str) -> tuple[float, str]:
    """R_safe of the ego [m] and where it came from.

    ``summary.json`` records it (``safety_radius``); for older folders the run's
    scenario file (:func:`~bullet_cbf.figures.folders.run_scenario_files`) is read as plain
    TOML.  The scenario is never *loaded*: validation imports its controller files, and
    plotting a folder someone sent must not run their code.
    """
    radii = summary.get("safety_radius")
    if isinstance(radii, dict) and _is_number(radii.get(ego)):
        return float(radii[ego]), "summary.json"
    from bullet_cbf.figures.folders import run_scenario_files

    for path, _ in run_scenario_files(folder, summary):
        radius = _radius_in_toml(path, ego)
        if radius is not None:
            return radius, path.name
    from bullet_cbf.scenario import Defaults

    return Defaults().safety_radius, "assumed"


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def _radius_in_toml(path: Path, ego: str) -> float | None:
    """``safety_radius`` of vehicle ``ego`` in a scenario file read as data (or None)."""
    import tomllib

    from bullet_cbf.scenario import Defaults
    from bullet_cbf.scenario.load import MAX_FILE_BYTES, read_regular

    try:
        data = tomllib.loads(read_regular(path, MAX_FILE_BYTES).decode("utf-8"))
        vehicle = next(v for v in data["vehicles"] if v.get("id") == ego)
        radius = vehicle.get("safety_radius", data.get("defaults", {}).get("safety_radius"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, StopIteration):
        return None
    radius = Defaults().safety_radius if radius is None else radius
    return float(radius) if _is_number(radius) else None


def plot_run(folder: Path, out: Path) -> list[Path]:
    """The figures of one run folder (see the module docstring); returns the files."""
    for name in ("trajectory.csv", "summary.json"):
        if not (folder / name).exists():
            raise PlotError(f"{folder}: no {name} (not a run folder)")
    summary = read_json(folder / "summary.json")
    traj = read_trajectory(folder)
    if (folder / "causality.csv").exists():  # every file read before anything is drawn
        from bullet_cbf.figures.causality import read_records

        read_records(folder)
    ids = list(traj)
    ego, others = ids[0], ids[1:]
    colours = dict(zip(others, others_colours(len(others)), strict=True))
    colours[ego] = EGO_COLOUR
    task = (summary.get("completion_time") or {}).get("task")
    title = f"{summary.get('scenario', folder.name)}, seed {summary.get('seed')}"
    written: list[Path] = []
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(6.4, 3.0))
        _deviation_lines(ax, traj, [*others, ego], ego, colours, summary)
        ax.set(
            xlabel="time t [s]",
            ylabel="u − ū  (commanded − nominal) [m/s]",
            title=f"Control deviation — {title}",
        )
        _legend(ax, len(ax.get_legend_handles_labels()[0]))
        written += save_figure(fig, out, "control_deviation")

        r_safe, source = safety_radius(folder, summary, ego)
        fig, ax = plt.subplots(figsize=(6.4, 3.0))
        e = traj[ego]
        top = 0.0
        for vid in others:
            c = traj[vid]
            n = min(len(c["t"]), len(e["t"]))
            d = np.hypot(e["x"][:n] - c["x"][:n], e["y"][:n] - c["y"][:n])
            ax.plot(e["t"][:n], d, color=colours[vid], lw=1.2, label=f"{ego}–{vid}")
            top = max(top, float(np.nanmin(d)))
        note = " (assumed)" if source == "assumed" else ""
        ax.axhline(r_safe, color="k", ls="--", lw=1.2, label=f"R_safe = {r_safe:g} m{note}")
        hits = [c for c in summary.get("collisions", []) if ego in (c.get("a"), c.get("b"))]
        for k, hit in enumerate(hits):
            ax.plot(
                hit["t"],
                0.0,
                "rx",
                ms=8,
                mew=2,
                clip_on=False,
                label="collision" if k == 0 else None,
            )
        if task is not None:
            ax.axvline(task, color="0.3", ls=":", lw=1.0, label=f"task done ({task:.2f} s)")
        # the interaction is near R_safe: far-away cars would squash it to a line
        ax.set_ylim(0.0, max(8.0 * r_safe, 1.3 * top))
        ax.set(
            xlabel="time t [s]", ylabel="distance to ego [m]", title=f"Inter-car distance — {title}"
        )
        _legend(ax, len(ids) + 1)
        written += save_figure(fig, out, "distance")

        if (folder / "causality.csv").exists():
            from bullet_cbf.experiments.causality_eval import figure_cms

            png = figure_cms(folder, out / "causality.png", title=f"CMS — {title}")
            written += [png, png.with_suffix(".pdf")]
    return written


SILENT = 0.05
"""A car whose |u − ū| stays below this [m/s] is drawn once with the others like it."""


def _deviation_lines(
    ax: plt.Axes,
    traj: dict[str, dict[str, np.ndarray]],
    order: list[str],
    ego: str,
    colours: dict[str, Any],
    summary: dict[str, Any],
) -> None:
    """u − ū per car, each line cut at that car's completion (after it a car only pulls
    up at its route's end, which is no interaction); cars that never deviate, or whose
    line equals one already drawn, share one legend entry instead of hiding under it."""
    done = summary.get("completion_time") or {}
    task = done.get("task")
    t_end = max(float(traj[v]["t"][-1]) for v in order)
    silent: list[str] = []
    drawn: list[tuple[str, np.ndarray, np.ndarray]] = []
    labels: dict[str, list[str]] = {}
    for vid in order:
        c = traj[vid]
        keep = (
            c["t"] <= done[vid] + 1e-9 if done.get(vid) is not None else np.ones_like(c["t"], bool)
        )
        t, dev = c["t"][keep], (c["cmd_speed"] - c["nominal_speed"])[keep]
        if vid != ego and np.all(np.abs(np.nan_to_num(dev)) < SILENT):
            silent.append(vid)
            continue
        same = next(
            (
                k
                for k, tk, dk in drawn
                if tk.shape == t.shape and np.all(np.abs(np.nan_to_num(dk - dev)) < SILENT)
            ),
            None,
        )
        if same is not None:
            labels[same].append(vid)
            continue
        drawn.append((vid, t, dev))
        labels[vid] = [vid]
    for vid, t, dev in drawn:
        finished = done.get(vid) is not None
        ax.plot(
            t,
            dev,
            color=colours[vid],
            lw=1.8 if vid == ego else 1.0,
            label=" = ".join(labels[vid]),
            zorder=3 if vid == ego else 2,
            marker="o" if finished else None,
            markevery=[len(t) - 1] if finished and len(t) else None,
            ms=3,
        )
    ax.axhline(0.0, color="0.3", lw=0.8)
    if any(done.get(vid) is not None for vid, _, _ in drawn):
        ax.plot([], [], "o", color="0.3", ms=3, label="completed (the line ends)")
    if silent:
        ax.plot([], [], color="0.3", lw=0.8, label=f"{', '.join(silent)}: 0 throughout")
    if task is not None:
        ax.axvline(task, color="0.3", ls=":", lw=1.0, label=f"task done ({task:.2f} s)")
        if task < t_end:
            ax.axvspan(task, t_end, color="0.5", alpha=0.12, lw=0, label="after the task")
    ax.set_xlim(0.0, t_end)


def _legend(ax: plt.Axes, n: int) -> None:
    if n > 5:  # many cars: a legend row under the plot instead of over the curves
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=min(n, 5), frameon=False)
    else:
        ax.legend(loc="best", framealpha=0.9)


# -- batch / reproduce folders --------------------------------------------------------------
def plot_completion(grid: dict[tuple[str, str], list[dict[str, Any]]], out: Path) -> list[Path]:
    """Completion-time distributions: one panel per scenario, one violin per method."""
    from bullet_cbf.experiments.efficiency import censored_time, paper_efficiency

    scenarios = list(dict.fromkeys(sc for sc, _ in grid))
    rng = np.random.default_rng(0)  # jitter only
    known = list(METHOD_COLOURS)
    rank = {m: (known.index(m) if m in known else len(known), m) for _, m in grid}
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            1, len(scenarios), figsize=(3.4 * len(scenarios) + 0.4, 3.4), squeeze=False
        )
        for ax, sc in zip(axes[0], scenarios, strict=True):
            methods = sorted((m for s, m in grid if s == sc), key=rank.__getitem__)
            paper = paper_efficiency(sc)
            labels = []
            for k, m in enumerate(methods):
                rows = grid[sc, m]
                # censored: an unfinished task counts as the trial's duration (drawn hollow)
                t = np.array([censored_time(r) for r in rows if censored_time(r) is not None])
                missing = sum(r.get("task_time") is None for r in rows)
                colour = METHOD_COLOURS.get(m, OTHER_COLOURS[k % len(OTHER_COLOURS)])
                if t.size > 1:
                    v = ax.violinplot([t], positions=[k], widths=0.7, showextrema=False)
                    for body in v["bodies"]:
                        body.set_facecolor(colour)
                        body.set_alpha(0.25)
                    ax.boxplot(
                        [t],
                        positions=[k],
                        widths=0.18,
                        showfliers=False,
                        medianprops={"color": colour, "lw": 1.5},
                    )
                if t.size:
                    ax.scatter(
                        k + rng.uniform(-0.22, 0.22, t.size),
                        t,
                        s=9,
                        color=colour,
                        alpha=0.7,
                        lw=0,
                        zorder=3,
                    )
                    ax.errorbar(
                        k - 0.42,
                        t.mean(),
                        yerr=t.std(ddof=1) if t.size > 1 else 0,
                        fmt="o",
                        color=colour,
                        ms=5,
                        capsize=3,
                        zorder=4,
                    )
                if m in paper:
                    mean, std = paper[m]
                    ax.errorbar(
                        k + 0.42, mean, yerr=std, fmt="D", color="k", ms=4, capsize=3, zorder=4
                    )
                labels.append(f"{m}\n(n={t.size}" + (f", {missing} not done)" if missing else ")"))
            ax.set_xticks(range(len(methods)), labels)
            ax.set_xlim(-0.7, len(methods) - 0.3)
            form, _, name = sc.rpartition("/")
            ax.set(ylabel="task completion time [s]", title=f"{name} ({form})" if form else name)
            ax.grid(axis="x", visible=False)
        from matplotlib.lines import Line2D

        handles = [
            Line2D([], [], color="0.35", marker="o", ls="", ms=5, label="ours: mean ± std"),
            Line2D([], [], color="0.35", marker=".", ls="", ms=6, label="ours: one trial"),
            Line2D([], [], color="k", marker="D", ls="", ms=4, label="paper: mean ± std"),
        ]
        fig.legend(
            handles=handles, loc="upper center", ncol=3, frameon=False, bbox_to_anchor=(0.5, 1.06)
        )
        fig.tight_layout()
        return save_figure(fig, out, "completion_times")


def plot_folder(folder: Path, out: Path | None = None) -> list[Path]:
    """Every figure that ``folder`` supports, into ``out`` (default ``folder/figures``).

    Only the folder's files are read (never its scenario's controllers); a damaged file
    is a :class:`PlotError` naming the folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise PlotError(f"{folder}: no such folder")
    out = Path(out) if out is not None else folder / "figures"
    from bullet_cbf.batch import BatchError

    try:
        return _plot_folder(folder, out)
    except PlotError:
        raise
    except BatchError as exc:  # a damaged results.jsonl (read_rows names the line)
        raise PlotError(str(exc)) from None
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:  # a damaged file
        raise PlotError(f"{folder}: cannot read its files: {type(exc).__name__}: {exc}") from None


def _plot_folder(folder: Path, out: Path) -> list[Path]:
    from bullet_cbf.batch import RESULTS, read_rows
    from bullet_cbf.experiments.alpha_table.layout import form_folders
    from bullet_cbf.experiments.efficiency import load_grid

    if (folder / "trajectory.csv").exists():
        return plot_run(folder, out)
    from bullet_cbf.falsify.folder import is_falsify_folder

    if is_falsify_folder(folder):
        from bullet_cbf.figures.falsify import plot_falsify_folder

        return plot_falsify_folder(folder, out)
    if (folder / RESULTS).exists():
        ident = read_json(folder / "manifest.json").get("identity")
        if not isinstance(ident, dict) or not isinstance(ident.get("scenario"), str):
            raise PlotError(f"{folder / 'manifest.json'}: no 'identity' of a batch")
        method = (ident.get("controllers") or {}).get("ego") or "scenario controllers"
        return plot_completion({(ident["scenario"], method): read_rows(folder)}, out)
    forms = form_folders(folder)
    if forms:  # one folder per barrier form, or one form's folder itself
        from bullet_cbf.experiments.alpha_table.figures import plot_errors

        if forms == [folder]:
            return plot_errors(read_rows(folder / "trials"), out)
        return [p for f in forms for p in plot_errors(read_rows(f / "trials"), out / f.name)]
    grid = load_grid(folder)
    if grid:
        written = plot_completion(grid, out)
        seed_csv = folder / "figures" / "representative_seed.csv"
        if seed_csv.exists():  # the efficiency experiment's Fig. 3, from its data only
            from bullet_cbf.figures.efficiency import draw

            written += draw(seed_csv, out, "representative paired seed")
        return written
    raise PlotError(
        f"{folder}: nothing to plot (expected trajectory.csv + summary.json from 'run', "
        f"{RESULTS} from 'batch', <scenario>/<method>/{RESULTS} from 'reproduce "
        f"efficiency', or alpha_table.json + trials/{RESULTS} from 'reproduce alpha-table')"
    )
