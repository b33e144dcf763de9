"""A falsify folder: its files, and the guard that writes only into a new or empty folder
or the same search's own (``manifest.json`` says which search it holds).

=====================  =================================================================
``study.db``           the optuna study (RDB storage, SQLite): every evaluation's
                       parameters, value, row and driver; the search resumes from it
``manifest.json``      what the search *is* (space and scenario sha256, sampler, seed,
                       controller budget: a rerun must match) and each invocation
``space.toml``         a copy of the space text; ``scenario.toml`` of its scenario's
``evaluations.csv``    one row per evaluation (:mod:`bullet_cbf.falsify.outputs`)
``counterexamples/``   ``NN.toml``: the best k evaluations' scenario files; ``01/`` and
                       ``unperturbed/``: their ``bullet-cbf run`` folders (the CLI's)
``report.md``          the table; ``convergence.png``: best objective so far
``perf.json``          wall time, process and Ray node of every evaluation
=====================  =================================================================
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bullet_cbf.batch.store import BatchError, code_sha256, git_commit

STUDY = "study.db"
STUDY_NAME = "falsify"
MANIFEST = "manifest.json"
SPACE_COPY = "space.toml"
SCENARIO_COPY = "scenario.toml"
EVALUATIONS = "evaluations.csv"
COUNTEREXAMPLES = "counterexamples"
UNPERTURBED = "unperturbed"
REPORT = "report.md"
CONVERGENCE = "convergence.png"
PERF = "perf.json"
KIND = "falsify"
"""``manifest.json``'s ``kind``: what tells a falsify folder from a batch folder."""
FORMAT = 1


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """The folder's lock file (``.lock``), held while a driver asks, counts, settles or
    writes the manifest (several drivers may search one folder's study)."""
    with open(Path(out) / ".lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def is_falsify_folder(folder: Path) -> bool:
    """True for a folder written by ``bullet-cbf falsify``."""
    try:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(manifest, dict) and manifest.get("kind") == KIND


def read_manifest(folder: Path) -> dict[str, Any]:
    return json.loads((Path(folder) / MANIFEST).read_text())


def open_folder(
    out: Path,
    space: Any,
    sampler: str,
    seed: int,
    controller_timeout: float | None,
    budget: int,
    backend: Any,
) -> None:
    """Check ``out`` (BatchError if it is not new, empty or this search's) and record this
    invocation in its manifest."""
    from bullet_cbf.sim import output

    identity = {
        "space": space.source,
        "space_sha256": space.sha256,
        "scenario": space.scenario.spec.name,
        "scenario_sha256": space.scenario.sha256,
        "sampler": sampler,
        "seed": int(seed),
        "controller_timeout": controller_timeout,
    }
    out = Path(out)
    try:
        output.check_writable(out)
    except output.FolderError as exc:
        raise BatchError(str(exc)) from None
    if (out / MANIFEST).exists():
        try:
            old = read_manifest(out)
        except ValueError:
            raise BatchError(f"{out / MANIFEST}: not valid JSON; refusing to guess") from None
        _check_identity(out, old, identity)
    elif out.is_dir() and any(out.iterdir()):
        first = sorted(p.name for p in out.iterdir())[0]
        raise BatchError(
            f"--out {out}: is not empty ({first}) and holds no falsification search "
            f"({MANIFEST}); refusing to write into it: give a new or empty folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    run = {
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "budget": budget,
        "backend": backend.name,
        "workers": backend.workers,
        "versions": output.versions(),
        "git": git_commit(),
        "code_sha256": code_sha256(),
    }
    with locked(out):
        old = read_manifest(out) if (out / MANIFEST).exists() else {}
        manifest = {
            "format": FORMAT,
            "kind": KIND,
            "identity": identity,
            "objective": space.spec.objective,
            "stl": space.spec.stl,
            "params": [p.model_dump() for p in space.spec.param],
            "space_path": None if space.path is None else str(Path(space.path).resolve()),
            "trial_seed": "numpy.random.SeedSequence([seed, number]).generate_state(1)[0]",
            "budget": max(budget, old.get("budget", 0)),
            "runs": [*old.get("runs", []), run],
        }
        output.write_atomic(out / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        if not (out / SPACE_COPY).exists():
            output.write_atomic(out / SPACE_COPY, space.text)
        if not (out / SCENARIO_COPY).exists():
            output.write_atomic(out / SCENARIO_COPY, space.scenario.text)


def _check_identity(out: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    if old.get("kind") != KIND:
        raise BatchError(
            f"--out {out}: holds no falsification search ({MANIFEST} is not a falsify "
            f"manifest); refusing to write into it: give a new or empty folder"
        )
    o = old.get("identity", {})

    def shown(ident: dict[str, Any], key: str) -> Any:
        if key.endswith("_sha256"):
            return f"{ident.get(key[: -len('_sha256')])} (sha256 {str(ident.get(key))[:12]})"
        return repr(ident.get(key))

    flags = (
        ("space_sha256", "the space"),
        ("scenario_sha256", "the scenario"),
        ("sampler", "--sampler"),
        ("seed", "--seed"),
        ("controller_timeout", "--controller-timeout"),
    )
    for key, what in flags:
        if o.get(key) != new[key]:
            raise BatchError(
                f"--out {out}: holds a search with {what} {shown(o, key)}, this one has "
                f"{shown(new, key)}; refusing to mix evaluations: use another --out"
            )
