"""``bullet-cbf falsify``: a search for the trial that breaks a controller
(:mod:`bullet_cbf.falsify`), its outputs, and the replay of the worst counterexample and
the unperturbed scenario with ``bullet-cbf run`` (so that the folder shows what ``run``
shows, and the plots can compare them without running anything)."""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

from bullet_cbf.cli.errors import UserError

DESCRIPTION = (
    "Search a scenario's parameters (a space file: scenario, objective, [overrides], "
    "[[param]] path/low/high/log) for the trial that breaks a controller, with optuna "
    "(random, tpe, cmaes). Each evaluation is one trial with its own recorded seed; the "
    "objective is a robustness (lower is worse; < 0, or any collision, is a violation). "
    "Outputs, in OUT: study.db (the optuna study, SQLite: a killed search resumes with no "
    "evaluation lost or repeated; several processes may search one folder), "
    "evaluations.csv, counterexamples/NN.toml (the best k evaluations' scenario files: "
    "'bullet-cbf run counterexamples/01.toml' replays one), counterexamples/01/ and "
    "counterexamples/unperturbed/ (their run folders), report.md, convergence.png, "
    "manifest.json, perf.json. OUT must be new, empty or this search's folder."
)


def add_falsify_command(sub: argparse._SubParsersAction) -> None:
    from bullet_cbf.paths import SCENARIOS_DIR

    spaces = ", ".join(sorted(p.stem for p in (SCENARIOS_DIR / "falsify").glob("*.toml")))
    p = sub.add_parser(
        "falsify", help="search for the scenario that breaks a controller", description=DESCRIPTION
    )
    p.add_argument("space", help=f"a space file (.toml) or a shipped space: {spaces}")
    p.add_argument("--budget", type=int, required=True, help="evaluations N in all (>= 1)")
    p.add_argument(
        "--sampler",
        choices=["random", "tpe", "cmaes"],
        default="tpe",
        help="optuna's sampler (default tpe)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="search seed S (default 0): the samplers' seeds and evaluation k's trial seed "
        "SeedSequence([S, k]).generate_state(1)[0]",
    )
    p.add_argument("--workers", type=int, help="parallel evaluations (default: all CPUs)")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="default local")
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="HOST:PORT of a running Ray cluster (default: start a local one)",
    )
    p.add_argument(
        "--controller-timeout",
        type=float,
        metavar="S",
        help="wall-time budget of one controller call [s] (default: the scenario's)",
    )
    p.add_argument(
        "--counterexamples",
        type=int,
        metavar="K",
        help="counterexample files kept: the K lowest objectives (default 5)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--out",
        type=Path,
        help="the search's folder (default runs/falsify-<space>-<sampler>-seed<S>); resumed "
        "if it holds this search",
    )
    p.set_defaults(func=cmd_falsify)


def replay(timeout: float | None) -> object:
    """``bullet-cbf run FILE --out FOLDER`` as a callback (its messages kept quiet)."""
    from bullet_cbf.cli.run import run_trial

    def run(path: Path, folder: Path) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            run_trial(str(path), None, folder, {}, None, False, False, timeout)

    return run


def cmd_falsify(args: argparse.Namespace) -> int:
    from bullet_cbf.batch import BatchError
    from bullet_cbf.falsify import outputs
    from bullet_cbf.falsify.search import open_study, search
    from bullet_cbf.falsify.space import load_space
    from bullet_cbf.scenario import ScenarioError

    keep = outputs.COUNTEREXAMPLES_KEPT if args.counterexamples is None else args.counterexamples
    if keep < 0:
        raise UserError(f"--counterexamples: must be >= 0 (got {keep})")
    try:
        space = load_space(args.space)
        out = args.out or Path("runs") / (
            f"falsify-{Path(space.source).stem}-{args.sampler}-seed{args.seed}"
        )
        result = search(
            space,
            args.budget,
            out,
            args.sampler,
            args.seed,
            args.workers,
            args.backend,
            args.ray_address,
            args.controller_timeout,
            not args.no_progress,
        )
    except (ScenarioError, BatchError) as exc:
        raise UserError(str(exc)) from None
    except KeyboardInterrupt:
        print(
            "interrupted: finished evaluations are saved; rerun the same command to finish",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    study = open_study(out)
    found = outputs.write_outputs(
        space,
        study,
        out,
        args.sampler,
        args.seed,
        keep,
        replay(args.controller_timeout),
    )
    best = "none" if found["best"] is None else f"{found['best']:.4g}"
    first = found["first_violation"]
    print(
        f"{found['evaluations']} evaluations in {out} ({result.ran} run now, "
        f"{found['failed']} failed): best {space.spec.objective} {best}, "
        f"{found['violations']} violation(s)"
        + (f", the first at evaluation {first}" if first else "")
    )
    again = found.get("reproduced")
    if again is not None and again["run"] != again["evaluation"]:
        print(
            f"warning: counterexample 01 re-ran with objective {again['run']!r}, its "
            f"evaluation had {again['evaluation']!r}",
            file=sys.stderr,
        )
    print(f"wrote {out / outputs.REPORT}, {out / outputs.EVALUATIONS}, {out / outputs.CONVERGENCE}")
    return 0
