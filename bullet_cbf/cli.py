"""The ``bullet-cbf`` command: thin subcommands over the library.

Errors a user can cause (a bad scenario file, a bad option) print one message
naming the file and the field and exit with status 2; nothing half-written is left.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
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
            target = "s5" if "s5" in sim.agents else None
            render.snapshot(sim.world, tmp / "snapshot.png", sim.ids[0], target)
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
    return parser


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
