"""``bullet-cbf run``: one scenario run to the end and its run folder written
(:data:`bullet_cbf.sim.output.RUN_FILES`: trajectory, summary, scenario copy, snapshot,
the learner's files), atomically."""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bullet_cbf.cli.errors import UserError

if TYPE_CHECKING:
    from bullet_cbf.scenario import Scenario
    from bullet_cbf.sim import Simulation


def pace(simulated: float, wall: float) -> str:
    """How fast a run went: '12x real time', '1.5x', '0.31x' (never a bare '0x')."""
    ratio = simulated / max(wall, 1e-9)
    if ratio >= 10:
        return f"{ratio:.0f}x real time"
    return f"{ratio:.2g}x real time"


def count(n: int, what: str) -> str:
    """``n`` of ``what``, plural when n ≠ 1: "1 collision", "3 collisions"."""
    return f"{n} {what}" if n == 1 else f"{n} {what}s"


def _snapshot_note(sim: object, taken: float | None) -> dict[str, object]:
    """The ``snapshot`` entry of summary.json: when the picture was taken, and why then."""
    ego = sim.agents[sim.observer]
    if taken is not None:
        return {"t": taken, "moment": f"{ego.id} reached its merge point"}
    why = "has no merge point" if ego.route.merge_s is None else "never reached its merge point"
    return {"t": sim.t, "moment": f"end of the run: {ego.id} {why}"}


def run_trial(
    scenario_name: str,
    seed: int | None,
    out: Path | None,
    controllers: dict[str, str],
    duration: float | None,
    gui: bool,
    progress: bool,
    controller_timeout: float | None = None,
) -> Path:
    """Run one scenario and write its outputs (:data:`bullet_cbf.sim.output.RUN_FILES`) into
    ``out``, which must be new or a previous run's folder (then replaced atomically) and
    is held locked meanwhile (a second writer is refused)."""
    from bullet_cbf import control, scenario
    from bullet_cbf.sim import Simulation, output
    from bullet_cbf.world import render, world

    try:
        sc = scenario.load(scenario_name)
        scenario.check_duration(sc, duration)
        scenario.check_timeout(controller_timeout)
        scenario.check_controllers(sc, controllers)
    except scenario.ScenarioError as exc:
        raise UserError(str(exc)) from None
    if seed is not None and seed < 0:
        raise UserError("--seed: must be >= 0")
    seed = sc.trial_seed(seed)
    out = out or Path("runs") / f"{sc.spec.name}-seed{seed}"
    try:
        output.check_run_folder(out)
        if gui:
            world.require_display("run without --gui, or under a virtual one: xvfb-run -a")
        sim = Simulation(
            sc,
            seed=seed,
            controllers=controllers,
            gui=gui,
            duration=duration,
            controller_timeout=controller_timeout,
        )
    except (output.FolderError, world.NoDisplayError) as exc:
        raise UserError(str(exc)) from None
    except (scenario.ScenarioError, control.ControllerError) as exc:
        raise UserError(str(exc)) from None
    target = sim.online.target if sim.online is not None else None
    picture: list = []

    def take_snapshot(s: Simulation, tick: object) -> None:
        # the moment of the interaction: when the ego reaches its merge point
        ego = s.agents[s.observer]
        if not picture and ego.route.merge_s is not None and ego.s >= ego.route.merge_s:
            picture.append((s.t, render.snapshot_image(s.world, s.observer, target, s.t)))

    sim.hooks.append(take_snapshot)
    try:
        lock = output.folder_lock(out)  # a second writer of this folder is refused
        with sim, lock:
            done = _simulate(sim, sc, scenario_name, picture, target, progress)
            summary, image, files, wall = done
            _write(out, files, image)
    except output.FolderError as exc:
        raise UserError(str(exc)) from None
    taken = picture[0][0] if picture else None
    written = [name for name in output.RUN_FILES if (out / name).exists()]
    errors = len(summary["controller_errors"])
    print(
        f"{sc.spec.name} seed {seed}: {sim.t:.1f} s simulated in {wall:.1f} s "
        f"({pace(sim.t, wall)}), {count(len(summary['collisions']), 'collision')}, "
        f"{count(errors, 'controller error')}"
        + (f"; stopped: {summary['stop_reason']}" if summary["stop_reason"] else "")
    )
    if taken is None:
        print(f"snapshot.png: {summary['snapshot']['moment']} (taken at t = {sim.t:.2f} s)")
    print(f"wrote {len(written)} files into {out}: {', '.join(written)}")
    return out


def _simulate(
    sim: Simulation, sc: Scenario, name: str, picture: list, target: str | None, progress: bool
) -> tuple:
    """Run ``sim`` to its end: (summary, snapshot image, the files' texts, wall time [s])."""
    from bullet_cbf import scenario
    from bullet_cbf.sim import output
    from bullet_cbf.world import render

    t0 = time.perf_counter()
    ticks = sim.run(progress=progress)
    wall = time.perf_counter() - t0
    summary = sim.summary()
    taken = picture[0][0] if picture else None
    summary["snapshot"] = _snapshot_note(sim, taken)
    path = scenario.find(name)
    # where the scenario came from (a --video re-run resolves its relative paths there)
    summary["scenario_path"] = None if scenario.is_shipped(path) else str(path.resolve())
    if picture:
        image = picture[0][1]
    else:
        note = summary["snapshot"]["moment"]
        image = render.snapshot_image(sim.world, sim.observer, target, sim.t, note)
    files = {
        "trajectory.csv": output.trajectory_csv(ticks),
        "summary.json": output.summary_json(summary),
        "scenario.toml": sc.text,
    }
    if sim.online is not None:
        files["causality.csv"] = output.causality_csv(sim.online.records)
        files["learning.csv"] = output.learning_csv(sim.online.alpha_log)
    return summary, image, files, wall


def _write(out: Path, files: dict[str, str], image: object) -> None:
    """The run's files into a sibling folder, swapped in for ``out`` (held locked)."""
    from PIL import Image

    from bullet_cbf.sim import output

    try:
        tmp = output.new_sibling_folder(out)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write: {exc.strerror}") from None
    try:
        for name, text in files.items():
            output.write_atomic(tmp / name, text)
        Image.fromarray(image).save(tmp / "snapshot.png")
        output.check_run_folder(out)  # again: it may have changed during the run
        output.replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
