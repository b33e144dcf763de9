"""The search of ``bullet-cbf falsify``: an optuna study in ``DIR/study.db`` (RDB storage,
SQLite), its evaluations run through the batch backends (:mod:`bullet_cbf.batch.backends`:
a local process pool or Ray) by :func:`bullet_cbf.falsify.objective.evaluate`.

Rules (the folder's files: :mod:`bullet_cbf.falsify.outputs`):

* **Evaluation k** (k = 0, 1, ...: the ``number`` column) runs with the trial seed
  ``trial_seed(S, k)`` (``SeedSequence([S, k])``, as batch trial k) and the sampler
  that suggests its parameters is made for it, seeded by the first child of that
  sequence (:func:`sampler_seed`).  Everything else the sampler knows is in the study,
  so with one worker the same space, sampler and seed give the same evaluations run
  after run, on either backend, and a search killed and resumed gives the same ones as
  one that was never stopped.  With W workers the order in which results reach the
  sampler may differ (as optuna documents for parallel studies); each row is still
  reproducible from its parameters and seed.
* **Exactly N.**  A new evaluation is asked for only while the evaluated and running
  ones number fewer than ``--budget``; a rerun with a larger budget extends the search.
  An evaluation is a trial that finished: optuna's COMPLETE, or FAIL with its row (the
  trial raised, or its worker died: kept, like a failed batch row).
* **Orphans.**  Each running evaluation records its driver (host, pid, process start
  time).  A RUNNING trial whose driver is gone (killed: SIGKILL, a crash, Ctrl-C) is
  settled by the next driver that opens the study: told with its row if the row was
  saved, else marked FAIL and enqueued again (optuna's ``enqueue_trial``) with the
  same parameters, evaluation number and seed, and the re-run is the evaluation.
  Nothing is lost or repeated.
* **Several drivers, one study** (optuna's distributed mode over a shared database):
  ``bullet-cbf falsify`` started twice on one folder searches one study together; the
  asking, counting and settling happen under a lock file (``DIR/.lock``), so the
  budget holds exactly.  SQLite is a local file: drivers share a machine, and other
  machines join through the Ray backend (``--ray-address``).
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial, Trial, TrialState

from bullet_cbf.batch.backends import Backend, make_backend
from bullet_cbf.batch.store import BatchError
from bullet_cbf.batch.trial import trial_seed
from bullet_cbf.falsify.folder import STUDY, STUDY_NAME, locked, open_folder
from bullet_cbf.falsify.space import Space, scenario_toml

SAMPLERS = ("random", "tpe", "cmaes")
"""``--sampler``: optuna's RandomSampler, TPESampler (default) and CmaEsSampler."""

ROW_KEYS = (
    "status", "objective", "violation", "collisions", "min_h", "min_h_pair", "min_h_t",
    "min_distance", "min_distance_pair", "ttc_min", "ttc_min_pair", "task_time",
    "infeasible_steps", "emergency_brakes", "unreachable_commands", "deadlock",
    "controller_errors", "off_road", "error",
)  # fmt: skip
"""The columns of a trial's row an evaluation keeps in the study (user attribute ``row``)."""


def sampler_seed(seed: int, number: int) -> int:
    """The seed of the sampler that suggests evaluation ``number`` of search ``seed``."""
    child = np.random.SeedSequence([int(seed), int(number)]).spawn(1)[0]
    return int(child.generate_state(1)[0])


def make_sampler(kind: str, seed: int) -> optuna.samplers.BaseSampler:
    """An optuna sampler by name (optuna's defaults otherwise)."""
    if kind == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if kind == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if kind == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed)
    raise BatchError(f"--sampler: unknown sampler '{kind}' ({', '.join(SAMPLERS)})")


@dataclass
class SearchResult:
    out: Path
    ran: int
    """Evaluations this invocation ran."""
    wall_s: float


# -- the study -----------------------------------------------------------------------------
def open_study(out: Path) -> optuna.Study:
    """The study of a falsify folder (created if new)."""
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    with locked(out):  # two drivers creating the tables at once: one would fail
        storage = optuna.storages.RDBStorage(
            f"sqlite:///{Path(out).resolve() / STUDY}",
            engine_kwargs={"connect_args": {"timeout": 60}},  # [s]: other drivers' writes
        )
        return optuna.create_study(
            storage=storage, study_name=STUDY_NAME, direction="minimize", load_if_exists=True
        )


def is_evaluation(t: FrozenTrial) -> bool:
    """A finished evaluation: COMPLETE, or FAIL with its row (not an orphan's FAIL)."""
    return t.state == TrialState.COMPLETE or (t.state == TrialState.FAIL and "row" in t.user_attrs)


def evaluations(study: optuna.Study) -> list[FrozenTrial]:
    """The finished evaluations, by evaluation number."""
    done = [t for t in study.get_trials(deepcopy=False) if is_evaluation(t)]
    return sorted(done, key=lambda t: t.user_attrs["number"])


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot; None if unknown)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


DRIVER = {"host": socket.gethostname(), "pid": os.getpid(), "start": _process_start(os.getpid())}
"""This process, as recorded in every evaluation it runs."""


def _driver_alive(driver: dict[str, Any] | None) -> bool:
    if driver is None:
        return False  # asked but never claimed: its driver died in the claim
    if driver.get("host") != DRIVER["host"]:
        return True  # another machine's: cannot be told
    pid = int(driver["pid"])
    if pid == os.getpid():
        return driver.get("start") == DRIVER["start"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return driver.get("start") is None or _process_start(pid) == driver.get("start")


def settle(study: optuna.Study, trial: FrozenTrial) -> None:
    """Settle a RUNNING trial whose driver is gone (see the module docstring)."""
    row = trial.user_attrs.get("row")
    with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError, RuntimeError):
        if row is not None and row["status"] == "ok":
            study.tell(trial.number, row["objective"])
            return
        study.tell(trial.number, state=TrialState.FAIL)
        if row is None and "number" in trial.user_attrs:  # (none: its driver died asking)
            attrs = {k: trial.user_attrs[k] for k in ("number", "trial_seed")}
            study.enqueue_trial(trial.params, user_attrs=attrs | {"retry_of": trial.number})


def claim(
    study: optuna.Study, out: Path, space: Space, sampler: str, seed: int, budget: int
) -> tuple[Trial, dict[str, float]] | None:
    """Ask for the next evaluation (None when the budget is used up), settling orphans."""
    with locked(out):
        trials = study.get_trials(deepcopy=False)
        for t in trials:
            if t.state == TrialState.RUNNING and not _driver_alive(t.user_attrs.get("driver")):
                settle(study, t)
        trials = study.get_trials(deepcopy=False)
        held = (TrialState.RUNNING, TrialState.WAITING)  # a WAITING re-run holds its number
        used = {
            t.user_attrs["number"]
            for t in trials
            if "number" in t.user_attrs and (is_evaluation(t) or t.state in held)
        }
        taken = sum(is_evaluation(t) or t.state == TrialState.RUNNING for t in trials)
        if taken >= budget:
            return None
        number = min(set(range(len(used) + 1)) - used)  # the first free evaluation number
        study.sampler = make_sampler(sampler, sampler_seed(seed, number))
        trial = study.ask()
        values = {
            p.path: trial.suggest_float(p.path, p.low, p.high, log=p.log) for p in space.spec.param
        }
        if "number" not in trial.user_attrs:  # a re-run of an orphan keeps its own
            trial.set_user_attr("number", number)
            trial.set_user_attr("trial_seed", trial_seed(seed, number))
        trial.set_user_attr("driver", DRIVER)
    return trial, values


def evaluation_text(space: Space, values: dict[str, float], number: int, seed: int) -> str:
    """The scenario file of evaluation ``number``: what its trial runs and its
    counterexample file holds (``bullet-cbf run`` on it replays the trial)."""
    lines = [
        f"# bullet-cbf falsify: evaluation {number} of the space {space.source} "
        f"(scenario {space.spec.scenario}, objective {space.spec.objective})",
        f"# trial seed {seed} (the seed below); the searched parameters:",
        *(f"#   {path} = {value!r}" for path, value in values.items()),
        "# every other field is the space's scenario with its overrides",
    ]
    return scenario_toml(space.data(values, seed), "\n".join(lines) + "\n\n")


def eval_spec(
    space: Space, trial: Trial, values: dict[str, float], timeout: float | None
) -> dict[str, Any]:
    number, seed = trial.user_attrs["number"], trial.user_attrs["trial_seed"]
    base = space.scenario.base_dir
    return {
        "index": number,
        "trial_seed": seed,
        "scenario_text": evaluation_text(space, values, number, seed),
        "scenario_source": f"{space.source} evaluation {number}",
        "scenario_dir": None if base is None else str(base),
        "controller_timeout": timeout,
        "objective": space.spec.objective,
        "stl": space.spec.stl,
    }


def record(study: optuna.Study, trial: Trial, result: dict[str, Any]) -> None:
    """Save an evaluation's row and perf data in the study, then tell its value."""
    row = result["row"]
    trial.set_user_attr("row", {k: row.get(k) for k in ROW_KEYS if k in row})
    trial.set_user_attr("perf", result["perf"])
    if row["status"] == "ok":
        study.tell(trial, row["objective"])
    else:
        study.tell(trial, state=TrialState.FAIL)


# -- the driver ----------------------------------------------------------------------------
def search(
    space: Space,
    budget: int,
    out: Path,
    sampler: str = "tpe",
    seed: int = 0,
    workers: int | None = None,
    backend: str | Backend = "local",
    ray_address: str | None = None,
    controller_timeout: float | None = None,
    progress: bool = True,
) -> SearchResult:
    """Run (or resume, or join) the search of ``space`` into ``out`` until it holds
    ``budget`` evaluations; see the module docstring.  Raises :class:`BatchError` for
    user errors (exit 2 in the CLI)."""
    from tqdm import tqdm

    from bullet_cbf import scenario as scenario_mod

    if not isinstance(budget, int) or isinstance(budget, bool) or budget < 1:
        raise BatchError(f"--budget: must be a whole number >= 1 (got {budget})")
    if seed < 0:
        raise BatchError(f"--seed: must be >= 0 (got {seed})")
    make_sampler(sampler, 0)  # a bad name fails before anything is written
    try:
        scenario_mod.check_seconds(controller_timeout, "--controller-timeout")
    except scenario_mod.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    out = Path(out)
    made = isinstance(backend, str)
    if made:  # first: a bad --ray-address must leave no folder behind
        backend = make_backend(backend, workers, ray_address)
    t0 = time.perf_counter()
    try:
        open_folder(out, space, sampler, seed, controller_timeout, budget, backend)
        study = open_study(out)
        inflight: dict[int, Trial] = {}

        def specs() -> Iterator[dict[str, Any]]:
            while (got := claim(study, out, space, sampler, seed, budget)) is not None:
                trial, values = got
                inflight[trial.user_attrs["number"]] = trial
                yield eval_spec(space, trial, values, controller_timeout)

        done = len(evaluations(study))
        ran = 0
        bar = tqdm(
            total=budget,
            initial=min(done, budget),
            unit="eval",
            desc=f"falsify {space.source} ({sampler})",
            disable=not progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        try:
            from bullet_cbf.falsify.objective import evaluate

            for result in backend.map_unordered(specs(), evaluate):
                record(study, inflight.pop(result["row"]["index"]), result)
                ran += 1
                bar.update(1)
        finally:
            bar.close()
            if inflight:  # Ctrl-C or an error: this driver's unfinished ones
                with locked(out):
                    frozen = {t.number: t for t in study.get_trials(deepcopy=False)}
                    for trial in inflight.values():
                        settle(study, frozen[trial.number])
    finally:
        if made:
            backend.close()
    return SearchResult(out, ran, time.perf_counter() - t0)
