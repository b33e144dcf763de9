"""Same scenario + seed ⇒ the same bytes, across refactors: stored sha256 digests of the
outputs of three short runs (the roundabout with its learner, the ramp merge, and the
ramp merge with one scripted event of every action kind).

``summary.json`` is digested without ``versions`` (the one field that depends on the
machine rather than on the run); the library versions the digests were recorded with
are stored beside them and named when a digest differs.  A change that is meant to
alter the outputs (say, how random draws are seeded) rewrites the digests in its own
commit: ``python tests/test_digests.py --write``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

from bullet_cbf import scenario
from bullet_cbf.sim import Simulation, output

DATA = Path(__file__).resolve().parent / "data"
DIGESTS = DATA / "digests.json"

RUNS = {
    "roundabout": ("roundabout", 3, 4.0),
    "ramp_merge": ("ramp_merge", 5, 4.0),
    "ramp_merge_scripted": (str(DATA / "ramp_merge_scripted.toml"), 7, 4.0),
}
"""Run name → (scenario, seed, duration [s])."""


def run_files(name: str) -> tuple[dict[str, str], dict[str, str]]:
    """(file name → sha256 of its bytes, versions) of one run of :data:`RUNS`."""
    source, seed, duration = RUNS[name]
    with Simulation(scenario.load(source), seed=seed, duration=duration) as sim:
        ticks = sim.run()
        summary = sim.summary()
        files = {"trajectory.csv": output.trajectory_csv(ticks)}
        if sim.online is not None:
            files["causality.csv"] = output.causality_csv(sim.online.records)
            files["learning.csv"] = output.learning_csv(sim.online.alpha_log)
    versions = summary.pop("versions")
    files["summary.json"] = output.summary_json(summary)
    digests = {k: hashlib.sha256(v.encode()).hexdigest() for k, v in sorted(files.items())}
    return digests, versions


@pytest.mark.parametrize("name", sorted(RUNS))
def test_outputs_match_the_stored_digests(name: str) -> None:
    stored = json.loads(DIGESTS.read_text())
    digests, versions = run_files(name)
    assert digests == stored["runs"][name], (
        f"{name}: the outputs changed (digests recorded with {stored['versions']}, "
        f"this run has {versions})"
    )


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    runs, versions = {}, None
    for run in sorted(RUNS):
        runs[run], versions = run_files(run)
    DIGESTS.write_text(json.dumps({"versions": versions, "runs": runs}, indent=2) + "\n")
    print(f"wrote {DIGESTS}")
