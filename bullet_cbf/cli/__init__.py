"""The ``bullet-cbf`` command: thin subcommands over the library (the parser and the
dispatch here; the ``run`` command's run folder: :mod:`.run`; ``plot``: :mod:`.plot`).

Errors a user can cause (a bad scenario file, a bad option) print one message
naming the file and the field and exit with status 2; nothing half-written is left.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from bullet_cbf.cli.errors import USAGE_ERROR, UserError
from bullet_cbf.cli.falsify import add_falsify_command
from bullet_cbf.cli.plot import add_plot_command
from bullet_cbf.cli.process import INTERRUPTED, exit_now, restore_interrupts, user_interrupts
from bullet_cbf.cli.run import run_trial

if TYPE_CHECKING:
    from bullet_cbf.batch import BatchOptions


def _controller_overrides(items: list[str] | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        vehicle, sep, spec = item.partition("=")
        if not sep or not vehicle or not spec:
            raise UserError(f"--controller: expected VEHICLE=SPEC, got '{item}'")
        if vehicle in out:
            raise UserError(
                f"--controller: '{vehicle}' is given twice ({vehicle}={out[vehicle]} and "
                f"{item}); give each vehicle once"
            )
        out[vehicle] = spec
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
        args.controller_timeout,
    )


def _cmd_bench(args: argparse.Namespace) -> None:
    import json

    from bullet_cbf.bench import bench

    print(json.dumps(bench(quick=args.quick), indent=2, sort_keys=True))


def _shipped_scenarios() -> str:
    from bullet_cbf.paths import SCENARIOS_DIR

    return ", ".join(sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml")))


def _controller_help(prefix: str) -> str:
    from bullet_cbf.control import BUILTIN

    return (
        f"{prefix}: a registered name ({', '.join(BUILTIN)}), package.module:Class, or "
        "path/to/file.py:Class (relative to the current folder); repeatable, once per vehicle"
    )


RUN_OUTPUTS = (
    "Outputs, in OUT: trajectory.csv (one row per vehicle per control tick), summary.json "
    "(metrics, collisions, controller errors, versions), snapshot.png (top-down picture "
    "when the ego reaches its merge point), scenario.toml (a copy of the scenario text), "
    "and with a [learning] target causality.csv and learning.csv. OUT must be new or a "
    "folder of an earlier run, which is then replaced atomically; any other folder is "
    "refused."
)


def build_parser() -> argparse.ArgumentParser:
    from bullet_cbf import __version__

    parser = argparse.ArgumentParser(
        prog="bullet-cbf",
        description="pybullet testbed for causality-based parametric CBF multi-vehicle "
        "interaction.",
    )
    parser.add_argument("--version", action="version", version=f"bullet-cbf {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run",
        help="run one scenario trial (DIRECT mode) and write its outputs",
        description="Run one trial and write its outputs. " + RUN_OUTPUTS,
    )
    run.add_argument(
        "scenario",
        help=f"a scenario file (.toml) or a shipped scenario: {_shipped_scenarios()}",
    )
    run.add_argument("--seed", type=int, help="trial seed (default: the scenario's seed)")
    run.add_argument(
        "--out",
        type=Path,
        help="output folder (default: runs/<scenario>-seed<N>); new, or an earlier run's "
        "folder (replaced)",
    )
    run.add_argument(
        "--controller",
        action="append",
        metavar="VEHICLE=SPEC",
        help=_controller_help("replace a vehicle's controller"),
    )
    run.add_argument(
        "--duration",
        type=float,
        help="simulated time [s] (default: the scenario's; at most 3600)",
    )
    _timeout_option(run)
    run.add_argument(
        "--gui",
        action="store_true",
        help="open the pybullet GUI (needs a display; headless: xvfb-run -a bullet-cbf run ...)",
    )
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


def _timeout_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller-timeout",
        type=float,
        metavar="S",
        help="wall-time budget of one controller call [s] (default: the scenario's "
        "[defaults] controller_timeout, 1 s); an overrun brakes the car, 3 in a row end "
        "the trial",
    )


# -- batch, reproduce, plot (bullet_cbf.batch, .experiments, .figures) --------------------------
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
    p.add_argument("--duration", type=float, help="simulated time per trial [s] (at most 3600)")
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
        "finishes). Rerunning the same command runs only the missing trials. Outputs, in "
        "OUT: results.jsonl, results.csv (the rows by trial), manifest.json (what the batch "
        "is, versions), scenario.toml (a copy of the scenario text), perf.json (wall times). "
        "OUT must be new, empty, or a folder of the same batch.",
    )
    batch.add_argument(
        "scenario",
        help=f"a scenario file (.toml) or a shipped scenario: {_shipped_scenarios()}",
    )
    batch.add_argument(
        "--controller",
        action="append",
        metavar="VEHICLE=SPEC",
        help=_controller_help("replace a vehicle's controller"),
    )
    _timeout_option(batch)
    _batch_options(batch, None)
    batch.set_defaults(func=_cmd_batch)

    rep = sub.add_parser(
        "reproduce",
        help="reproduce an experiment: efficiency, alpha-table, causality, falsification, safety",
        description="Reproduce a paper experiment and write its report beside the paper's "
        "numbers (Markdown, CSV, JSON): efficiency (Sec. IV-B, efficiency.*), alpha-table "
        "(Table I, alpha_table.* and Fig. 2a/2b), causality (the ego's CMS labels scored "
        "against the target's active constraints, ROC AUC per pair type: causality.*; "
        "its trials are not stored, so a rerun runs them all again), falsification (random, tpe "
        "and cmaes searches of a space, --trials evaluations each, --searches seeds from "
        "--seed: falsification.*, one falsify folder per search), safety (every shipped "
        "scenario noise-free, with its own and a cbf_qp ego, in every barrier form: safety.*), "
        "rl (PPO and SAC beside constant and CBF drivers on RampMergeCautious-v0, --trials "
        "held-out trials, default 20: rl.*).",
    )
    rep.add_argument(
        "experiment",
        choices=["efficiency", "alpha-table", "causality", "falsification", "safety", "rl"],
        help="which experiment",
    )
    rep.add_argument(
        "--barrier",
        action="append",
        choices=["hocbf", "paper", "brake"],
        help="efficiency, alpha-table, safety: the drivers' barrier form (repeatable; default: "
        "efficiency and alpha-table hocbf, then paper; safety brake, hocbf, paper)",
    )
    rep.add_argument(
        "--scenario",
        help="causality: a scenario with a [learning] target, file or shipped name "
        "(default roundabout)",
    )
    rep.add_argument(
        "--space",
        help="falsification: a space file or shipped space (default ramp_paper_form)",
    )
    rep.add_argument(
        "--searches", type=int, help="falsification: search seeds per sampler (default 3)"
    )
    _batch_options(
        rep,
        100,
        "trials (>= 1; default as in the paper: efficiency 100, alpha-table 200; causality "
        "20; falsification: evaluations per search, 200; safety 50)",
    )
    rep.set_defaults(func=_cmd_reproduce, trials=None)  # None: the experiment's own default

    add_plot_command(sub)
    add_falsify_command(sub)


TRIALS_FAILED = 1
"""Exit status of ``batch`` when a trial of the folder failed (its row is kept)."""


def _cmd_batch(args: argparse.Namespace) -> int:
    from bullet_cbf.batch import run_batch

    with _batch_errors():
        opts = _options(args)
        res = run_batch(
            args.scenario,
            opts.trials,
            args.out,
            controllers=_controller_overrides(args.controller),
            controller_timeout=args.controller_timeout,
            **opts.run_kwargs(),
        )
    n = len(res.rows)
    print(
        f"{n} trial rows in {res.out} ({res.ran} run now, {res.failed} failed); "
        f"wrote {', '.join(res.files)}"
    )
    if not res.failed:
        return 0
    from bullet_cbf.scenario import one_line

    first = next(r for r in res.rows if r.get("status") != "ok")
    print(
        f"bullet-cbf: {res.failed} of {n} trials failed (trial {first.get('index')}: "
        f"{one_line(str(first.get('error', 'no error recorded')))}); their rows are kept "
        "with status 'failed': rerun with --retry-failed to run them again",
        file=sys.stderr,
    )
    return TRIALS_FAILED


def _options(args: argparse.Namespace) -> BatchOptions:
    """The options of every batch-running command (see :func:`_batch_options`), checked."""
    from bullet_cbf.batch import BatchOptions

    return BatchOptions(
        trials=args.trials,
        seed=args.seed,
        workers=args.workers,
        backend=args.backend,
        ray_address=args.ray_address,
        duration=args.duration,
        retry_failed=args.retry_failed,
        progress=not args.no_progress,
    )


@contextlib.contextmanager
def _batch_errors() -> Iterator[None]:
    """Batch input errors (and a scenario's or controller's, wherever they surface) exit
    2; Ctrl-C keeps the finished rows and exits 130."""
    from bullet_cbf.batch import BatchError
    from bullet_cbf.control import ControllerError
    from bullet_cbf.scenario import ScenarioError

    try:
        yield
    except (BatchError, ScenarioError, ControllerError) as exc:
        raise UserError(str(exc)) from None
    except KeyboardInterrupt:
        print(
            "interrupted: finished trials are saved; rerun the same command to finish",
            file=sys.stderr,
        )
        raise SystemExit(130) from None


def _cmd_reproduce(args: argparse.Namespace) -> None:
    from bullet_cbf import experiments

    own = {
        "barrier": args.barrier,
        "scenario": args.scenario,
        "space": args.space,
        "searches": args.searches,
    }
    takes = {"causality": ("scenario",), "falsification": ("space", "searches")}.get(
        args.experiment, ("barrier",)
    )
    for name, value in own.items():
        if value is not None and name not in takes:
            raise UserError(f"--{name}: not an option of 'reproduce {args.experiment}'")
    kwargs: dict[str, object] = {}
    if args.barrier:
        kwargs["forms"] = tuple(dict.fromkeys(args.barrier))
    for name in ("scenario", "space", "searches"):
        if own[name] is not None:
            kwargs[name] = own[name]
    with _batch_errors():
        paths = experiments.reproduce(args.experiment, args.out, _options(args), **kwargs)
    print(paths["md"].read_text(), end="")
    print("wrote " + ", ".join(str(p) for p in paths.values()))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = user_interrupts()
    try:
        status = args.func(args)
    except UserError as exc:
        from bullet_cbf.scenario import one_line

        print(f"bullet-cbf: error: {one_line(str(exc))}", file=sys.stderr)
        return USAGE_ERROR
    except KeyboardInterrupt:
        print(
            f"bullet-cbf: interrupted: '{args.command}' stopped; nothing half-written is left",
            file=sys.stderr,
        )
        return INTERRUPTED
    finally:
        restore_interrupts(previous)
    return int(status or 0)


def entry() -> None:
    """The ``bullet-cbf`` program (and ``python -m bullet_cbf.cli``): :func:`main`, then
    :func:`~bullet_cbf.cli.process.exit_now`."""
    exit_now(main())
