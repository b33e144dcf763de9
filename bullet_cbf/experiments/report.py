"""A report of our numbers with the paper's beside them: one table written as Markdown,
CSV and JSON (:func:`write_table`; :class:`Column`, :class:`Stat`), shared by every
paper experiment; and the guard of a ``reproduce`` folder (:func:`report_folder`)."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf.batch.store import BatchError
from bullet_cbf.sim import output
from bullet_cbf.sim.output import write_atomic


@contextlib.contextmanager
def report_folder(out: Path, experiment: str, layout: output.Layout, report: str) -> Iterator[Path]:
    """The guard of ``reproduce experiment``'s folder ``out``, the one every writing
    command uses (:func:`bullet_cbf.sim.output.writing`): ``out`` is new, empty or this
    experiment's own earlier output (nothing but ``layout``, and its JSON report
    ``report``, when there, is this experiment's), and is held locked for the block.
    A refusal is the :class:`~bullet_cbf.batch.BatchError` of a user error."""
    try:
        with output.writing(
            out,
            lambda f: output.report_entry(f, layout, report, experiment),
            f"a 'reproduce {experiment}' folder",
        ) as held:
            yield held
    except output.FolderError as exc:
        raise BatchError(str(exc)) from None


@dataclass(frozen=True)
class Stat:
    """A mean ± std over ``n`` values (shown as ``mean ± std``)."""

    mean: float | None
    std: float | None
    n: int = 0

    @classmethod
    def of(cls, values: list[float]) -> Stat:
        """Mean and sample standard deviation (ddof = 1) of the finite values."""
        v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
        if v.size == 0:
            return cls(None, None, 0)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size))


@dataclass(frozen=True)
class Column:
    """One column of a report: ``row[key]``, and ``row[paper]`` beside it when given."""

    key: str
    header: str
    """With the unit, e.g. ``completion time [s]``."""
    digits: int = 2
    """Decimals; negative: that many significant digits."""
    paper: str | None = None
    """Row key of the paper's value for this column (shown in the next column)."""


def _fmt(value: Any, digits: int) -> str:
    if value is None:
        return "–"
    if isinstance(value, Stat):
        if value.mean is None:
            return "–"
        return f"{value.mean:.{digits}f} ± {value.std:.{digits}f}"
    if isinstance(value, tuple) and len(value) == 2:
        return f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        # digits < 0: that many significant digits (p-values: 0.14, 0.00083, 6.9e-05)
        return f"{value:.{-digits}g}" if digits < 0 else f"{value:.{digits}f}"
    return str(value)


def _plain(value: Any, digits: int = 6) -> Any:
    """A JSON-able value: Stat/tuple → {mean, std[, n]}, floats rounded."""
    if isinstance(value, Stat):
        return {"mean": _plain(value.mean), "std": _plain(value.std), "n": value.n}
    if isinstance(value, tuple) and len(value) == 2:
        return {"mean": value[0], "std": value[1]}
    if isinstance(value, float):
        if not math.isfinite(value):
            return None
        # tiny values (p-values) keep 3 significant digits instead of rounding to 0
        return round(value, digits) if abs(value) >= 1e-3 or value == 0 else float(f"{value:.3g}")
    if isinstance(value, dict):
        return {k: _plain(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v, digits) for v in value]
    return value


def write_table(
    out: Path,
    stem: str,
    title: str,
    columns: list[Column],
    rows: list[dict[str, Any]],
    notes: list[str] = (),
    meta: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write ``stem.md``, ``stem.csv`` and ``stem.json`` into ``out``; return their paths.

    Markdown shows each column with its paper column beside it ("paper"); the CSV has
    one column per value (a :class:`Stat` becomes ``key_mean``, ``key_std``, ``key_n``);
    the JSON holds the rows, the column headers, the notes and ``meta``.
    """
    out.mkdir(parents=True, exist_ok=True)
    heads, cells = [], []
    for c in columns:
        heads.append(c.header)
        if c.paper:
            heads.append(f"{c.header.split(' [')[0]} (paper)")
    for r in rows:
        line = []
        for c in columns:
            line.append(_fmt(r.get(c.key), c.digits))
            if c.paper:
                line.append(_fmt(r.get(c.paper), c.digits))
        cells.append(line)

    def cell(text: str) -> str:  # a '|' inside a cell would split it
        return str(text).replace("|", "\\|")

    md = [f"# {title}", "", "| " + " | ".join(map(cell, heads)) + " |", "|" + "---|" * len(heads)]
    md += ["| " + " | ".join(map(cell, line)) + " |" for line in cells]
    if notes:
        md += ["", *[f"- {n}" for n in notes]]
    paths = {"md": out / f"{stem}.md", "csv": out / f"{stem}.csv", "json": out / f"{stem}.json"}
    write_atomic(paths["md"], "\n".join(md) + "\n")

    keys = [k for c in columns for k in (c.key, c.paper) if k]
    flat_rows = []
    for r in rows:
        flat: dict[str, Any] = {}
        for k in keys:
            v = r.get(k)
            if isinstance(v, Stat | tuple):
                p = _plain(v)
                for part, x in p.items():
                    flat[f"{k}_{part}"] = x
            else:
                flat[k] = _plain(v)
        flat_rows.append(flat)
    # columns with a value in some row (a column empty in every row says nothing)
    fields = [
        k
        for k in dict.fromkeys(k for f in flat_rows for k in f)
        if any(f.get(k) is not None for f in flat_rows)
    ]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fields, lineterminator="\n")
    w.writeheader()
    for f in flat_rows:
        w.writerow({k: "" if f.get(k) is None else f.get(k) for k in fields})
    write_atomic(paths["csv"], buf.getvalue())
    doc = {
        "title": title,
        "columns": [{"key": c.key, "header": c.header, "paper": c.paper} for c in columns],
        "rows": [_plain(r) for r in rows],
        "notes": list(notes),
        "meta": _plain(meta or {}),
    }
    write_atomic(paths["json"], json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return paths
