"""Helpers of the command-line tests, shared by every folder: the runnable ramp merge,
the CLI run in-process, and readers of a run's files.

A note on the ramp scenario: the shipped ``scenarios/ramp_merge.toml`` is rejected by its
own overlap check today (see ``tests/cli/test_scenario_cli.py``'s
``test_shipped_scenario_loads_by_name``), so the tests that need a runnable ramp merge use
:func:`ramp_text`, the shipped text with one change: s1 starts 52–60 m (instead of
38–46 m) before the merge point.  The bad scenario files of the tests are built from that
valid text by changing one thing each (:func:`edit`).
"""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import pytest

from bullet_cbf import cli
from bullet_cbf.paths import SCENARIOS_DIR

SHIPPED_RAMP = SCENARIOS_DIR / "ramp_merge.toml"
S1_START = "start = { distance_to_merge = [52.0, 60.0] }"
"""s1's start in :func:`ramp_text` (the shipped 38–46 m is rejected as overlapping)."""
RUN_FILES = [
    "causality.csv", "learning.csv", "scenario.toml", "snapshot.png", "summary.json",
    "trajectory.csv",
]  # fmt: skip
"""What ``run`` writes for a scenario with a ``[learning]`` target (both shipped ones)."""


def ramp_text() -> str:
    """The shipped ramp_merge.toml with s1 moved to 52–60 m before the merge (valid)."""
    text = SHIPPED_RAMP.read_text()
    head, sep, last = text.rpartition("[[vehicles]]")
    assert sep and 'id = "s1"' in last, "ramp_merge.toml: the last vehicle should be s1"
    last, n = re.subn(r"start = \{[^}]*\}", S1_START, last, count=1)
    assert n == 1, "ramp_merge.toml: s1 has no inline start table"
    return head + sep + last


def edit(text: str, old: str, new: str) -> str:
    """Replace the first ``old`` (which must be there) by ``new``."""
    assert old in text, f"{old!r} not in the scenario text"
    return text.replace(old, new, 1)


def write_ramp(folder: Path, text: str | None = None, name: str = "ramp_merge.toml") -> Path:
    """``folder/name`` holding ``text`` (default: :func:`ramp_text`)."""
    path = folder / name
    path.write_text(ramp_text() if text is None else text)
    return path


def run_cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``bullet-cbf ARGV``, run in-process."""
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_error(err: str) -> str:
    """The single error line on stderr (without the 'bullet-cbf: error: ' prefix)."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected exactly one message, got:\n{err}"
    assert lines[0].startswith("bullet-cbf: error: "), lines[0]
    return lines[0].removeprefix("bullet-cbf: error: ")


def assert_nothing_written(out: Path, keep: set[str]) -> None:
    """``out`` was not created and its parent holds only the ``keep`` files."""
    assert not out.exists()
    left = {p.name for p in out.parent.iterdir()}
    assert left == keep, f"stray files: {sorted(left - keep)}"


def read_csv(folder: Path) -> list[dict[str, str]]:
    """The rows of a run folder's trajectory.csv."""
    return list(csv.DictReader(io.StringIO((folder / "trajectory.csv").read_text())))


def read_summary(folder: Path) -> dict:
    """A run folder's summary.json."""
    return json.loads((folder / "summary.json").read_text())


def rows_of(rows: list[dict[str, str]], vehicle: str) -> list[dict[str, str]]:
    """The rows of one vehicle."""
    return [r for r in rows if r["vehicle"] == vehicle]
