"""Writing a run's outputs: ``trajectory.csv``, ``summary.json`` (byte-stable), versions;
and output folders, which a command only ever writes when they are new, empty or its own.

A ``bullet-cbf run`` folder is recognised by its content: a ``summary.json`` with the
keys a run writes, and nothing but the files a run or ``plot`` writes
(:data:`RUN_LAYOUT`).  Anything else (a ``thesis.tex``, the current folder) is never
replaced.  The new run is written into a sibling temporary folder and swapped in
atomically (:func:`replace_folder`).  Every other command that writes a folder
(``batch``, ``reproduce``, ``plot``) uses the same guard with its own layout
(:func:`check_output_folder`, :func:`foreign_in`), and holds the folder locked while it
writes (:func:`folder_lock`: a second writer is refused).
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import fcntl
import fnmatch
import io
import json
import math
import os
import platform
import secrets
import shutil
from collections.abc import Callable, Iterable, Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

COLUMNS = [
    "t", "vehicle", "x", "y", "z", "yaw", "speed", "cmd_speed", "steer", "route_s",
    "lateral", "nominal_speed", "infeasible", "off_road",
    "est_x", "est_y", "est_vx", "est_vy", "est_cov_trace", "active",
]  # fmt: skip
"""Columns of ``trajectory.csv`` (one row per vehicle per control tick).

``est_*`` are the first vehicle's (the ego's) estimates of that vehicle: empty for the
ego itself and for cars it does not track.  ``est_cov_trace`` is the trace of the 4×4
covariance of (x, y, vx, vy).  ``active``: the ``;``-joined ids of the cars whose CBF
rows bind (:attr:`bullet_cbf.control.Decision.active`).  No wall time is written (the file
is byte-identical across runs): a decision's solve time stays in its ``info``.
"""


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


def rows_csv(
    rows: Iterable[dict[str, Any]], columns: list[str], cell: Callable[[Any], str] = _fmt
) -> str:
    """CSV text of ``rows`` (dicts) in ``columns`` order, each value written by ``cell``
    (default: the runs' byte-stable six-decimal format)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([cell(row.get(c)) for c in columns])
    return buf.getvalue()


def trajectory_csv(ticks: list) -> str:
    return rows_csv((row for tick in ticks for row in tick.rows), COLUMNS)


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


VERSIONED = ("numpy", "casadi", "filterpy", "pybullet")
"""The libraries whose versions a run records beside bullet_cbf's and Python's."""


def versions() -> dict[str, str]:
    """Package versions from their installed metadata (no package is imported to read
    one: importing filterpy alone pulls in scipy.stats, ~2 s); pybullet's is the
    package's (3.2.7), not its API number."""
    import bullet_cbf

    out = {"bullet_cbf": bullet_cbf.__version__, "python": platform.python_version()}
    return out | _installed(VERSIONED)


def _installed(names: Iterable[str]) -> dict[str, str]:
    """Name → installed version of each package (from its metadata; "unknown" when it is
    not installed as a distribution, e.g. built from source)."""
    out = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:  # pragma: no cover - built from source, not installed
            out[name] = "unknown"
    return out


PLATFORM_LIBRARIES = ("numpy", "scipy", "numba", "llvmlite", "pybullet", "casadi", "filterpy")
"""The libraries whose builds decide a run's last digits (:func:`platform_fingerprint`)."""


def platform_fingerprint() -> dict[str, Any]:
    """What a run's bytes depend on beyond the scenario and seed (``summary.json``'s
    ``platform``): the architecture and C library; the versions of the numerical
    libraries; the SIMD targets numpy's ufuncs dispatch to on this CPU (its AVX-512
    ``sin``/``cos``/``exp`` round differently from the AVX2 and baseline ones); and
    the kernel set OpenBLAS picked for this CPU (``OPENBLAS_CORETYPE`` changes it).
    numba's target CPU is left out: forcing it (``NUMBA_CPU_NAME``) changed no byte.
    Two machines with the same fingerprint write the same bytes."""
    import numpy as np
    from threadpoolctl import threadpool_info

    blas = [f"{i.get('internal_api')} {i.get('version')} {i.get('architecture')}"
            for i in threadpool_info() if i.get("user_api") == "blas"]  # fmt: skip
    out: dict[str, Any] = {
        "machine": platform.machine(),
        "libc": " ".join(platform.libc_ver()),
        "python": platform.python_version(),
        "numpy_simd": np.show_config(mode="dicts")["SIMD Extensions"].get("found", []),
        "blas": sorted(set(blas)),
    }
    return out | _installed(PLATFORM_LIBRARIES)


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

FILE = "file"
"""In a :data:`Layout`: a regular file."""
FOLDER = "folder"
"""In a :data:`Layout`: a folder of any content (one that its own writer guards, such as
a batch folder inside a ``reproduce`` folder)."""
Layout = dict[str, Any]
"""What a command writes into its folder: a name pattern (``fnmatch``, first match wins)
→ :data:`FILE`, :data:`FOLDER` or the layout of a subfolder."""

RUN_LAYOUT: Layout = {name: FILE for name in RUN_FILES} | {
    FIGURES: {f"{s}.{e}": FILE for s in RUN_FIGURES for e in ("png", "pdf")} | {"*.gif": FILE}
}
"""A ``bullet-cbf run`` folder: its files, and ``figures/`` as ``plot`` fills it."""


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


def foreign_in(folder: Path, layout: Layout, at: str = "") -> str | None:
    """The first entry below ``folder`` that ``layout`` does not describe (its path
    relative to ``folder``), or None when every entry is one the layout names.  A
    symbolic link is never part of a layout."""
    for entry in sorted(Path(folder).iterdir()):
        name = at + entry.name
        kind = next((k for pat, k in layout.items() if fnmatch.fnmatchcase(entry.name, pat)), None)
        if kind is None or entry.is_symlink():
            return name
        if kind == FILE:
            if not entry.is_file():
                return name
        elif not entry.is_dir():
            return name
        elif kind != FOLDER and (inner := foreign_in(entry, kind, name + "/")) is not None:
            return inner
    return None


def foreign_entry(folder: Path) -> str | None:
    """The first entry of ``folder`` that is not a run's own (None: it is a run folder)."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return "no summary.json of a run"
    if not isinstance(summary, dict) or not all(k in summary for k in SUMMARY_KEYS):
        return "summary.json is not a run's"
    return foreign_in(folder, RUN_LAYOUT)


def report_entry(folder: Path, layout: Layout, report: str, experiment: str) -> str | None:
    """The first entry of ``folder`` that is not in the layout of ``reproduce
    experiment``, whose report (JSON, :func:`bullet_cbf.experiments.report.write_table`)
    is ``report`` when it exists (None: the folder is that experiment's)."""
    path = Path(folder) / report
    if path.exists():
        try:
            meta = json.loads(path.read_text()).get("meta", {})
        except (OSError, ValueError, AttributeError):
            meta = None
        if not isinstance(meta, dict) or meta.get("experiment") != experiment:
            return f"{report} is not a '{experiment}' report"
    return foreign_in(folder, layout)


def check_output_folder(
    out: Path, foreign: Callable[[Path], str | None], what: str, flag: str = "--out"
) -> None:
    """``out`` may receive a command's output: it is new, empty, or ``foreign(out)`` finds
    nothing in it that is not that command's own (``what`` names such a folder in the
    error); never the current folder (or one holding it), a symbolic link, a file or a
    place that cannot be written (:class:`FolderError` otherwise)."""
    out = Path(out)
    cwd = Path.cwd().resolve()
    if out.resolve() == cwd or out.resolve() in cwd.parents:
        raise FolderError(f"{flag} {out}: is the current folder or holds it; give a new folder")
    if out.is_symlink():
        raise FolderError(f"{flag} {out}: is a symbolic link; give the folder itself")
    check_writable(out, flag)
    if out.is_dir() and any(out.iterdir()):  # an empty folder holds nothing to lose
        other = foreign(out)
        if other is not None:
            raise FolderError(
                f"{flag} {out}: exists and is not {what} ({other}); "
                f"refusing to write into it: give a new folder"
            )


def check_run_folder(out: Path) -> None:
    """``out`` may receive a run: new, empty, or a previous run's folder (then replaced)."""
    check_output_folder(out, foreign_entry, "a bullet-cbf run folder")


@contextlib.contextmanager
def folder_lock(out: Path, flag: str = "--out") -> Iterator[Path]:
    """Hold ``out`` while a command writes it: the folder (created if missing, with its
    parents) is locked with ``flock`` on the folder itself, so no lock file is left, and
    a second writer of any bullet-cbf command is refused (:class:`FolderError`).  If the
    block fails, the folders this call created are removed again while they are empty."""
    out = Path(out)
    created = [p for p in (out, *out.parents) if not p.exists()]
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise FolderError(
            f"{flag} {out}: another bullet-cbf command is writing into it; wait for it "
            f"to finish or give another folder"
        ) from None
    try:
        yield out
    except BaseException:
        for path in created:  # innermost first
            try:
                path.rmdir()
            except OSError:
                break
        raise
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def writing(
    out: Path, foreign: Callable[[Path], str | None], what: str, flag: str = "--out"
) -> Iterator[Path]:
    """The guard of every command that writes a folder: :func:`check_output_folder`,
    then :func:`folder_lock` for the block."""
    check_output_folder(out, foreign, what, flag)
    with folder_lock(out, flag) as held:
        yield held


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
