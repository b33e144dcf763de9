"""Reading a ``bullet-cbf run`` folder from its files alone (nothing here loads or
validates a scenario, which would import its controllers): its trajectories
(:func:`read_trajectory`), and where its scenario is, the one search behind the plots'
safety radius (read as TOML data) and the video's re-run (loaded, checked against
``scenario_sha256``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np


def run_scenario_files(folder: Path, summary: dict[str, Any]) -> list[tuple[Path, Path | None]]:
    """The files that may hold a run folder's scenario, in the order to try them, each
    with the folder its relative controller paths resolve in (None: the file's own).

    The folder's ``scenario.toml`` copy (resolving where the original file was,
    ``summary["scenario_path"]``), the original file, a copy in the parent folder, and
    the shipped scenario named ``summary["scenario"]``; only files that exist.
    """
    from bullet_cbf.paths import SCENARIOS_DIR

    folder = Path(folder)
    original = summary.get("scenario_path")
    original = Path(original) if isinstance(original, str) else None
    found: list[tuple[Path, Path | None]] = [
        (folder / "scenario.toml", None if original is None else original.parent)
    ]
    if original is not None:
        found.append((original, None))
    found.append((folder.parent / "scenario.toml", None))
    name = summary.get("scenario")
    if isinstance(name, str) and name.isidentifier():
        found.append((SCENARIOS_DIR / f"{name}.toml", None))
    return [(path, base) for path, base in found if path.is_file()]


def read_trajectory(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    """``trajectory.csv`` as {vehicle: {column: array}} (empty cells are NaN)."""
    path = folder / "trajectory.csv"
    per: dict[str, dict[str, list]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            cols = per.setdefault(row["vehicle"], {})
            for k, v in row.items():
                if k == "vehicle":
                    continue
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
