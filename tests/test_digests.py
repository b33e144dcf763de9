"""Same scenario + seed ⇒ the same outputs, across refactors and across machines: three
short runs (the roundabout with its learner, the ramp merge, and the ramp merge with one
scripted event of every action kind) against what is stored in ``tests/data``.

Two guards, because the last printed digit of a run depends on the CPU, not only on the
code (measured; "Reproducibility" in ``docs/outputs.md`` says how): numpy dispatches its ``sin``,
``cos`` and ``exp`` to AVX-512 kernels that round differently from the AVX2/baseline
ones, and OpenBLAS picks its kernels per CPU.

- **Exact**, on a machine whose :func:`~bullet_cbf.sim.output.platform_fingerprint` is
  one of those stored in ``digests.json``: sha256 of every file's bytes.
- **Numeric**, everywhere: every file against the reference outputs stored in
  ``tests/data/reference/`` (written on the first platform of ``digests.json``): the
  same rows, columns and text fields, and every number within
  :data:`ABS_TOL` + :data:`REL_TOL`·|x|.  Across CPUs the runs differ in the 6th
  decimal (one unit of the last printed digit, measured); a change of behaviour moves
  them by far more.

``summary.json`` is compared without ``versions`` and ``platform``, the two fields that
describe the machine rather than the run.  A change meant to alter the outputs rewrites
digests and reference in its own commit: ``python tests/test_digests.py --write`` (a
machine whose fingerprint is new adds its digests with ``--add-platform``, after checking
that the numeric guard passes there).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bullet_cbf import scenario
from bullet_cbf.sim import Simulation, output

DATA = Path(__file__).resolve().parent / "data"
DIGESTS = DATA / "digests.json"
REFERENCE = DATA / "reference"

RUNS = {
    "roundabout": ("roundabout", 3, 4.0),
    "ramp_merge": ("ramp_merge", 5, 4.0),
    "ramp_merge_scripted": (str(DATA / "ramp_merge_scripted.toml"), 7, 4.0),
}
"""Run name → (scenario, seed, duration [s])."""
ABS_TOL = 1e-4
"""Absolute tolerance of the numeric guard: 100 units of the CSVs' 6th decimal."""
REL_TOL = 1e-6
"""Relative tolerance of the numeric guard (for the large numbers of summary.json)."""
MACHINE_FIELDS = ("versions", "platform")


def run_files(name: str) -> dict[str, str]:
    """File name → text of the outputs of one run of :data:`RUNS`."""
    source, seed, duration = RUNS[name]
    with Simulation(scenario.load(source), seed=seed, duration=duration) as sim:
        ticks = sim.run()
        summary = sim.summary()
        files = {"trajectory.csv": output.trajectory_csv(ticks)}
        if sim.online is not None:
            files["causality.csv"] = output.causality_csv(sim.online.records)
            files["learning.csv"] = output.learning_csv(sim.online.alpha_log)
    for key in MACHINE_FIELDS:
        summary.pop(key)
    files["summary.json"] = output.summary_json(summary)
    return dict(sorted(files.items()))


def digests(files: dict[str, str]) -> dict[str, str]:
    return {k: hashlib.sha256(v.encode()).hexdigest() for k, v in files.items()}


@pytest.fixture(scope="module")
def outputs() -> dict[str, dict[str, str]]:
    return {name: run_files(name) for name in sorted(RUNS)}


def stored_platforms() -> list[dict]:
    return json.loads(DIGESTS.read_text()).get("platforms", [])


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def close(a: object, b: object) -> bool:
    """a ≈ b: numbers within the tolerances, anything else equal."""
    if isinstance(a, str) and isinstance(b, str):
        x, y = _number(a), _number(b)
        if x is None or y is None:
            return a == b
        a, b = x, y
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(close(x, y) for x, y in zip(a, b, strict=True))
    numeric = (int, float)
    if isinstance(a, numeric) and isinstance(b, numeric) and not isinstance(a, bool):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= ABS_TOL + REL_TOL * abs(b)
    return a == b


def differences(name: str, got: str, want: str) -> list[str]:
    """Where ``got`` and the reference ``want`` of one file differ beyond tolerance."""
    if name.endswith(".json"):
        a, b = json.loads(got), json.loads(want)
        return [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in sorted(a.keys() | b.keys())
                if not close(a.get(k), b.get(k))]  # fmt: skip
    ra, rb = list(csv.reader(io.StringIO(got))), list(csv.reader(io.StringIO(want)))
    if len(ra) != len(rb) or ra[:1] != rb[:1]:
        return [f"{len(ra)} rows, header {ra[:1]} vs {len(rb)} rows, header {rb[:1]}"]
    out = []
    for line, (x, y) in enumerate(zip(ra, rb, strict=True), start=1):
        for col, u, v in zip(ra[0], x, y, strict=True):
            if not close(u, v):
                out.append(f"line {line} {col}: {u} vs {v}")
    return out


@pytest.mark.parametrize("name", sorted(RUNS))
def test_outputs_equal_the_reference_within_tolerance(name: str, outputs) -> None:
    files = outputs[name]
    assert sorted(files) == sorted(p.name for p in (REFERENCE / name).iterdir())
    for fname, text in files.items():
        bad = differences(fname, text, (REFERENCE / name / fname).read_text())
        assert not bad, f"{name}/{fname}: {len(bad)} values differ, first {bad[:3]}"


@pytest.mark.parametrize("name", sorted(RUNS))
def test_outputs_match_the_digests_of_this_platform(name: str, outputs) -> None:
    here = output.platform_fingerprint()
    known = [p for p in stored_platforms() if p["fingerprint"] == here]
    if not known:
        pytest.skip(f"no digests stored for this platform ({here}); numeric guard only")
    assert digests(outputs[name]) == known[0]["runs"][name], (
        f"{name}: the outputs changed on a platform whose digests are stored ({here})"
    )


def test_the_numeric_guard_sees_a_change_of_behaviour(outputs) -> None:
    """The tolerance is not so wide that a real change passes: one car 1 cm off."""
    text = outputs["ramp_merge"]["trajectory.csv"]
    rows = list(csv.reader(io.StringIO(text)))
    col = rows[0].index("x")
    rows[5][col] = f"{float(rows[5][col]) + 0.01:.6f}"
    moved = io.StringIO()
    csv.writer(moved, lineterminator="\n").writerows(rows)
    assert differences("trajectory.csv", moved.getvalue(), text)
    assert not differences("trajectory.csv", text, text)


OTHER_CPU = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
    "OPENBLAS_CORETYPE": "Prescott",
}
"""Switches that make this machine compute as a baseline x86-64 CPU would: numpy's
ufuncs without their AVX2/AVX-512 kernels, OpenBLAS with its oldest kernel set."""


def test_a_run_on_other_cpu_kernels_passes_the_numeric_guard(tmp_path: Path) -> None:
    """The guard another machine meets, met here: the roundabout run in a process whose
    numpy and OpenBLAS use other kernels (on an AVX-512 machine its bytes change)."""
    script = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); import test_digests as t; "
        "print(json.dumps(t.run_files('roundabout')))"
    )
    env = os.environ | OTHER_CPU
    done = subprocess.run(
        [sys.executable, "-c", script, str(Path(__file__).parent)],
        env=env, capture_output=True, text=True, check=True, timeout=600,
    )  # fmt: skip
    files = json.loads(done.stdout)
    for fname, text in files.items():
        bad = differences(fname, text, (REFERENCE / "roundabout" / fname).read_text())
        assert not bad, f"roundabout/{fname} on other CPU kernels: first {bad[:3]}"


def write(add_platform: bool) -> None:
    """Store this machine's digests (and, unless adding a platform, the reference)."""
    runs = {name: run_files(name) for name in sorted(RUNS)}
    entry = {
        "fingerprint": output.platform_fingerprint(),
        "runs": {name: digests(files) for name, files in runs.items()},
    }
    platforms = [p for p in stored_platforms() if p["fingerprint"] != entry["fingerprint"]]
    if add_platform:
        platforms.append(entry)
    else:
        platforms = [entry]  # new outputs: the digests of other machines are stale
        for name, files in runs.items():
            (REFERENCE / name).mkdir(parents=True, exist_ok=True)
            for fname, text in files.items():
                (REFERENCE / name / fname).write_text(text)
    DIGESTS.write_text(json.dumps({"platforms": platforms}, indent=2) + "\n")
    print(f"wrote {DIGESTS}" + ("" if add_platform else f" and {REFERENCE}"))


if __name__ == "__main__" and sys.argv[1:] in (["--write"], ["--add-platform"]):
    write(sys.argv[1:] == ["--add-platform"])
