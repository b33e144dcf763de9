"""Batch trials that lose nothing: one seeded trial per index, one durable row per trial.

A batch is ``N`` trials of one scenario (with optional controller overrides and
duration).  Trial ``i`` runs with the seed ``trial_seed(S, i)`` in its own pybullet
DIRECT client, and its metrics become one flat row (:func:`trial`).  The batch
folder holds (formats in :mod:`bullet_cbf.store`):

* ``manifest.json`` — what the batch *is* (scenario name and sha256, seed,
  controllers, duration: the identity a rerun must match) and how each invocation
  ran (``runs``: trials run, backend, workers, package versions, git commit and a
  sha256 of the package's sources — so rows made by different code can be told);
* ``scenario.toml`` — a copy of the scenario text, so a trial can be re-run (plots,
  videos) without the original file;
* ``results.jsonl`` — one JSON row per finished trial, appended, flushed and fsynced
  as each trial finishes (completion order);
* ``results.csv`` — the same rows sorted by trial index (rewritten at the end);
* ``perf.json`` — wall times and worker memory (not part of the rows, which must
  be the same on every backend and machine).

Rules:

* **Resume.**  A rerun on the same folder runs only the trial indices that have
  no row.  A last row cut short by a kill (no final newline) is dropped and that
  trial runs again; rows of finished trials are never rewritten.
* **Failures.**  A trial that raises is recorded with ``status = "failed"``, its
  error and traceback, and the batch goes on.  Trials are deterministic, so a rerun
  does *not* retry failed trials (it would fail the same way); ``retry_failed``
  removes their rows first (the one rewrite of ``results.jsonl``) and runs them
  again — for failures caused by the machine (out of memory, a killed worker).
* **Identity.**  A folder that holds a batch of another scenario (sha256) or with
  other options (seed, controllers, duration) is refused: results are never mixed.
  ``--trials`` may grow between reruns (the batch is extended).
* **Same seeds ⇒ same rows**, whichever backend or worker count: a row holds no
  wall time, host or process id, and every number is rounded (:data:`DIGITS`).

Where the trials run (a local process pool or Ray) is :mod:`bullet_cbf.backends`.
"""

from __future__ import annotations

import datetime
import fcntl
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bullet_cbf import metrics
from bullet_cbf.backends import Backend, make_backend
from bullet_cbf.scenario import Scenario
from bullet_cbf.store import (  # noqa: F401 (re-exported: the batch folder's names)
    FORMAT,
    MANIFEST,
    RESULTS,
    SCENARIO_COPY,
    BatchError,
    ResultsStore,
    check_identity,
    code_sha256,
    encode_row,
    git_commit,
    read_rows,
    rows_csv,
)

DIGITS = 4
"""Decimal places of every number in a row (times are multiples of the 0.05 s tick)."""

OUTPUTS = (RESULTS, "results.csv", MANIFEST, SCENARIO_COPY, "perf.json")
"""The files of a batch folder."""


# -- one trial ------------------------------------------------------------------------------
def trial_seed(batch_seed: int, index: int) -> int:
    """The seed of trial ``index`` of a batch with seed ``batch_seed`` (a uint32)."""
    import numpy as np

    return int(np.random.SeedSequence([int(batch_seed), int(index)]).generate_state(1)[0])


def _r(x: float | None) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), DIGITS) + 0.0  # + 0.0 turns -0.0 into 0.0


def trial(
    scenario: Any,
    seed: int,
    controllers: dict[str, str] | None = None,
    duration: float | None = None,
    index: int = 0,
    catch: bool = True,
    controller_timeout: float | None = None,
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
    * ``deadlock`` and ``deadlock_t`` [s], when it began (on commanded speeds, see
      :mod:`bullet_cbf.metrics`);
    * ``ttc_min`` / ``pet_min`` [s]: SUMO's surrogate safety measures, the smallest
      over all pairs, and the pair (``ttc_min_pair``, ``pet_min_pair``);
    * ``cmd_deviation.<v>`` [m/s]: mean |commanded − nominal speed| over the task
      window, with ``cmd_deviation_ego`` and ``cmd_deviation_others`` (mean over the
      others); ``speed_deviation_integral.<v>`` [m]: ∫|speed − nominal| dt over the
      same window, and its ``_ego`` / ``_others`` forms.  The task window is
      [0, task_time], or the whole run when the task did not complete, so both
      methods of a comparison are measured over the same interaction;
    * ``off_road``, ``controller_errors`` (counts), ``sim_time`` [s].

    With ``catch`` an exception becomes a row with ``status = "failed"``, ``error``
    and ``traceback``; otherwise it propagates.
    """
    head = {"index": int(index), "trial_seed": int(seed)}
    try:
        return (
            head
            | {"status": "ok"}
            | _run_trial(scenario, seed, controllers, duration, controller_timeout)
        )
    except Exception as exc:
        if not catch:
            raise
        return head | {
            "status": "failed",
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
        }


def _run_trial(
    scenario: Any,
    seed: int,
    controllers: dict[str, str] | None,
    duration: float | None,
    controller_timeout: float | None = None,
) -> dict[str, Any]:
    from bullet_cbf import scenario as scenario_mod
    from bullet_cbf.sim import Simulation

    if isinstance(scenario, scenario_mod.Scenario):
        sc = scenario
    elif isinstance(scenario, dict):  # {"text", "source"}: how batches ship it to workers
        text, source = scenario["text"], scenario["source"]
        base = Path(scenario["base_dir"]) if scenario.get("base_dir") else None
        if text.lstrip().startswith("{"):  # built with scenario.from_dict (JSON text)
            sc = scenario_mod.from_dict(json.loads(text), source, text, base)
        else:
            sc = scenario_mod.loads(text, source, base)
    else:
        sc = scenario_mod.load(scenario)
    with Simulation(
        sc,
        seed=seed,
        controllers=controllers or None,
        duration=duration,
        controller_timeout=controller_timeout,
    ) as sim:
        while not sim.step().done:  # Simulation.run without keeping the ticks (flat memory)
            pass
        summary = sim.summary()
    ids = list(summary["completion_time"])[:-1]  # every vehicle, then "task"
    task_time = summary["completion_time"]["task"]
    ego, others = ids[0], ids[1:]
    cmd, spd = summary["cmd_deviation"], summary["speed_deviation_integral"]
    ttc = {k: v for k, v in summary["ttc_min"].items() if v is not None}
    pet = {k: v for k, v in summary["pet_min"].items() if v is not None}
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
        "deadlock": summary["deadlock"],
        "deadlock_t": _r(summary["deadlock_t"]),
        "ttc_min": _r(min(ttc.values())) if ttc else None,
        "ttc_min_pair": min(ttc, key=ttc.get) if ttc else None,
        "pet_min": _r(min(pet.values())) if pet else None,
        "pet_min_pair": min(pet, key=pet.get) if pet else None,
        "off_road": len(summary["off_road"]),
        "controller_errors": len(summary["controller_errors"]),
        "sim_time": _r(summary["duration"]),
        "cmd_deviation_ego": _r(cmd[ego]),
        "cmd_deviation_others": _r(sum(cmd[v] for v in others) / len(others)) if others else None,
        "speed_deviation_integral_ego": _r(spd[ego]),
        "speed_deviation_integral_others": (
            _r(sum(spd[v] for v in others) / len(others)) if others else None
        ),
    }
    for v in ids:
        row[f"completion_time.{v}"] = _r(summary["completion_time"][v])
        row[f"infeasible_steps.{v}"] = summary["infeasible_steps"][v]
        row[f"emergency_brakes.{v}"] = summary["emergency_brakes"][v]
        row[f"unreachable_commands.{v}"] = summary["unreachable_commands"][v]
        row[f"cmd_deviation.{v}"] = _r(cmd[v])
        row[f"speed_deviation_integral.{v}"] = _r(spd[v])
    row["ego"] = ego
    return row


def _task(spec: dict[str, Any]) -> dict[str, Any]:
    """Worker entry point: one trial from a picklable spec, plus its (non-row) perf data."""
    import resource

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
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "row": row,
        "perf": {
            "index": spec["index"],
            "pid": os.getpid(),
            "wall_s": time.perf_counter() - t0,
            "peak_rss_mb": usage.ru_maxrss / 1024.0,  # ru_maxrss is in KiB on Linux
            "rss_mb": _current_rss_mb(),
        },
    }


def _current_rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return None


# -- running a batch ------------------------------------------------------------------------
@dataclass
class BatchResult:
    """What :func:`run_batch` did: every row of the folder (sorted by index) and timings."""

    out: Path
    rows: list[dict[str, Any]]
    ran: int
    """Trials run by this invocation."""
    failed: int
    """Failed rows in the whole folder."""
    wall_s: float
    """Wall time of this invocation's trials [s] (pool start-up included)."""
    perf: list[dict[str, Any]] = field(default_factory=list)
    files: tuple[str, ...] = OUTPUTS
    """The files of the batch folder (all written or updated by every invocation)."""


def run_batch(
    scenario: str | Path | Scenario,
    trials: int,
    out: Path,
    seed: int = 0,
    controllers: dict[str, str] | None = None,
    duration: float | None = None,
    workers: int | None = None,
    backend: str | Backend = "local",
    ray_address: str | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    controller_timeout: float | None = None,
) -> BatchResult:
    """Run (or finish) a batch into ``out``; see the module docstring for the rules.

    ``scenario`` is a path, a shipped name or a loaded
    :class:`~bullet_cbf.scenario.Scenario` (so that paired batches share one text).
    ``backend`` is ``"local"``, ``"ray"`` or a :class:`Backend` already made by
    :func:`make_backend` (to share one pool or Ray connection across batches).
    ``controller_timeout``: each controller call's budget [s] (default: the scenario's).
    Raises :class:`BatchError` for user errors (exit 2 in the CLI).
    """
    from bullet_cbf import control, output
    from bullet_cbf import scenario as scenario_mod
    from bullet_cbf.output import versions, write_atomic

    if not isinstance(trials, int) or trials < 1:
        raise BatchError(f"--trials: must be a whole number >= 1 (got {trials})")
    if workers is not None and workers < 1:
        raise BatchError(f"--workers: must be >= 1 (got {workers})")
    if seed < 0:
        raise BatchError(f"--seed: must be >= 0 (got {seed})")
    controllers = dict(sorted((controllers or {}).items()))
    try:
        scenario_mod.check_seconds(duration)
        scenario_mod.check_seconds(controller_timeout, "--controller-timeout")
        if isinstance(scenario, scenario_mod.Scenario):
            sc, path = scenario, None
        else:
            path = scenario_mod.find(str(scenario))
            sc = scenario_mod.load(path)
        for vid, spec in controllers.items():
            if vid not in sc.vehicle_ids:
                raise BatchError(
                    f"--controller: no vehicle '{vid}' in {sc.source} "
                    f"(vehicles: {', '.join(sc.vehicle_ids)})"
                )
            try:
                control.resolve(spec)
            except control.ControllerError as exc:
                raise BatchError(f"--controller {vid}={spec}: {exc}") from None
    except scenario_mod.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    identity = {
        "scenario": sc.spec.name,
        "scenario_sha256": sc.sha256,
        "seed": int(seed),
        "controllers": controllers,
        "duration": duration,
        "controller_timeout": controller_timeout,
    }
    out = Path(out)
    try:
        output.check_writable(out)
    except output.FolderError as exc:
        raise BatchError(str(exc)) from None
    manifest_path = out / MANIFEST
    try:
        old = json.loads(manifest_path.read_text()) if manifest_path.exists() else None
    except ValueError:
        raise BatchError(f"{manifest_path}: not valid JSON; refusing to guess") from None
    if old is not None:
        check_identity(out, old, identity)
    elif (out / RESULTS).exists():
        raise BatchError(f"{out}: has {RESULTS} but no {MANIFEST}; refusing to mix results")
    elif out.is_dir() and any(out.iterdir()):
        first = sorted(p.name for p in out.iterdir())[0]
        raise BatchError(
            f"--out {out}: is not empty ({first}) and holds no batch ({MANIFEST}); "
            f"refusing to write into it: give a new or empty folder"
        )
    made_backend = isinstance(backend, str)
    if made_backend:  # first: a bad --ray-address must leave no folder behind
        backend = make_backend(backend, workers, ray_address)
    out.mkdir(parents=True, exist_ok=True)
    lock = open(out / ".lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        if made_backend:
            backend.close()
        raise BatchError(f"{out}: another batch is running in this folder") from None
    try:
        store = ResultsStore(out / RESULTS)
        runs = (old or {}).get("runs", [])
        run = {
            "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "trials": trials,
            "ran": None,  # filled in when the run ends (None: interrupted)
            "backend": backend.name,
            "workers": backend.workers,
            "retry_failed": retry_failed,
            "versions": versions(),
            "git": git_commit(),
            "code_sha256": code_sha256(),
        }
        manifest = {
            "format": FORMAT,
            "identity": identity,
            "scenario_source": sc.source,
            "scenario_path": None if path is None else str(path.resolve()),
            "trials": max(trials, (old or {}).get("trials", 0)),
            "trial_seed": "numpy.random.SeedSequence([seed, index]).generate_state(1)[0]",
            "deadlock_time_s": metrics.DEADLOCK_TIME,
            "runs": [*runs, run],
        }

        def save_manifest() -> None:
            write_atomic(manifest_path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")

        save_manifest()
        if not (out / SCENARIO_COPY).exists():
            write_atomic(out / SCENARIO_COPY, sc.text)
        if retry_failed:
            store.drop([i for i, r in store.rows.items() if r.get("status") != "ok"])
        todo = [i for i in range(trials) if i not in store.rows]
        made = [r for r in runs if r.get("ran") != 0]
        if todo and made:
            for key, what in (("versions", "package versions"), ("code_sha256", "source code")):
                if made[-1].get(key) != run[key]:
                    print(
                        f"warning: {out}: {what} differ from the run that made the last "
                        f"rows: new rows may not match the old ones",
                        file=sys.stderr,
                    )
        specs = [
            {
                "scenario_text": sc.text,
                "scenario_source": sc.source,
                "index": i,
                "trial_seed": trial_seed(seed, i),
                "controllers": controllers,
                "duration": duration,
                "controller_timeout": controller_timeout,
                "scenario_dir": None if sc.base_dir is None else str(sc.base_dir),
            }
            for i in todo
        ]
        t0 = time.perf_counter()
        perf = _drive(backend, specs, store, trials, sc.spec.name, progress, on_row)
        wall = time.perf_counter() - t0
        run["ran"] = len(specs)
        save_manifest()
        rows = sorted(store.rows.values(), key=lambda r: r["index"])
        write_atomic(out / "results.csv", rows_csv(rows))
        doc = {"wall_s": wall, "backend": backend.name, "workers": backend.workers, "trials": perf}
        write_atomic(out / "perf.json", json.dumps(doc, indent=1) + "\n")
    finally:
        if "store" in locals():
            store.close()
        if made_backend:
            backend.close()
        lock.close()
    failed = sum(r.get("status") != "ok" for r in rows)
    return BatchResult(out, rows, len(specs), failed, wall, perf)


def _drive(
    backend: Backend,
    specs: list[dict[str, Any]],
    store: ResultsStore,
    total: int,
    name: str,
    progress: bool,
    on_row: Callable[[dict[str, Any]], None] | None,
) -> list[dict[str, Any]]:
    from tqdm import tqdm

    done = sum(1 for i in store.rows if i < total)
    perf = []
    with tqdm(
        total=total,
        initial=done,
        unit="trial",
        desc=name,
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
    ) as bar:
        failed = sum(r.get("status") != "ok" for r in store.rows.values())
        for result in backend.map_unordered(specs):
            store.append(result["row"])
            perf.append(result["perf"])
            failed += result["row"]["status"] != "ok"
            if on_row is not None:
                on_row(result["row"])
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(1)
    return perf
