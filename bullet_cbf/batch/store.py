"""The batch folder on disk: ``results.jsonl`` (append-only rows), ``manifest.json``.

* :class:`ResultsStore` — one JSON line per trial index, written with
  :func:`encode_row` (sorted keys, no spaces: byte-stable), flushed and fsynced
  per row.  On opening, a last line cut short by a kill (no newline) is dropped so
  its trial runs again; any other unreadable line, or a second row for one index,
  is an error (the file is never guessed at or silently repaired).
* The manifest's provenance: :func:`git_commit`, :func:`code_sha256`, and
  :func:`check_identity` — the refusal to mix two different batches in one folder.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from collections.abc import Iterable
from pathlib import Path
from typing import Any

RESULTS = "results.jsonl"
MANIFEST = "manifest.json"
SCENARIO_COPY = "scenario.toml"
FORMAT = 1
"""Version of the batch folder layout and row schema."""


class BatchError(ValueError):
    """A user error in a batch request (bad option, mismatching folder): exit 2."""


def rounded(x: float | None, digits: int) -> float | None:
    """A number of a row: rounded to ``digits`` places, -0.0 as 0.0, None if not finite."""
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits) + 0.0


def encode_row(row: dict[str, Any]) -> str:
    """The one JSON line of a row (sorted keys, no spaces): byte-stable."""
    return json.dumps(row, sort_keys=True, separators=(",", ":"), allow_nan=False)


# -- the results store ----------------------------------------------------------------------
class ResultsStore:
    """``results.jsonl``: append-only, one row per trial index, fsynced per row."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: dict[int, dict[str, Any]] = {}
        self.lines: dict[int, str] = {}
        self._load()
        self._fh = open(path, "a")

    def _load(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        self.rows, self.lines, good = parse_rows(data, self.path)
        if good < len(data):  # a row cut short by a kill: drop it, the trial runs again
            with open(self.path, "r+b") as fh:
                fh.truncate(good)
                fh.flush()
                os.fsync(fh.fileno())

    def append(self, row: dict[str, Any]) -> None:
        index = int(row["index"])
        if index in self.rows:
            raise RuntimeError(f"trial {index} already has a row")  # a bug, not user error
        line = encode_row(row)
        self._fh.write(line + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.rows[index] = row
        self.lines[index] = line

    def drop(self, indices: Iterable[int]) -> None:
        """Remove rows (``retry_failed``): the one rewrite, atomic."""
        from bullet_cbf.sim.output import write_atomic

        for i in list(indices):
            self.rows.pop(i, None)
            self.lines.pop(i, None)
        self._fh.close()
        write_atomic(self.path, "".join(line + "\n" for line in self.lines.values()))
        self._fh = open(self.path, "a")

    def close(self) -> None:
        self._fh.close()


def parse_rows(data: bytes, path: Path) -> tuple[dict[int, dict[str, Any]], dict[int, str], int]:
    """The rows of ``results.jsonl`` bytes by trial index, their lines, and how many bytes
    they fill; a last line without its newline (cut short by a kill) is left out.  Any
    other line that is not a row (a JSON object with an integer ``index``), or a second
    row for one index, is a :class:`BatchError` naming the file and the line."""
    rows: dict[int, dict[str, Any]] = {}
    lines: dict[int, str] = {}
    good = 0
    for n, raw in enumerate(data.split(b"\n")[:-1] if data else [], start=1):
        try:
            row = json.loads(raw)
            index = row["index"]
            if isinstance(index, bool) or not isinstance(index, int):
                raise TypeError(index)
        except (ValueError, KeyError, TypeError, RecursionError):
            raise BatchError(
                f"{path}: line {n} is not a result row; refusing to guess "
                f"(move the file away to start over)"
            ) from None
        if index in rows:
            raise BatchError(f"{path}: line {n}: a second row for trial {index}")
        rows[index] = row
        lines[index] = raw.decode()
        good += len(raw) + 1
    return rows, lines, good


def read_rows(folder: Path) -> list[dict[str, Any]]:
    """Every complete row of a batch folder, sorted by trial index (read only; a damaged
    line is a :class:`BatchError`, as when the batch resumes)."""
    path = Path(folder) / RESULTS
    rows, _, _ = parse_rows(path.read_bytes(), path)
    return [rows[i] for i in sorted(rows)]


def rows_csv(rows: list[dict[str, Any]]) -> str:
    """Rows as CSV sorted by index (tracebacks left out: they are in the JSONL)."""
    import csv
    import io

    first = ["index", "trial_seed", "status"]
    keys = sorted({k for r in rows for k in r} - set(first) - {"traceback"})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(first + keys)
    for r in sorted(rows, key=lambda r: r["index"]):
        w.writerow(["" if r.get(k) is None else r.get(k) for k in first + keys])
    return buf.getvalue()


# -- manifest -------------------------------------------------------------------------------
def git_commit() -> dict[str, Any]:
    """Which code this is, as far as git can say: ``{"commit", "dirty"}`` of the package's
    checkout; for an installed copy (``pip install .``, not a checkout) ``commit`` is
    None and ``checkout`` False, with where pip installed it from (``installed_from``, and
    the commit when that was a git URL: PEP 610's ``direct_url.json``).  The sources
    themselves are identified by ``code_sha256`` either way."""
    root = Path(__file__).resolve().parent.parent  # the package folder
    try:
        top, commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--show-toplevel", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.split()
        if Path(top).resolve() != root.parent:  # e.g. site-packages of a venv in a clone
            return _installed_from()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError, ValueError):
        return _installed_from()
    return {"commit": commit, "dirty": bool(dirty), "checkout": True}


def _installed_from() -> dict[str, Any]:
    """The ``git`` record of a package that is not a git checkout (see :func:`git_commit`)."""
    from importlib.metadata import PackageNotFoundError, distribution

    out: dict[str, Any] = {"commit": None, "dirty": None, "checkout": False}
    try:
        text = distribution("bullet-cbf").read_text("direct_url.json")
        url = json.loads(text) if text else None
    except (PackageNotFoundError, ValueError, OSError):
        url = None
    if isinstance(url, dict):
        out["installed_from"] = url.get("url")
        vcs = url.get("vcs_info")
        if isinstance(vcs, dict):
            out["commit"] = vcs.get("commit_id")
    out["note"] = (
        "not a git checkout (an installed copy): the commit is unknown unless pip installed "
        "it from a git URL; code_sha256 identifies the sources"
    )
    return out


def code_sha256(package: Path | None = None, controllers: Path | None = None) -> str:
    """sha256 over the Python sources of the package, every subpackage included (the
    built-in controllers, :mod:`bullet_cbf.controllers`, too), and of the shipped example
    controllers (``controllers/``, which a scenario may name by path) (default: this
    installation's); each file is hashed with its path relative to its root."""
    import hashlib

    from bullet_cbf.paths import CONTROLLERS_DIR

    package = Path(__file__).resolve().parent.parent if package is None else package
    controllers = CONTROLLERS_DIR if controllers is None else controllers
    h = hashlib.sha256()
    for root in (package, controllers):
        for path in sorted(root.rglob("*.py")):
            name = path.relative_to(root).as_posix()
            h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def check_identity(out: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    """Refuse (BatchError) when ``old`` (a manifest) is not the batch ``new`` describes."""
    o = old.get("identity", {})
    if o.get("scenario_sha256") != new["scenario_sha256"]:
        raise BatchError(
            f"{out}: holds a batch of scenario '{o.get('scenario')}' "
            f"(sha256 {str(o.get('scenario_sha256'))[:12]}), not of '{new['scenario']}' "
            f"(sha256 {new['scenario_sha256'][:12]}); refusing to mix results: use another --out"
        )
    flags = (
        ("seed", "--seed"),
        ("controllers", "--controller"),
        ("duration", "--duration"),
        ("controller_timeout", "--controller-timeout"),
    )
    for key, flag in flags:
        if o.get(key) != new[key]:
            raise BatchError(
                f"{out}: holds a batch with {flag} {o.get(key)!r}, this one has {new[key]!r}; "
                f"refusing to mix results: use another --out"
            )
