"""Writing a run's outputs: ``trajectory.csv``, ``summary.json`` (byte-stable), versions;
and the output folder itself, which a run only ever replaces when it is its own.

A ``bullet-cbf run`` folder is recognised by its content: a ``summary.json`` with the
keys a run writes, and nothing but the files a run or ``plot`` writes
(:data:`RUN_FILES`, ``figures/`` with :data:`RUN_FIGURES`).  Anything else (a
``thesis.tex``, the current folder) is never replaced.  The new run is written into a
sibling temporary folder and swapped in atomically (:func:`replace_folder`).
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import io
import json
import math
import os
import platform
import secrets
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

COLUMNS = [
    "t", "vehicle", "x", "y", "z", "yaw", "speed", "cmd_speed", "steer", "route_s",
    "lateral", "nominal_speed", "infeasible", "off_road",
    "est_x", "est_y", "est_vx", "est_vy", "est_cov_trace", "active", "solve_us",
]  # fmt: skip
"""Columns of ``trajectory.csv`` (one row per vehicle per control tick).

``est_*`` are the first vehicle's (the ego's) estimates of that vehicle: empty for the
ego itself and for cars it does not track.  ``est_cov_trace`` is the trace of the 4×4
covariance of (x, y, vx, vy).  ``solve_us`` is not written (it is wall time, and the
file must be byte-identical across runs); it stays in memory for benchmarks.
"""

WRITTEN = [c for c in COLUMNS if c != "solve_us"]


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.6f}".rstrip("0").rstrip(".") if v != 0 else "0"
    return str(v)


def written_number(v: float) -> float:
    """``v`` as the CSV files of a run hold it (six decimals; NaN for an empty cell)."""
    text = _fmt(v)
    return float(text) if text else math.nan


def rows_csv(rows: Iterable[dict[str, Any]], columns: list[str]) -> str:
    """CSV text of ``rows`` (dicts) in ``columns`` order, with byte-stable number formats."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_fmt(row.get(c)) for c in columns])
    return buf.getvalue()


def trajectory_csv(ticks: list) -> str:
    return rows_csv((row for tick in ticks for row in tick.rows), WRITTEN)


CAUSALITY_COLUMNS = ["t", "target", "neighbour", "h", "index", "causal", "truth_active"]
"""Columns of ``causality.csv``: the ego's CMS index per tick and pair, its causal flag,
and the ground truth (the target's QP had that constraint active)."""


def causality_csv(records: list[dict[str, Any]]) -> str:
    return rows_csv(records, CAUSALITY_COLUMNS)


def learning_csv(rows: list[dict[str, Any]]) -> str:
    """``learning.csv``: per tick, the target's ᾱ [1/s] the ego's controller receives next
    tick, the number of accepted Algorithm 2 estimates behind it, and learned/prior."""
    return rows_csv(rows, list(rows[0])) if rows else ""


def jsonable(obj: Any, digits: int = 6) -> Any:
    """``obj`` for a JSON document: floats rounded to ``digits`` (NaN and inf → null),
    keys as strings, tuples as lists."""
    if isinstance(obj, float):
        return round(obj, digits) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v, digits) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v, digits) for v in obj]
    return obj


def summary_json(summary: dict) -> str:
    return json.dumps(jsonable(summary), indent=2, sort_keys=True) + "\n"


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    import casadi
    import filterpy
    import numpy

    import bullet_cbf

    pybullet = bullet_cbf.import_pybullet()

    try:
        pybullet_version = version("pybullet")  # the package (3.2.7), not the API number
    except PackageNotFoundError:  # pragma: no cover - a pybullet built from source
        pybullet_version = f"API {pybullet.getAPIVersion()}"

    return {
        "bullet_cbf": bullet_cbf.__version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "casadi": casadi.__version__,
        "filterpy": filterpy.__version__,
        "pybullet": pybullet_version,
    }


def write_atomic(path: Path, text: str | bytes) -> None:
    """Write via a temporary file and rename, so no half-written file is left behind."""
    tmp = path.with_name(path.name + ".tmp")
    mode = "wb" if isinstance(text, bytes) else "w"
    with open(tmp, mode) as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


# -- output folders --------------------------------------------------------------------------
RUN_FILES = (
    "trajectory.csv",
    "summary.json",
    "snapshot.png",
    "causality.csv",
    "learning.csv",
    "scenario.toml",
)
"""Every file ``bullet-cbf run`` writes into its folder (the last three when they apply)."""
FIGURES = "figures"
"""The subfolder ``bullet-cbf plot`` writes into by default."""
RUN_FIGURES = ("control_deviation", "distance", "causality")
"""Stems of the figures ``plot`` draws of a run (``.png``/``.pdf``; ``--video``: ``*.gif``)."""
SUMMARY_KEYS = ("scenario_sha256", "seed", "versions", "completion_time")
"""Keys that make a ``summary.json`` a run's."""


class FolderError(ValueError):
    """An output folder that must not be written or replaced (a user error: exit 2)."""


def check_writable(path: Path, flag: str = "--out") -> None:
    """``path`` can become a folder we write into: it is not a file, not under a file,
    and the nearest existing folder accepts a new entry (tried, then removed)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FolderError(f"{flag} {path}: is a file, not a folder")
    existing = next(p for p in (path, *path.absolute().parents) if p.exists())
    if not existing.is_dir():
        raise FolderError(f"{flag} {path}: {existing} is a file, not a folder")
    probe = existing / f".bullet-cbf-probe-{secrets.token_hex(4)}"
    try:
        os.mkdir(probe)
    except OSError as exc:
        raise FolderError(f"{flag} {path}: cannot write in {existing}: {exc.strerror}") from None
    os.rmdir(probe)


def foreign_entry(folder: Path) -> str | None:
    """The first entry of ``folder`` that is not a run's own (None: it is a run folder)."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return "no summary.json of a run"
    if not isinstance(summary, dict) or not all(k in summary for k in SUMMARY_KEYS):
        return "summary.json is not a run's"
    for entry in sorted(folder.iterdir()):
        if entry.name == FIGURES and entry.is_dir() and not entry.is_symlink():
            for fig in sorted(entry.iterdir()):
                ours = fig.suffix == ".gif" or (
                    fig.stem in RUN_FIGURES and fig.suffix in (".png", ".pdf")
                )
                if not (ours and fig.is_file() and not fig.is_symlink()):
                    return f"{FIGURES}/{fig.name}"
        elif entry.name not in RUN_FILES or not entry.is_file() or entry.is_symlink():
            return entry.name
    return None


def check_run_folder(out: Path) -> None:
    """``out`` may receive a run: new, empty, or a previous run's folder (then replaced)."""
    out = Path(out)
    cwd = Path.cwd().resolve()
    if out.resolve() == cwd or out.resolve() in cwd.parents:
        raise FolderError(f"--out {out}: is the current folder or holds it; give a new folder")
    if out.is_symlink():
        raise FolderError(f"--out {out}: is a symbolic link; give the folder itself")
    check_writable(out)
    if out.is_dir() and any(out.iterdir()):  # an empty folder holds nothing to lose
        other = foreign_entry(out)
        if other is not None:
            raise FolderError(
                f"--out {out}: exists and is not a bullet-cbf run folder ({other}); "
                f"refusing to replace it: give a new folder"
            )


def new_sibling_folder(target: Path) -> Path:
    """An empty hidden folder beside ``target`` (created with the user's umask)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = target.parent / f".{target.name}.tmp-{secrets.token_hex(4)}"
        with contextlib.suppress(FileExistsError):
            os.mkdir(tmp, 0o777)
            return tmp


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def replace_folder(new: Path, target: Path) -> None:
    """Put the folder ``new`` (a sibling) at ``target``, whose old content (checked with
    :func:`check_run_folder`) is deleted: a crash leaves the old run or the new one."""
    if not target.exists():
        new.rename(target)
        return
    if _exchange(new, target):  # target is the new run now, new holds the old one
        shutil.rmtree(new)
        return
    trash = target.parent / f".{target.name}.old-{secrets.token_hex(4)}"
    target.rename(trash)
    new.rename(target)
    shutil.rmtree(trash)
