"""``bullet-cbf plot``: the figures of a run, batch or reproduce folder
(:mod:`bullet_cbf.figures`), and the two that re-run a trial (``--video``, ``--fig2``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bullet_cbf.cli.errors import UserError


def add_plot_command(sub: argparse._SubParsersAction) -> None:
    plot = sub.add_parser(
        "plot",
        help="paper-style figures of a run, batch or reproduce folder",
        description="Figures into OUT (default FOLDER/figures). A run folder: "
        "control_deviation.png/.pdf, distance.png/.pdf, and with causality.csv "
        "causality.png/.pdf. A batch or 'reproduce efficiency' folder: "
        "completion_times.png/.pdf. A 'reproduce alpha-table' folder: alpha_errors.png/.pdf, "
        "and with --fig2 Fig. 2a/2b, PNG only (alpha_plane_trial<N>.png, "
        "alpha_time_trial<N>.png) with the trace alpha_trace_trial<N>.csv; --video: a GIF. "
        "PNGs are 200 dpi. OUT must be new, empty or a folder of such figures; it is locked "
        "while written. Plotting reads only the folder's files (each checked: a damaged one "
        "is an error naming it) and never runs its controllers; --video and --fig2 re-run a "
        "trial (running the scenario's controllers).",
    )
    plot.add_argument(
        "folder", type=Path, help="a run, batch or reproduce (efficiency, alpha-table) folder"
    )
    plot.add_argument("--out", type=Path, help="where to write (default: FOLDER/figures)")
    plot.add_argument(
        "--video",
        action="store_true",
        help="also an animated top-down GIF, <run>.gif or trial<N>.gif (re-runs the trial: "
        "this runs the controllers the folder's scenario names)",
    )
    plot.add_argument(
        "--fig2",
        action="store_true",
        help="also Fig. 2a/2b of a trial of an alpha-table folder (re-runs the trial: this "
        "runs the controllers the folder's scenario names)",
    )
    plot.add_argument(
        "--trial",
        type=int,
        help="which trial --video (of a batch folder; default 0) or --fig2 (default: the one "
        "with the median Ours w/CMS error) re-runs",
    )
    plot.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> None:
    from bullet_cbf.batch import BatchError
    from bullet_cbf.figures import plots
    from bullet_cbf.figures.folders import PLOT_LAYOUT
    from bullet_cbf.sim import output

    out = args.out if args.out is not None else args.folder / output.FIGURES
    try:
        if not args.folder.is_dir():
            raise plots.PlotError(f"{args.folder}: no such folder")
        if args.trial is not None and not (args.video or args.fig2):
            raise plots.PlotError("--trial: only with --video or --fig2 (which re-run a trial)")
        if args.fig2:  # before anything is written or announced
            _check_fig2(args.folder, args.trial)
        if args.video and args.trial is not None:
            _check_trial(args.folder, args.trial)
        foreign = lambda f: output.foreign_in(f, PLOT_LAYOUT)  # noqa: E731
        with output.writing(out, foreign, "a folder of bullet-cbf figures"):
            written = _draw(args, out)
    except (plots.PlotError, output.FolderError, BatchError) as exc:
        raise UserError(str(exc)) from None
    for path in written:
        print(f"wrote {path}")


def _draw(args: argparse.Namespace, out: Path) -> list[Path]:
    """Every figure the options ask for, into ``out`` (held locked)."""
    from bullet_cbf.figures import plots

    written = plots.plot_folder(args.folder, out)
    if args.video:
        from bullet_cbf.figures import video

        trial = 0 if args.trial is None else args.trial
        written.append(video.video_of_folder(args.folder, out, trial, announce=print))
    if args.fig2:
        from bullet_cbf.experiments.alpha_table.table import rerun_figures

        print(
            f"--fig2: re-running a trial of {args.folder}: this loads and runs the "
            f"controllers its scenario names"
        )
        written += rerun_figures(args.folder, out, args.trial)
    return written


def _check_fig2(folder: Path, trial: int | None) -> None:
    """--fig2 needs an alpha-table folder, and ``trial`` (if given) one of its trials."""
    from bullet_cbf.experiments.alpha_table.layout import form_folders
    from bullet_cbf.figures import plots

    forms = form_folders(folder)
    if not forms:
        raise plots.PlotError(f"--fig2: {folder} is not an alpha-table folder")
    if trial is not None:
        for form in forms:
            _check_trial(form / "trials", trial)


def _check_trial(folder: Path, trial: int) -> None:
    """``trial`` is a trial of the batch folder ``folder`` (a run folder has none)."""
    from bullet_cbf.batch import MANIFEST
    from bullet_cbf.batch.trial import check_trial
    from bullet_cbf.figures import plots

    if not (folder / MANIFEST).is_file():
        raise plots.PlotError(f"--trial: {folder} is not a batch folder (it has no trials)")
    check_trial(folder, trial)  # BatchError naming the trials it has
