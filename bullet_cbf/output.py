"""Writing a run's outputs: ``trajectory.csv``, ``summary.json`` (byte-stable), versions."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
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


def _round(obj: Any) -> Any:
    if isinstance(obj, float):
        return round(obj, 6) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_round(v) for v in obj]
    return obj


def summary_json(summary: dict) -> str:
    return json.dumps(_round(summary), indent=2, sort_keys=True) + "\n"


def versions() -> dict[str, str]:
    import casadi
    import filterpy
    import numpy
    import pybullet

    import bullet_cbf

    return {
        "bullet_cbf": bullet_cbf.__version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "casadi": casadi.__version__,
        "filterpy": filterpy.__version__,
        "pybullet": str(pybullet.getAPIVersion()),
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
