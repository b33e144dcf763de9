"""``bullet-cbf reproduce falsification``: one search per sampler and seed, the table of
the samplers, and its own options (exit 2 where they do not apply)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_helpers import one_error, run_cli

SPACE = """scenario = "ramp_merge_paper"
[overrides]
"defaults.barrier" = "paper"
"noise.motion_std" = 0.0
"duration" = 2.0
[[param]]
path = "vehicles.s1.speed"
low = 18.0
high = 22.0
[[param]]
path = "vehicles.ego.speed"
low = 18.0
high = 22.0
"""


def test_reproduce_falsification_compares_the_samplers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "space.toml").write_text(SPACE)
    out = tmp_path / "grid"
    rc, printed, _ = run_cli(
        capsys, "reproduce", "falsification", "--space", tmp_path / "space.toml", "--trials", 2,
        "--searches", 1, "--workers", 1, "--no-progress", "--out", out,
    )  # fmt: skip
    assert rc == 0 and "| tpe | 1 |" in printed and "| cmaes | 1 |" in printed
    doc = json.loads((out / "falsification.json").read_text())
    assert [s["sampler"] for s in doc["samplers"]] == ["random", "tpe", "cmaes"]
    assert all(s["evaluations"] == 2 for s in doc["searches"])
    for sampler in ("random", "tpe", "cmaes"):
        assert (out / sampler / "seed0" / "evaluations.csv").read_text().count("\n") == 3
    assert (out / "figures" / "convergence_by_sampler.png").is_file()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["efficiency", "--space", "x"], "--space: not an option of 'reproduce efficiency'"),
        (["falsification", "--barrier", "paper"], "--barrier: not an option"),
        (["falsification", "--searches", "0"], "--searches: must be a whole number >= 1"),
        (["falsification", "--duration", "2"], "--duration: not an option"),
        (["falsification", "--space", "nope"], "nope: no such space file or shipped space"),
    ],
)
def test_reproduce_falsification_options_are_its_own(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, _, err = run_cli(capsys, "reproduce", *argv, "--out", tmp_path / "out")
    assert rc == 2 and message in one_error(err)
    assert not (tmp_path / "out").exists()
