"""Reading a results folder's files for the figures, checked: a file that is missing,
empty, truncated or not what its name says is a :class:`PlotError` naming the file and
the line or field (``plot`` exits 2 with that one line), never a traceback.

Only regular files are read (a FIFO or a device in a folder someone sent is refused,
not waited on), up to :data:`MAX_BYTES` each.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

MAX_BYTES = 2**31
"""The largest file a figure reads [bytes] (an hour of the roundabout's trajectory.csv
is ~90 MB)."""


class PlotError(ValueError):
    """The folder has nothing to plot, or a damaged file (a user error: exit 2)."""


def read_text(path: Path) -> str:
    """The text of ``path``, a regular UTF-8 file; PlotError naming it otherwise."""
    from bullet_cbf.scenario.load import read_regular

    try:
        return read_regular(path, MAX_BYTES).decode("utf-8")
    except FileNotFoundError:
        raise PlotError(f"{path}: no such file") from None
    except OSError as exc:
        raise PlotError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise PlotError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except ValueError as exc:
        raise PlotError(f"{path}: {exc}") from None


def read_json(path: Path, kind: type = dict) -> Any:
    """The JSON document in ``path``, which must be a ``kind`` (an object by default)."""
    text = read_text(path)
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise PlotError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, kind):
        want = "an object" if kind is dict else kind.__name__
        raise PlotError(f"{path}: expected {want}, got {type(data).__name__}")
    return data


def read_table(
    path: Path, required: tuple[str, ...], numbers: tuple[str, ...] = (), filled: str = "t"
) -> list[dict[str, str]]:
    """The rows of the CSV file ``path`` as dicts: its header must hold ``required``,
    every row as many fields as the header, ``numbers`` must be numbers (or empty) and
    the column ``filled`` (the time) is never empty."""
    text = read_text(path)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        if not header:
            raise PlotError(f"{path}: empty (no header line)")
        missing = [c for c in required if c not in header]
        if missing:
            raise PlotError(f"{path}: no column {', '.join(map(repr, missing))} in its header")
        rows = []
        for fields in reader:
            line = reader.line_num
            if len(fields) != len(header):
                raise PlotError(
                    f"{path}: line {line}: {len(fields)} fields, the header has {len(header)}"
                )
            row = dict(zip(header, fields, strict=True))
            for c in numbers:
                empty = row[c] in ("", "None") and c != filled
                if not empty and not _is_number(row[c]):
                    raise PlotError(f"{path}: line {line}, column {c}: {row[c]!r} is not a number")
            rows.append(row)
    except csv.Error as exc:
        raise PlotError(f"{path}: line {reader.line_num}: not CSV ({exc})") from None
    if not rows:
        raise PlotError(f"{path}: no rows below its header")
    return rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


TRAJECTORY_NUMBERS = ("t", "x", "y", "speed", "cmd_speed", "nominal_speed")
"""The columns of ``trajectory.csv`` the figures draw (numbers)."""


def read_trajectory(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    """``trajectory.csv`` as {vehicle: {column: array}} (empty cells are NaN; text
    columns such as ``active`` stay text)."""
    rows = read_table(
        folder / "trajectory.csv", ("vehicle", *TRAJECTORY_NUMBERS), TRAJECTORY_NUMBERS
    )
    per: dict[str, dict[str, list]] = {}
    for row in rows:
        cols = per.setdefault(row["vehicle"], {})
        for k, v in row.items():
            if k != "vehicle":
                cols.setdefault(k, []).append(v)
    out = {}
    for vid, cols in per.items():
        arrays = {}
        for k, vs in cols.items():
            try:
                arrays[k] = np.array([float(v) if v != "" else math.nan for v in vs])
            except ValueError:
                arrays[k] = np.array(vs, dtype=object)  # text columns (``active``)
        out[vid] = arrays
    return out
