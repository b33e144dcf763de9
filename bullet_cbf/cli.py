"""The ``bullet-cbf`` command: thin subcommands over the library.

Errors a user can cause (a bad scenario file, a bad option) print one message
naming the file and the field and exit with status 2; nothing half-written is left.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

USAGE_ERROR = 2


class UserError(Exception):
    """An error in the user's input: printed as one line, exit status 2."""


def _controller_overrides(items: list[str] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        vehicle, sep, spec = item.partition("=")
        if not sep or not vehicle or not spec:
            raise UserError(f"--controller: expected VEHICLE=SPEC, got '{item}'")
        out[vehicle] = spec
    return out


def run_trial(
    scenario_name: str,
    seed: int | None,
    out: Path | None,
    controllers: dict[str, str],
    duration: float | None,
    gui: bool,
    progress: bool,
) -> Path:
    """Run one scenario and write trajectory.csv, summary.json and snapshot.png into ``out``."""
    from PIL import Image

    from bullet_cbf import control, output, render, scenario
    from bullet_cbf.sim import Simulation

    try:
        sc = scenario.load(scenario_name)
    except scenario.ScenarioError as exc:
        raise UserError(str(exc)) from None
    for vid, spec in controllers.items():
        try:
            control.resolve(spec)
        except control.ControllerError as exc:
            raise UserError(f"--controller {vid}={spec}: {exc}") from None
    if duration is not None and not 0 < duration < math.inf:
        raise UserError("--duration: must be a positive number of seconds")
    if seed is not None and seed < 0:
        raise UserError("--seed: must be >= 0")
    seed = sc.spec.seed if seed is None else seed
    out = out or Path("runs") / f"{sc.spec.name}-seed{seed}"
    try:
        sim = Simulation(sc, seed=seed, controllers=controllers, gui=gui, duration=duration)
    except (scenario.ScenarioError, control.ControllerError) as exc:
        raise UserError(str(exc)) from None
    target = sim.online.target if sim.online is not None else None
    picture: list = []

    def take_snapshot(s: Simulation, tick: object) -> None:
        # the moment of the interaction: when the ego reaches its merge point
        ego = s.agents[s.observer]
        if not picture and ego.route.merge_s is not None and ego.s >= ego.route.merge_s:
            picture.append(render.snapshot_image(s.world, s.observer, target))

    sim.hooks.append(take_snapshot)
    t0 = time.perf_counter()
    with sim:
        ticks = sim.run(progress=progress)
        wall = time.perf_counter() - t0
        summary = sim.summary()
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
        try:
            output.write_atomic(tmp / "trajectory.csv", output.trajectory_csv(ticks))
            output.write_atomic(tmp / "summary.json", output.summary_json(summary))
            if sim.online is not None:
                output.write_atomic(tmp / "causality.csv", output.causality_csv(sim.online.records))
                output.write_atomic(tmp / "learning.csv", output.learning_csv(sim.online.alpha_log))
            image = (
                picture[0] if picture else render.snapshot_image(sim.world, sim.observer, target)
            )
            Image.fromarray(image).save(tmp / "snapshot.png")
            if out.exists():
                shutil.rmtree(out)
            tmp.rename(out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    print(
        f"{sc.spec.name} seed {seed}: {sim.t:.1f} s simulated in {wall:.1f} s "
        f"({sim.t / max(wall, 1e-9):.0f}x real time), {len(summary['collisions'])} collisions"
    )
    print(f"wrote {out}/trajectory.csv, {out}/summary.json, {out}/snapshot.png")
    return out


def _cmd_run(args: argparse.Namespace) -> None:
    run_trial(
        args.scenario,
        args.seed,
        args.out,
        _controller_overrides(args.controller),
        args.duration,
        args.gui,
        not args.no_progress,
    )


def _cmd_bench(args: argparse.Namespace) -> None:
    import json

    from bullet_cbf.bench import bench

    print(json.dumps(bench(quick=args.quick), indent=2, sort_keys=True))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bullet-cbf",
        description="pybullet testbed for causality-based parametric CBF multi-vehicle "
        "interaction.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run",
        help="run one scenario trial (DIRECT mode) and write its outputs",
        description="Run one trial and write trajectory.csv, summary.json and snapshot.png.",
    )
    run.add_argument(
        "scenario", help="a scenario file (.toml) or a shipped scenario: roundabout, ramp_merge"
    )
    run.add_argument("--seed", type=int, help="trial seed (default: the scenario's seed)")
    run.add_argument(
        "--out", type=Path, help="output folder (default: runs/<scenario>-seed<N>); replaced"
    )
    run.add_argument(
        "--controller",
        action="append",
        metavar="VEHICLE=SPEC",
        help="replace a vehicle's controller: a name (nominal, constant, cbf_qp, impact_aware, "
        "idm), package.module:Class, or path/to/file.py:Class; repeatable",
    )
    run.add_argument("--duration", type=float, help="simulated time [s] (default: the scenario's)")
    run.add_argument("--gui", action="store_true", help="open the pybullet GUI (needs a display)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)

    bench = sub.add_parser(
        "bench",
        help="measure performance; prints one JSON object of side-by-side ratios",
        description="Every performance figure of the project, measured in one run.",
    )
    bench.add_argument("--quick", action="store_true", help="fewer repetitions")
    bench.set_defaults(func=_cmd_bench)
    _add_batch_commands(sub)
    return parser


# -- batch, reproduce, plot (bullet_cbf.batch, .experiments, .plots, .video) -------------------
def _batch_options(
    p: argparse.ArgumentParser, trials_default: int | None, trials_help: str | None = None
) -> None:
    if trials_default is None:
        p.add_argument("--trials", type=int, required=True, help="number of trials N (>= 1)")
    else:
        p.add_argument(
            "--trials",
            type=int,
            default=trials_default,
            help=trials_help or f"trials per batch (>= 1; default {trials_default})",
        )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="batch seed S (default 0); trial i's "
        "seed is SeedSequence([S, i]).generate_state(1)[0]",
    )
    p.add_argument("--workers", type=int, help="parallel trials (default: all CPUs)")
    p.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help="local process pool (default) or Ray",
    )
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="HOST:PORT of a running Ray cluster (default: start a local one)",
    )
    p.add_argument("--duration", type=float, help="simulated time per trial [s]")
    p.add_argument(
        "--retry-failed", action="store_true", help="run the failed trials of the folder again"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=Path, required=True, help="batch folder (resumed if it exists)")


def _add_batch_commands(sub: argparse._SubParsersAction) -> None:
    batch = sub.add_parser(
        "batch",
        help="run N seeded trials of a scenario into a resumable results folder",
        description="Run N seeded trials (one row each in OUT/results.jsonl, fsynced as each "
        "finishes). Rerunning the same command runs only the missing trials.",
    )
    batch.add_argument("scenario", help="a scenario file (.toml) or a shipped scenario name")
    batch.add_argument(
        "--controller",
        action="append",
        metavar="VEHICLE=SPEC",
        help="replace a vehicle's controller (as for run); repeatable",
    )
    _batch_options(batch, None)
    batch.set_defaults(func=_cmd_batch)

    rep = sub.add_parser(
        "reproduce",
        help="reproduce a paper experiment: efficiency, alpha-table",
        description="Reproduce a paper experiment and write its report beside the paper's "
        "numbers (Markdown, CSV, JSON).",
    )
    rep.add_argument("experiment", choices=["efficiency", "alpha-table"], help="which experiment")
    _batch_options(
        rep, 100, "trials (>= 1; default as in the paper: efficiency 100, alpha-table 200)"
    )
    rep.set_defaults(func=_cmd_reproduce, trials=None)  # None: the experiment's own default

    plot = sub.add_parser(
        "plot",
        help="paper-style figures of a run, batch or reproduce folder",
        description="Figures (PNG and PDF) into DIR/figures: control deviation and "
        "inter-car distance of a run; completion-time distributions of a batch or an "
        "efficiency reproduction. --video re-runs the trial for a top-down GIF.",
    )
    plot.add_argument("folder", type=Path, help="a run, batch or reproduce output folder")
    plot.add_argument("--out", type=Path, help="where to write (default: FOLDER/figures)")
    plot.add_argument(
        "--video", action="store_true", help="also an animated top-down GIF (re-runs the trial)"
    )
    plot.add_argument(
        "--trial",
        type=int,
        default=0,
        help="which trial of a batch folder --video re-runs (default 0)",
    )
    plot.set_defaults(func=_cmd_plot)


def _cmd_batch(args: argparse.Namespace) -> None:
    from bullet_cbf.batch import run_batch

    with _batch_errors():
        res = run_batch(
            args.scenario,
            args.trials,
            args.out,
            controllers=_controller_overrides(args.controller),
            **_batch_run_options(args),
        )
    n = len(res.rows)
    print(
        f"{n} trial rows in {res.out} ({res.ran} run now, {res.failed} failed); "
        f"wrote results.jsonl, results.csv, manifest.json"
    )


def _batch_run_options(args: argparse.Namespace) -> dict[str, object]:
    """The options every batch-running command passes on (see :func:`_batch_options`)."""
    return {
        "seed": args.seed,
        "duration": args.duration,
        "workers": args.workers,
        "backend": args.backend,
        "ray_address": args.ray_address,
        "retry_failed": args.retry_failed,
        "progress": not args.no_progress,
    }


@contextlib.contextmanager
def _batch_errors() -> Iterator[None]:
    """Batch input errors exit 2; Ctrl-C keeps the finished rows and exits 130."""
    from bullet_cbf.batch import BatchError

    try:
        yield
    except BatchError as exc:
        raise UserError(str(exc)) from None
    except KeyboardInterrupt:
        print(
            "interrupted: finished trials are saved; rerun the same command to finish",
            file=sys.stderr,
        )
        raise SystemExit(130) from None


def _cmd_reproduce(args: argparse.Namespace) -> None:
    from bullet_cbf import experiments

    with _batch_errors():
        trials = {} if args.trials is None else {"trials": args.trials}
        paths = experiments.reproduce(
            args.experiment,
            args.out,
            **trials,
            **_batch_run_options(args),
        )
    print(paths["md"].read_text(), end="")
    print("wrote " + ", ".join(str(p) for p in paths.values()))


def _cmd_plot(args: argparse.Namespace) -> None:
    from bullet_cbf import plots

    try:
        written = plots.plot_folder(args.folder, args.out)
        if args.video:
            from bullet_cbf import video

            written.append(video.video_of_folder(args.folder, args.out, trial=args.trial))
    except plots.PlotError as exc:
        raise UserError(str(exc)) from None
    for path in written:
        print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except UserError as exc:
        print(f"bullet-cbf: error: {exc}", file=sys.stderr)
        return USAGE_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
