"""Figures of the alpha table: Fig. 2a/2b of one trial (re-run from its seed) — the
learned constraint hyperplane with the CMS-selected samples, and the ego's ᾱ over time,
with the per-tick log of what reached the ego's controller — and, from the rows alone
(no re-run), the distribution of every method's squared error (:func:`plot_errors`).
The trial: :mod:`bullet_cbf.experiments.alpha_table.trial`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bullet_cbf.cbf import basis
from bullet_cbf.experiments.alpha_table.layout import table_scenario
from bullet_cbf.experiments.alpha_table.trial import TrialResult, run_trial

DPI = 150
H_MAX = 4.0
"""Fig. 2a shows samples with h ≤ H_MAX (d ≤ √(1 + H_MAX)·R ≈ 13 m at R = 6 m) [-]."""


def _trial_from_folder(folder: Path, index: int) -> tuple[Any, int, float | None]:
    """The base scenario, trial seed and duration of trial ``index`` of an alpha-table
    folder (or its ``trials`` batch folder)."""
    from bullet_cbf.batch import folder_trial

    folder = Path(folder)
    trials = folder / "trials" if (folder / "trials" / "manifest.json").exists() else folder
    got = folder_trial(trials, index)
    return got.scenario, got.seed, got.duration


def trial_figures(
    folder: Path | None,
    index: int,
    out: Path,
    seed: int | None = None,
    duration: float | None = None,
) -> list[Path]:
    """Re-run one trial (of a reproduce/trials folder, or a fresh one with ``seed``) and
    write Fig. 2a (``alpha_plane_<tag>.png``), Fig. 2b (``alpha_time_<tag>.png``) and the
    per-tick log ``alpha_trace_<tag>.csv`` into ``out``."""
    if folder is not None:
        base, seed, duration = _trial_from_folder(folder, index)
        tag = f"trial{index}"
    else:
        base, tag = table_scenario(), f"seed{seed}"
    res = run_trial(base, int(seed), duration)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    title = f"trial {index}, seed {seed}" if folder is not None else f"seed {seed}"
    return [
        plot_plane(res, out / f"alpha_plane_{tag}.png", title),
        plot_alpha_time(res, out / f"alpha_time_{tag}.png", title),
        write_trace(res, out / f"alpha_trace_{tag}.csv"),
    ]


def write_trace(res: TrialResult, path: Path) -> Path:
    """Per tick: the CMS flags, the learner's published ᾱ and what the ego's controller
    received and used for the target (the log that shows ᾱ reaching the controller)."""
    import csv
    import io

    from bullet_cbf.sim.output import write_atomic

    rec = res.recorder
    pub = {rec.tick_of(p["t"]): p for p in rec.published}
    neighbours = list(res.series)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    q = len(res.alpha_true)
    w.writerow(
        ["t", "causal_neighbours", "truth_active_neighbours"]
        + [f"published_alpha_{i}" for i in range(q)]
        + ["published_samples", "controller_samples"]
        + [f"controller_alpha_{i}" for i in range(q)]
        + [f"controller_used_alpha_{i}" for i in range(q)]
    )

    def cells(a: list[float] | None) -> list[str]:
        return [""] * q if a is None else [f"{x:.6g}" for x in a]

    for c in rec.controller:
        k = rec.tick_of(c["t"])
        # what the learner published after tick k−1 is what the controller got at k
        p = pub.get(k - 1, {"alpha": None, "samples": 0})
        causal = [
            n for n in neighbours if k < len(res.series[n]["causal"]) and res.series[n]["causal"][k]
        ]
        truth = [
            n for n in neighbours if k < len(res.series[n]["truth"]) and res.series[n]["truth"][k]
        ]
        w.writerow(
            [
                f"{c['t']:.2f}",
                ";".join(causal),
                ";".join(truth),
                *cells(p["alpha"] if p["samples"] else None),
                p["samples"],
                c["samples"],
                *cells(c["alpha"] if c["samples"] else None),
                *cells(c["used"]),
            ]
        )
    write_atomic(path, buf.getvalue())
    return path


def _style() -> dict[str, Any]:
    """:data:`bullet_cbf.figures.style.STYLE` with every spine kept (Fig. 2a's left panel is
    3-D)."""
    from bullet_cbf.figures.style import STYLE

    return {k: v for k, v in STYLE.items() if not k.startswith("axes.spines.")}


def plot_plane(res: TrialResult, path: Path, title: str = "") -> Path:
    """Fig. 2a: the learned hyperplane ḣ = −ᾱ·H in (H₁, H₂, ḣ) = (h, h³, ḣ) with the
    CMS-selected samples (the others faint), the true plane as a wireframe, and the
    learned plane seen edge-on (ḣ against −ᾱ·H: on the plane ⇔ on the diagonal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.concatenate([s["h"] for s in res.series.values()])
    hd = np.concatenate([s["h_dot"] for s in res.series.values()])
    sel = np.concatenate([s["causal"] for s in res.series.values()])
    keep = np.isfinite(h) & np.isfinite(hd) & (h <= H_MAX)
    h, hd, sel = h[keep], hd[keep], sel[keep]
    H = basis(h, len(res.alpha_true))
    alpha = res.estimates.get("ours_cms")
    truth = res.alpha_true
    # every sample inside the axes (none clipped), with a margin
    span = float(hd.max() - hd.min()) if hd.size else 0.0
    zlo = min(float(hd.min()) - 0.05 * span, -1.0) if hd.size else -3.0
    zhi = max(float(hd.max()) + 0.05 * span, 1.0) if hd.size else 3.0
    with plt.rc_context(_style()):
        fig = plt.figure(figsize=(11.0, 5.0))
        ax = fig.add_axes((0.0, 0.12, 0.48, 0.76), projection="3d")
        ax.scatter(
            H[~sel, 0],
            H[~sel, 1],
            hd[~sel],
            s=3,
            c="0.55",
            alpha=0.15,
            label="not selected",
            depthshade=False,
        )
        ax.scatter(
            H[sel, 0],
            H[sel, 1],
            hd[sel],
            s=7,
            c="#d8401f",
            alpha=0.85,
            label="CMS-selected",
            depthshade=False,
        )
        g = np.linspace(max(float(h.min()), 0.0) if h.size else 0.0, H_MAX, 25)
        G1 = np.repeat(g[None, :], g.size, axis=0)
        G2 = np.repeat((g**3)[:, None], g.size, axis=1)  # any (h₁, h₂³) pair: the H plane

        def plane(a: NDArray) -> NDArray:
            z = -(a[0] * G1 + a[1] * G2)
            return np.where((z >= zlo) & (z <= zhi), z, np.nan)  # no surface outside the box

        if alpha is not None:
            ax.plot_surface(G1, G2, plane(alpha), color="#1f4fd8", alpha=0.25, lw=0)
        ax.set_zlim(zlo, zhi)
        ax.set_xlabel(r"$H_1 = h$ [-]")
        ax.set_ylabel(r"$H_2 = h^3$ [-]")
        ax.set_zlabel(r"$\dot h$ [1/s]")
        ax.view_init(elev=16, azim=-62)
        a_txt = "none" if alpha is None else f"[{alpha[0]:.3f}, {alpha[1]:.3f}]"
        ax.set_title(rf"$\bar\alpha$ = {a_txt}, $\alpha$ = [{truth[0]:.3f}, {truth[1]:.3f}] 1/s")

        ax2 = fig.add_axes((0.57, 0.24, 0.42, 0.62))
        ref = alpha if alpha is not None else truth
        x = -(H @ ref)
        ax2.scatter(x[~sel], hd[~sel], s=3, c="0.55", alpha=0.25)
        ax2.scatter(x[sel], hd[sel], s=7, c="#d8401f", alpha=0.85)
        xspan = float(x.max() - x.min()) if x.size else 0.0
        lo = min(float(x.min()) - 0.05 * xspan if x.size else -1.0, zlo)
        hi = max(float(x.max()) + 0.05 * xspan if x.size else 1.0, zhi)
        ax2.plot([lo, hi], [lo, hi], color="#1f4fd8", lw=1.5)
        ax2.set_xlim(lo, hi)
        ax2.set_xlabel(
            (
                r"$-\bar\alpha\cdot H$"
                if alpha is not None
                else r"$-\alpha\cdot H$ (no $\bar\alpha$)"
            )
            + " [1/s]"
        )
        ax2.set_ylabel(r"$\dot h$ [1/s]")
        ax2.set_ylim(zlo, zhi)
        ax2.set_title(
            r"edge-on: above the line the constraint is slack ($\dot h > -\bar\alpha\cdot H$)"
        )
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles = [
            Line2D([], [], color="0.55", marker=".", ls="", ms=5, label="not selected"),
            Line2D([], [], color="#d8401f", marker=".", ls="", ms=7, label="CMS-selected"),
        ]
        if alpha is not None:
            handles += [
                Patch(
                    color="#1f4fd8", alpha=0.4, label=r"learned plane $\dot h = -\bar\alpha\cdot H$"
                ),
                Line2D([], [], color="#1f4fd8", lw=1.5, label="the learned plane, edge-on"),
            ]
        else:
            handles.append(
                Line2D(
                    [],
                    [],
                    color="#1f4fd8",
                    lw=1.5,
                    label=r"the true plane, edge-on (no $\bar\alpha$)",
                )
            )
        fig.legend(
            handles=handles,
            loc="lower center",
            bbox_to_anchor=(0.5, 0.03),
            ncol=4,
            frameon=False,
            fontsize=8,
        )
        fig.suptitle(
            f"Fig. 2a — learned constraint hyperplane ({title}; all pairs of "
            f"{res.row['target']}, samples with h ≤ {H_MAX:g})"
        )
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
    return path


def _shade(ax: Any, t: NDArray, mask: NDArray, **kw: Any) -> None:
    m = np.asarray(mask, dtype=int)
    edges = np.diff(np.concatenate([[0], m, [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    dt = t[1] - t[0] if t.size > 1 else 0.05
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        ax.axvspan(t[a], t[b - 1] + dt, **(kw if k == 0 else {**kw, "label": None}))


def plot_alpha_time(res: TrialResult, path: Path, title: str = "") -> Path:
    """Fig. 2b: the ego's online ᾱ over time per component, the causal intervals shaded
    (any neighbour of the target), the ground-truth active ticks marked, true α dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = res.recorder
    t = np.array([p["t"] for p in rec.published])
    q = len(res.alpha_true)
    a = np.full((t.size, q), np.nan)
    for i, p in enumerate(rec.published):
        if p["samples"] > 0:
            a[i] = p["alpha"]
    n = t.size
    causal = np.zeros(n, bool)
    truth = np.zeros(n, bool)
    for s in res.series.values():
        causal |= s["causal"][:n]
        truth |= s["truth"][:n]
    offline = res.estimates.get("ours_cms")
    with plt.rc_context(_style()):
        fig, axes = plt.subplots(q, 1, figsize=(7.5, 2.1 * q + 1.2), sharex=True)
        axes = np.atleast_1d(axes)
        for i, ax in enumerate(axes):
            values = [res.alpha_true[i], *a[np.isfinite(a[:, i]), i]]
            if offline is not None:
                values.append(offline[i])
            top, bottom = max(values), min(values)
            pad = 0.15 * (top - bottom) + 0.05 * max(abs(top), 1e-3)
            lo, hi = bottom - 2 * pad, top + pad
            _shade(ax, t, causal, color="#f2b134", alpha=0.3, lw=0, label="CMS causal (any pair)")
            ax.plot(
                t,
                a[:, i],
                color="#1f4fd8",
                lw=1.6,
                label=r"$\bar\alpha$ online (published each tick)",
            )
            ax.axhline(res.alpha_true[i], color="k", ls="--", lw=1.0, label=r"true $\alpha$")
            if offline is not None:
                ax.axhline(
                    offline[i],
                    color="#d8401f",
                    ls=":",
                    lw=1.3,
                    label="Ours w/CMS after the run (smoothed tracks)",
                )
            tt = t[truth]
            ax.plot(
                tt,
                np.full(tt.size, lo + 0.6 * pad),
                "|",
                color="#2a9d3c",
                ms=5,
                label="ground-truth active (scoring only)",
            )
            ax.set_ylim(lo, hi)
            ax.set_xlim(0.0, t[-1] + (t[1] - t[0] if t.size > 1 else 0.05))
            ax.set_ylabel(rf"$\alpha_{i + 1}$ [1/s]")
        axes[-1].set_xlabel("t [s]")
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(
            handles,
            labels,
            loc="lower center",
            ncol=3,
            fontsize=7,
            frameon=False,
            bbox_to_anchor=(0.5, 0.0),
        )
        fig.suptitle(
            "Fig. 2b — the ego's "
            + r"$\bar\alpha$"
            + f" of {res.row['target']} over time ({title})"
        )
        fig.subplots_adjust(bottom=0.19, hspace=0.15)
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
    return path


def plot_errors(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Squared α error per trial [1/s²] of every method (log scale): the trials behind
    Table I, each a point, the median a bar, the 'best 95 %' cut-off a tick; the trials
    without an estimate counted under the method.  Drawn from the rows only."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from bullet_cbf.experiments.alpha_table.layout import METHOD_KEYS, REFERENCE_KEYS
    from bullet_cbf.figures.style import STYLE, save_figure

    ok = [r for r in rows if r.get("status") == "ok"]
    methods = [*METHOD_KEYS.items(), *((v, k) for k, v in REFERENCE_KEYS.items())]
    names = {"online": "Ours online\n(end of run)", "oracle": "oracle mask\n(reference)"}
    rng = np.random.default_rng(0)  # jitter only
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(7.2, 3.6))
        labels = []
        for k, (name, key) in enumerate(methods):
            se = np.array([r[f"se.{key}"] for r in ok if r.get(f"se.{key}") is not None], float)
            se = se[np.isfinite(se) & (se > 0)]
            colour = "#d8401f" if k < len(METHOD_KEYS) else "0.45"
            if se.size:
                ax.scatter(k + rng.uniform(-0.18, 0.18, se.size), se, s=10, color=colour,
                           alpha=0.7, lw=0, zorder=3)  # fmt: skip
                ax.hlines(np.median(se), k - 0.3, k + 0.3, color="k", lw=1.6, zorder=4)
                best = np.sort(se)[: max(1, int(np.floor(0.95 * se.size + 1e-9)))]
                ax.hlines(best[-1], k - 0.15, k + 0.15, color="k", lw=0.8, ls="--", zorder=4)
            missing = len(ok) - se.size
            label = names.get(key, name)
            labels.append(f"{label}\n(n={se.size}" + (f", {missing} none)" if missing else ")"))
        ax.set_yscale("log")
        ax.set_xticks(range(len(methods)), labels, fontsize=7)
        ax.set_xlim(-0.6, len(methods) - 0.4)
        ax.set(
            ylabel="squared α error per trial [1/s²]", title=f"α estimation error, {len(ok)} trials"
        )
        ax.grid(axis="x", visible=False)
        ax.legend(
            handles=[
                Line2D([], [], color="#d8401f", marker=".", ls="", ms=6, label="one trial"),
                Line2D([], [], color="k", lw=1.6, label="median"),
                Line2D([], [], color="k", lw=0.8, ls="--", label="largest of the best 95 %"),
            ],
            loc="upper center",
            bbox_to_anchor=(0.5, -0.3),
            ncol=3,
            frameon=False,
        )
        return save_figure(fig, Path(out), "alpha_errors")
