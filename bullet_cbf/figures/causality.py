"""The paper's Fig. 1 from the ego's online CMS monitor: :func:`figure_cms` (right: the
CMS index of every pair of the target over time, the truly active intervals shaded) and
:func:`figure_snapshot` (left: a labelled top-down view).  Both are importable from
:mod:`bullet_cbf.experiments.causality_eval` too, whose ``python -m`` entry writes ``cms.png``."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf import scenario as scenario_mod
from bullet_cbf.figures.reading import read_json, read_table


def read_records(source: str | Path | list[dict[str, Any]]) -> tuple[list[dict], dict]:
    """(records, learning summary: threshold, lag, gate_h_max when known) from a run
    folder, a causality.csv or a list of records."""
    if not isinstance(source, str | Path):
        return list(source), {}
    path = Path(source)
    meta: dict[str, Any] = {}
    if path.is_dir():
        summary = path / "summary.json"
        if summary.exists():
            learning = read_json(summary).get("learning") or {}
            if isinstance(learning, dict):
                meta = {k: learning[k] for k in ("threshold", "lag", "gate_h_max") if k in learning}
        path = path / "causality.csv"
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: no causality.csv (run a scenario with a [learning] target)"
        )
    numbers = ("t", "h", "index", "causal", "truth_active")
    rows = [
        {
            "t": float(r["t"]),
            "target": r["target"],
            "neighbour": r["neighbour"],
            "h": float(r["h"]) if r["h"] not in ("", "None") else None,
            "index": float(r["index"]) if r["index"] not in ("", "None") else 0.0,
            "causal": int(float(r["causal"] or 0)),
            "truth_active": int(float(r["truth_active"] or 0)),
        }
        for r in read_table(path, ("target", "neighbour", *numbers), numbers)
    ]
    return rows, meta


def _spans(t: np.ndarray, on: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """[(start, end)] [s] of runs of consecutive ticks with ``on``, each tick ±dt/2."""
    spans: list[list[float]] = []
    for ti, flag in zip(t, on, strict=True):
        if not flag:
            continue
        if spans and ti - spans[-1][1] <= 1.5 * dt:
            spans[-1][1] = ti
        else:
            spans.append([ti, ti])
    return [(a - dt / 2, b + dt / 2) for a, b in spans]


def figure_cms(
    run_dir_or_records: str | Path | list[dict[str, Any]],
    out_png: str | Path,
    threshold: float | None = None,
    title: str | None = None,
) -> Path:
    """The paper's Fig. 1 (right): CMS index of every pair (target, k) over time.

    One line per neighbour k (labelled), the ticks at which the target's QP truly had
    its constraint against k active shaded in k's colour, ε_R dashed.  Input: a
    ``bullet-cbf run`` folder (its ``causality.csv``; ε_R from ``summary.json``), a
    ``causality.csv`` path or a list of records (``Simulation.online.records``).
    Writes a 150 dpi PNG (matplotlib Agg) and returns its path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records, meta = read_records(run_dir_or_records)
    if not records:
        raise ValueError("no causality records to plot")
    thr = threshold if threshold is not None else meta.get("threshold", 0.5)
    target = records[0]["target"]
    per: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        d = per[r["neighbour"]]
        d["t"].append(r["t"])
        d["i"].append(r["index"])
        d["a"].append(r["truth_active"])
    neighbours = sorted(per, key=lambda k: (k != "ego", k))
    ts = np.unique(np.concatenate([np.asarray(per[k]["t"]) for k in neighbours]))
    dt = float(np.median(np.diff(ts))) if ts.size > 1 else 0.05
    cmap = plt.get_cmap("tab10")
    drawn = [k for k in neighbours if any(per[k]["a"]) or any(x > 0 for x in per[k]["i"])]
    colours = {k: cmap(i % 10) for i, k in enumerate(drawn)}
    fig, ax = plt.subplots(figsize=(9.0, 4.2), dpi=150)
    silent = []
    for k in neighbours:
        d = {f: np.asarray(v, dtype=float) for f, v in per[k].items()}
        order = np.argsort(d["t"])
        t, idx, act = d["t"][order], d["i"][order], d["a"][order] > 0
        if not act.any() and not np.any(idx > 0):
            silent.append(k)  # index 0 throughout: drawn once, together, below
            continue
        for a, b in _spans(t, act, dt):
            ax.axvspan(a, b, color=colours[k], alpha=0.2, lw=0)
        n_act = int(act.sum())
        label = f"{target}–{k}" + (f"  (truly active {n_act * dt:.1f} s)" if n_act else "")
        ax.plot(
            t,
            idx,
            color=colours[k],
            lw=1.6 if n_act else 1.0,
            label=label,
            zorder=3 if n_act else 2,
        )
    if silent:
        ax.plot(
            ts,
            np.zeros_like(ts),
            color="0.6",
            lw=1.0,
            ls=":",
            label=f"{target}–{{{', '.join(silent)}}}: 0 throughout",
        )
    ax.axhline(thr, color="0.2", ls="--", lw=1.0, label=f"threshold ε_R = {thr:g}")
    ax.set_xlim(float(ts.min()), float(ts.max()))
    ax.set_ylim(-0.03, 1.05)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("CMS index R = exp(−Δ/σ) [-]")
    lines = [f"CMS causality of the pairs ({target}, k)"]
    how = []
    if meta.get("lag"):
        how.append(f"tick t scored by the window ending at t + {meta['lag']} ticks")
    if meta.get("gate_h_max") is not None:
        how.append(f"0 where h > {meta['gate_h_max']:.1f}")
    if how:
        lines.append("; ".join(how))
    lines.append(f"shaded: {target}'s CBF constraint against k truly active (its own QP)")
    ax.set_title(title or "\n".join(lines), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150)
    fig.savefig(out.with_suffix(".pdf"))  # vector copy for papers
    plt.close(fig)
    return out


def figure_snapshot(
    scenario: scenario_mod.Scenario | str | Path,
    seed: int,
    t: float,
    out_png: str | Path,
    half_width: float = 75.0,
) -> Path:
    """The paper's Fig. 1 (left): a labelled top-down TinyRenderer view at time ``t`` [s].

    Runs trial ``seed`` of the scenario up to ``t`` and draws the world (ego blue,
    learning target yellow, others red) with every car's id; 150 dpi PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bullet_cbf.sim import Simulation
    from bullet_cbf.world import render

    sc = scenario if isinstance(scenario, scenario_mod.Scenario) else scenario_mod.load(scenario)
    with Simulation(sc, seed=seed) as sim:
        sim.run(keep=False, until=t)
        target = sim.online.target if sim.online is not None else None
        cx, cy = sim.scenario.track.centre
        render.colour_cars(sim.world, sim.ids[0], target)
        size = 900
        img = render.top_down(sim.world, (cx, cy), half_width, size=size)
        cars = {k: (a.state.x, a.state.y, a.state.speed) for k, a in sim.agents.items()}
        now = sim.t
    fig, ax = plt.subplots(figsize=(6.0, 6.0), dpi=150)
    ext = (cx - half_width, cx + half_width, cy - half_width, cy + half_width)
    ax.imshow(img, extent=ext, origin="upper")
    for k, (x, y, v) in cars.items():
        if ext[0] <= x <= ext[1] and ext[2] <= y <= ext[3]:
            ax.annotate(
                f"{k}\n{v:.1f} m/s",
                (x, y),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=7,
                color="white",
                fontweight="bold" if k in (target, sim.ids[0]) else "normal",
                bbox={"boxstyle": "round,pad=0.15", "fc": "0.15", "alpha": 0.6, "lw": 0},
            )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"{sc.spec.name}, seed {seed}, t = {now:.2f} s (ego blue, target yellow)", fontsize=9
    )
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150)
    plt.close(fig)
    return out
