"""``bullet-cbf reproduce safety`` end to end (:mod:`bullet_cbf.experiments.safety`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bullet_cbf import cli, scenario
from bullet_cbf.experiments import safety


def test_without_noise_zeroes_sensors_and_motion_and_keeps_the_rest() -> None:
    sc = scenario.without_noise(scenario.load("ramp_merge"))
    noise = sc.spec.noise
    assert all(noise[k] == 0.0 for k in scenario.NOISE_FREE)
    assert noise.get("filter", "ekf") == scenario.load("ramp_merge").spec.noise.get("filter", "ekf")
    assert sc.spec.vehicles == scenario.load("ramp_merge").spec.vehicles


def test_reproduce_safety_runs_every_scenario_and_ego_and_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One short trial per shipped scenario and ego in the brake form: a row each, none
    infeasible; the same command again resumes the folder and writes the same report."""
    out = tmp_path / "safety"
    argv = ["reproduce", "safety", "--barrier", "brake", "--trials", "1", "--duration", "0.5",
            "--workers", "2", "--no-progress", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    first = (out / "safety.json").read_text()
    rows = json.loads(first)["rows"]
    names = scenario.shipped_names()
    assert [(r["scenario"], r["method"]) for r in rows] == [
        (n, m) for n in names for m in safety.SAFETY_METHODS
    ]
    assert all(r["form"] == "brake" and r["infeasible_steps"] == 0 for r in rows)
    for n in names:
        text = json.loads((out / "brake" / n / "own" / "scenario.toml").read_text())
        assert text["defaults"]["barrier"] == "brake"
        assert text["noise"]["position_std"] == 0.0 and text["noise"]["motion_std"] == 0.0
    assert cli.main(argv) == 0
    again = json.loads((out / "safety.json").read_text())
    assert again["rows"] == rows
    assert "Safety, noise-free" in capsys.readouterr().out


def test_reproduce_safety_refuses_an_option_it_does_not_take(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli.main(["reproduce", "safety", "--space", "x", "--out", str(tmp_path / "o")])
    assert code == 2
    assert "--space: not an option of 'reproduce safety'" in capsys.readouterr().err
