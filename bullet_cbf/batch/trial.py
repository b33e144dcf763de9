"""One batch trial: its seed (:func:`trial_seed`), its flat result row (:func:`trial`), the
worker entry point that runs it from a picklable spec (:func:`run_task`) and what a batch
folder says of one of its trials, to re-run it (:func:`folder_trial`).  The rules of a
batch are in :mod:`bullet_cbf.batch.run`."""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from bullet_cbf.batch.backends import failed_row, worker_perf
from bullet_cbf.batch.store import MANIFEST, SCENARIO_COPY, BatchError, rounded

DIGITS = 4
"""Decimal places of every number in a row (times are multiples of the 0.05 s tick)."""


def trial_seed(batch_seed: int, index: int) -> int:
    """The seed of trial ``index`` of a batch with seed ``batch_seed`` (a uint32)."""
    import numpy as np

    return int(np.random.SeedSequence([int(batch_seed), int(index)]).generate_state(1)[0])


def _r(x: float | None) -> float | None:
    return rounded(x, DIGITS)


def trial(
    scenario: Any,
    seed: int,
    controllers: dict[str, str] | None = None,
    duration: float | None = None,
    index: int = 0,
    catch: bool = True,
    controller_timeout: float | None = None,
    hooks: Sequence[Callable[[Any, Any], None]] = (),
    fields: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Run one trial and return its result row (flat: ``name`` or ``name.vehicle`` keys).

    ``scenario`` is a path, a shipped name, a :class:`~bullet_cbf.scenario.Scenario`,
    or ``{"text": ..., "source": ..., "base_dir": ...}`` (the scenario file's text, name
    and folder, where relative controller paths resolve);
    ``seed`` the trial's own seed (``bullet-cbf run SCENARIO --seed <seed>`` replays
    it).  The row holds:

    * ``task_time`` [s] (None if the task did not complete), ``task_time_censored``
      (the run's duration when it did not), ``completion_time.<v>`` [s];
    * ``collisions`` (count of new contacts between cars), ``first_collision_t`` [s];
    * ``min_distance`` [m] between any two car centres, ``min_distance_pair``;
      ``min_h`` [-], ``min_h_pair``, ``min_h_t`` [s] (:mod:`bullet_cbf.metrics`);
    * ``infeasible_steps`` / ``emergency_brakes`` (infeasibility onsets) /
      ``unreachable_commands`` (:func:`bullet_cbf.cbf.unreachable`): totals and
      ``.<v>`` per vehicle;
    * ``car_ticks`` (cars × control ticks); ``override_steps`` /
      ``certificate_violations``: the ``brake`` form's counters (:mod:`bullet_cbf.backup`;
      0 for the other forms);
    * ``deadlock`` and ``deadlock_t`` [s], when it began (on commanded speeds, see
      :mod:`bullet_cbf.metrics`);
    * ``ttc_min`` / ``pet_min`` [s]: SUMO's surrogate safety measures, the smallest
      over all pairs, and the pair (``ttc_min_pair``, ``pet_min_pair``); ``drac_max``
      [m/s²] the largest DRAC and its pair;
    * ``hard_brakes`` (onsets of commanded decelerations > 4 m/s² or emergency brakes;
      ``hard_brakes_others`` without the ego, ``.<v>`` per vehicle) and
      ``infeasible_share`` (share of car-ticks with an infeasible filter);
    * ``cmd_deviation.<v>`` [m/s]: mean |commanded − nominal speed| over the task
      window (the ego's: ``cmd_deviation.<ego>``, ``ego`` naming it), with
      ``cmd_deviation_others`` (mean over the others); ``speed_deviation_integral.<v>``
      [m]: ∫|speed − nominal| dt over the same window, and its ``_others`` form.  The task window is
      [0, task_time], or the whole run when the task did not complete, so both
      methods of a comparison are measured over the same interaction;
    * ``off_road``, ``controller_errors`` (counts), ``sim_time`` [s].

    ``hooks`` are added to the simulation's (``f(sim, tick)`` after every tick) and
    ``fields(summary)`` adds its columns to the row (how a falsification search measures
    its objective in the same trial).  With ``catch`` an exception (in them too) becomes
    a row with ``status = "failed"``, ``error`` and ``traceback``; otherwise it
    propagates.
    """
    head = {"index": int(index), "trial_seed": int(seed)}
    try:
        row = _run_trial(scenario, seed, controllers, duration, controller_timeout, hooks, fields)
        return head | {"status": "ok"} | row
    except Exception as exc:
        if not catch:
            raise
        return failed_row(index, seed, f"{type(exc).__name__}: {exc}", traceback.format_exc())


def _run_trial(
    scenario: Any,
    seed: int,
    controllers: dict[str, str] | None,
    duration: float | None,
    controller_timeout: float | None = None,
    hooks: Sequence[Callable[[Any, Any], None]] = (),
    fields: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    from bullet_cbf import scenario as scenario_mod
    from bullet_cbf.sim import Simulation

    if isinstance(scenario, scenario_mod.Scenario):
        sc = scenario
    elif isinstance(scenario, dict):  # {"text", "source"}: how batches ship it to workers
        base = Path(scenario["base_dir"]) if scenario.get("base_dir") else None
        sc = scenario_mod.from_text(scenario["text"], scenario["source"], base)
    else:
        sc = scenario_mod.load(scenario)
    with Simulation(
        sc,
        seed=seed,
        controllers=controllers or None,
        duration=duration,
        controller_timeout=controller_timeout,
    ) as sim:
        sim.hooks.extend(hooks)
        sim.run(keep=False)
        summary = sim.summary()
    ids = list(summary["completion_time"])[:-1]  # every vehicle, then "task"
    task_time = summary["completion_time"]["task"]
    ego, others = ids[0], ids[1:]
    cmd, spd = summary["cmd_deviation"], summary["speed_deviation_integral"]
    ttc = {k: v for k, v in summary["ttc_min"].items() if v is not None}
    pet = {k: v for k, v in summary["pet_min"].items() if v is not None}
    drac = {k: v for k, v in summary["drac_max"].items() if v is not None}
    car_ticks = len(ids) * round(summary["duration"] * summary["control_rate"])
    row: dict[str, Any] = {
        "task_time": _r(task_time),
        "task_time_censored": _r(summary["duration"] if task_time is None else task_time),
        "collisions": len(summary["collisions"]),
        "first_collision_t": _r(summary["collisions"][0]["t"]) if summary["collisions"] else None,
        "min_distance": _r(summary["min_distance"]),
        "min_distance_pair": "-".join(summary["min_distance_pair"] or []) or None,
        "min_h": _r(summary["min_h"]),
        "min_h_pair": "-".join(summary["min_h_pair"] or []) or None,
        "min_h_t": _r(summary["min_h_t"]),
        "infeasible_steps": sum(summary["infeasible_steps"].values()),
        "emergency_brakes": sum(summary["emergency_brakes"].values()),
        "unreachable_commands": sum(summary["unreachable_commands"].values()),
        "car_ticks": car_ticks,
        "override_steps": sum(summary.get("override_steps", {}).values()),
        "certificate_violations": sum(summary.get("certificate_violations", {}).values()),
        "deadlock": summary["deadlock"],
        "deadlock_t": _r(summary["deadlock_t"]),
        "ttc_min": _r(min(ttc.values())) if ttc else None,
        "ttc_min_pair": min(ttc, key=ttc.get) if ttc else None,
        "pet_min": _r(min(pet.values())) if pet else None,
        "pet_min_pair": min(pet, key=pet.get) if pet else None,
        "drac_max": _r(max(drac.values())) if drac else None,
        "drac_max_pair": max(drac, key=drac.get) if drac else None,
        "hard_brakes": sum(summary["hard_brakes"].values()),
        "hard_brakes_others": sum(summary["hard_brakes"][v] for v in others),
        "infeasible_share": _r(summary["infeasible_share"]),
        "off_road": len(summary["off_road"]),
        "controller_errors": len(summary["controller_errors"]),
        "sim_time": _r(summary["duration"]),
        "cmd_deviation_others": _r(sum(cmd[v] for v in others) / len(others)) if others else None,
        "speed_deviation_integral_others": (
            _r(sum(spd[v] for v in others) / len(others)) if others else None
        ),
    }
    for v in ids:
        row[f"completion_time.{v}"] = _r(summary["completion_time"][v])
        row[f"infeasible_steps.{v}"] = summary["infeasible_steps"][v]
        row[f"emergency_brakes.{v}"] = summary["emergency_brakes"][v]
        row[f"unreachable_commands.{v}"] = summary["unreachable_commands"][v]
        row[f"hard_brakes.{v}"] = summary["hard_brakes"][v]
        row[f"override_steps.{v}"] = summary.get("override_steps", {}).get(v, 0)
        row[f"cmd_deviation.{v}"] = _r(cmd[v])
        row[f"speed_deviation_integral.{v}"] = _r(spd[v])
    row["ego"] = ego
    if fields is not None:
        row.update(fields(summary))
    return row


def run_task(spec: dict[str, Any]) -> dict[str, Any]:
    """The default worker entry point (:func:`run_batch`'s ``task``): one trial from a
    picklable spec, plus its (non-row) perf data."""
    t0 = time.perf_counter()
    row = trial(
        {
            "text": spec["scenario_text"],
            "source": spec["scenario_source"],
            "base_dir": spec.get("scenario_dir"),
        },
        spec["trial_seed"],
        spec["controllers"],
        spec["duration"],
        index=spec["index"],
        controller_timeout=spec.get("controller_timeout"),
    )
    return {"row": row, "perf": worker_perf(spec["index"], t0)}


class FolderTrial(NamedTuple):
    """What a batch folder says of one trial: enough to run it again."""

    scenario: Any
    """The :class:`~bullet_cbf.scenario.Scenario` of the folder's ``scenario.toml``."""
    seed: int
    controllers: dict[str, str]
    duration: float | None


def folder_trial(folder: Path, index: int) -> FolderTrial:
    """Trial ``index`` of the batch folder ``folder``, from its ``manifest.json`` and
    ``scenario.toml`` (relative controller paths resolve where the original file was).
    Loading the scenario imports the controllers it names: this is for re-running.
    Raises :class:`BatchError` when ``folder`` holds no batch or no such trial."""
    from bullet_cbf.scenario import MAX_FILE_BYTES, ScenarioError, from_text, read_regular

    folder = Path(folder)
    manifest = check_trial(folder, index)
    ident = manifest["identity"]
    original = manifest.get("scenario_path")
    base = Path(original).parent if isinstance(original, str) else None
    copy = folder / SCENARIO_COPY
    try:
        text = read_regular(copy, MAX_FILE_BYTES).decode("utf-8")
        sc = from_text(text, str(manifest.get("scenario_source", copy.name)), base)
    except (OSError, ValueError) as exc:  # ScenarioError too
        raise BatchError(str(exc) if isinstance(exc, ScenarioError) else f"{copy}: {exc}") from None
    return FolderTrial(
        sc, trial_seed(ident["seed"], index), ident["controllers"], ident["duration"]
    )


def check_trial(folder: Path, index: int) -> dict[str, Any]:
    """The manifest of the batch folder ``folder``, which has a trial ``index`` (read
    without loading its scenario); BatchError otherwise."""
    if not (Path(folder) / MANIFEST).is_file():
        raise BatchError(f"{folder}: no {MANIFEST} (not a batch folder)")
    manifest = _manifest(Path(folder) / MANIFEST)
    if not 0 <= index < manifest["trials"]:
        raise BatchError(f"--trial: {folder} has trials 0..{manifest['trials'] - 1}, not {index}")
    return manifest


def _manifest(path: Path) -> dict[str, Any]:
    """A batch folder's ``manifest.json``, checked enough to re-run a trial of it."""
    try:
        manifest = json.loads(path.read_text())
        ident, trials = manifest["identity"], manifest["trials"]
        if not isinstance(ident, dict) or not isinstance(trials, int):
            raise TypeError
        seed, controllers = ident["seed"], ident["controllers"]
        if not isinstance(seed, int) or not isinstance(controllers, dict):
            raise TypeError
    except (OSError, ValueError, KeyError, TypeError):
        raise BatchError(f"{path}: not the manifest of a batch") from None
    return manifest
