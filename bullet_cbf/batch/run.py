"""Batch trials that lose nothing: one seeded trial per index, one durable row per trial.

A batch is ``N`` trials of one scenario (with optional controller overrides and
duration).  Trial ``i`` runs with the seed ``trial_seed(S, i)`` in its own pybullet
DIRECT client, and its metrics become one flat row (:func:`trial`).  The batch
folder holds (formats in :mod:`bullet_cbf.batch.store`):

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
  wall time, host or process id, and every number is rounded
  (:data:`bullet_cbf.batch.trial.DIGITS`).

One trial and its row are :mod:`bullet_cbf.batch.trial`; where the trials run (a local
process pool or Ray) is :mod:`bullet_cbf.batch.backends`.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bullet_cbf import metrics
from bullet_cbf.batch.backends import Backend, Task, make_backend
from bullet_cbf.batch.options import BatchOptions
from bullet_cbf.batch.store import (
    FORMAT,
    MANIFEST,
    RESULTS,
    SCENARIO_COPY,
    BatchError,
    ResultsStore,
    check_identity,
    code_sha256,
    git_commit,
    rows_csv,
)
from bullet_cbf.batch.trial import run_task, trial_seed
from bullet_cbf.scenario import Scenario

OUTPUTS = (RESULTS, "results.csv", MANIFEST, SCENARIO_COPY, "perf.json")
"""The files of a batch folder."""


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
    task: Task = run_task,
) -> BatchResult:
    """Run (or finish) a batch into ``out``; see the module docstring for the rules.

    ``scenario`` is a path, a shipped name or a loaded
    :class:`~bullet_cbf.scenario.Scenario` (so that paired batches share one text).
    ``backend`` is ``"local"``, ``"ray"`` or a :class:`Backend` already made by
    :func:`make_backend` (to share one pool or Ray connection across batches).
    ``controller_timeout``: each controller call's budget [s] (default: the scenario's).
    ``task``: the worker entry point that turns a trial spec into its row and perf data
    (default :func:`run_task`; a module-level function, which workers import by name).
    The batch options (``trials`` to ``progress``) are those of :class:`BatchOptions`
    (``run_batch(sc, opts.trials, out, **opts.run_kwargs())``), checked there.
    Raises :class:`BatchError` for user errors (exit 2 in the CLI).
    """
    from bullet_cbf import scenario as scenario_mod
    from bullet_cbf.sim import output
    from bullet_cbf.sim.output import versions, write_atomic

    BatchOptions(trials=trials, seed=seed, workers=workers, duration=duration)  # checks them
    if trials is None:
        raise BatchError("--trials: must be a whole number >= 1 (got None)")
    controllers = dict(sorted((controllers or {}).items()))
    try:
        scenario_mod.check_timeout(controller_timeout)
        if isinstance(scenario, scenario_mod.Scenario):
            sc, path = scenario, None
        else:
            path = scenario_mod.find(str(scenario))
            sc = scenario_mod.load(path)
        scenario_mod.check_duration(sc, duration)
        scenario_mod.check_controllers(sc, controllers)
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
    with contextlib.ExitStack() as held:
        try:  # first: a second writer is refused before it reads the folder
            held.enter_context(output.folder_lock(out))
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
        if made_backend:
            backend = make_backend(backend, workers, ray_address)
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
            perf = _drive(backend, task, specs, store, trials, sc.spec.name, progress, on_row)
            wall = time.perf_counter() - t0
            run["ran"] = len(specs)
            save_manifest()
            rows = sorted(store.rows.values(), key=lambda r: r["index"])
            write_atomic(out / "results.csv", rows_csv(rows))
            doc = {"wall_s": wall, "backend": backend.name, "workers": backend.workers}
            doc["trials"] = perf
            write_atomic(out / "perf.json", json.dumps(doc, indent=1) + "\n")
        finally:
            if "store" in locals():
                store.close()
            if made_backend:
                backend.close()
    failed = sum(r.get("status") != "ok" for r in rows)
    return BatchResult(out, rows, len(specs), failed, wall, perf)


def _drive(
    backend: Backend,
    task: Task,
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
        for result in backend.map_unordered(specs, task):
            store.append(result["row"])
            perf.append(result["perf"])
            failed += result["row"]["status"] != "ok"
            if on_row is not None:
                on_row(result["row"])
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(1)
    return perf
