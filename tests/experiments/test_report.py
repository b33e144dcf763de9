"""The report writer (:mod:`bullet_cbf.experiments.report`): tables beside the paper's values."""

from __future__ import annotations

import json
from pathlib import Path


def test_report_writer_puts_the_paper_beside_ours(tmp_path: Path) -> None:
    from bullet_cbf.experiments.report import Column, Stat, write_table

    rows = [
        {"method": "ours", "mse": Stat.of([1.0, 2.0, 3.0]), "mse_paper": (0.33, 3.13)},
        {"method": "nbf", "mse": Stat.of([]), "mse_paper": None},
    ]
    cols = [Column("method", "method"), Column("mse", "MSE [-]", 2, paper="mse_paper")]
    paths = write_table(tmp_path, "t", "A table", cols, rows, ["a note"], {"trials": 3})
    md = paths["md"].read_text()
    assert "| method | MSE [-] | MSE (paper) |" in md
    assert "| ours | 2.00 ± 1.00 | 0.33 ± 3.13 |" in md and "| nbf | – | – |" in md
    assert "- a note" in md
    csv_lines = paths["csv"].read_text().splitlines()
    # no column that is empty in every row (nbf's paper value is None: no "mse_paper")
    assert csv_lines[0] == "method,mse_mean,mse_std,mse_n,mse_paper_mean,mse_paper_std"
    assert csv_lines[1].startswith("ours,2.0,1.0,3,0.33,3.13")
    doc = json.loads(paths["json"].read_text())
    assert doc["rows"][0]["mse"] == {"mean": 2.0, "std": 1.0, "n": 3}
    assert doc["meta"] == {"trials": 3}


def test_report_markdown_escapes_pipes_in_headers_and_cells(tmp_path: Path) -> None:
    from bullet_cbf.experiments.report import Column, write_table

    rows = [{"a": "x|y", "b": 1.0}]
    cols = [Column("a", "|u − ū| [m/s]"), Column("b", "b")]
    md = write_table(tmp_path, "t", "T", cols, rows)["md"].read_text().splitlines()
    header, rule, row = md[2], md[3], md[4]

    # every line of the table has as many unescaped separators as the rule
    def cells(line: str) -> int:
        return line.replace("\\|", "").count("|")

    assert cells(header) == cells(rule) == cells(row) == 3
