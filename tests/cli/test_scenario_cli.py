"""Scenario files and the ``bullet-cbf run`` command: user errors, outputs, swap-ins.

Every bad input must give exit status 2 and exactly one message naming the file and
the field, and must leave nothing behind; a good run writes trajectory.csv,
summary.json and snapshot.png, byte-identical for the same scenario and seed.

The CLI runs in-process through :func:`bullet_cbf.cli.main` (fast); one test runs
``python -m bullet_cbf.cli`` in a subprocess for the real exit status.  The bad
scenario files are built from :func:`cli_helpers.ramp_text` (a runnable ramp merge: see
``tests/cli_helpers.py``) by changing one thing each.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import (
    RUN_FILES,
    S1_START,
    assert_nothing_written,
    edit,
    one_error,
    ramp_text,
    read_csv,
    read_summary,
    rows_of,
    run_cli,
    write_ramp,
)
from PIL import Image

import bullet_cbf
from bullet_cbf import cli, scenario
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.scenario import ScenarioError
from bullet_cbf.sim import Simulation, output

REQUIRED_COLUMNS = [
    "t", "vehicle", "x", "y", "z", "yaw", "speed", "cmd_speed", "steer",
    "est_x", "est_y", "est_vx", "est_vy",
]  # fmt: skip
SUMMARY_KEYS = [
    "seed", "scenario_sha256", "versions", "collisions", "min_distance",
    "completion_time", "infeasible_steps", "emergency_brakes",
]  # fmt: skip
CONTROL_RATE = 20.0
"""control_rate of both shipped scenarios [Hz]."""


@pytest.fixture
def ramp_file(tmp_path: Path) -> Path:
    return write_ramp(tmp_path)


@pytest.fixture(scope="module")
def ramp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One good run: ramp merge, seed 3, 2 s (shared by the output-content tests)."""
    folder = tmp_path_factory.mktemp("ramp_run")
    path = write_ramp(folder)
    out = folder / "out"
    rc = cli.main(["run", str(path), "--seed", "3", "--duration", "2", "--out", str(out)])
    assert rc == 0
    return out


def test_ramp_text_is_a_valid_scenario() -> None:
    """The base of every bad file below is itself valid (so each test changes one thing)."""
    sc = scenario.loads(ramp_text(), "ramp_merge.toml")
    assert sc.vehicle_ids == ["ego", "s1"]


# -- 1. bad scenario files -------------------------------------------------------------
THIRD_CAR_ON_EGO = """
[[vehicles]]
id = "s2"
route = "ramp"
start = { distance_to_merge = [58.0, 66.0] }
speed = 20.0
"""

BAD_FILES = {
    # case: (old, new, field path in the message, further fragments)
    "unknown_top_level_key": ("seed = 0\n", "seed = 0\nbogus = 1\n", "bogus", ["unknown key"]),
    "unknown_vehicle_key": (
        "task = true\n",
        'task = true\ncolour = "red"\n',
        "vehicles[0].colour",
        ["unknown key"],
    ),
    "wrong_type": ("duration = 12.0", 'duration = "long"', "duration", ["number"]),
    "negative_radius": (
        "lane_width = 4.0",
        "lane_width = 4.0\nradius = -5",
        "track.radius",
        ["greater than or equal to 10"],
    ),
    "unknown_route": ('route = "main"', 'route = "mian"', "vehicles[1].route", ["'mian'"]),
    "unknown_controller": (
        'controller = "impact_aware"',
        'controller = "nope"',
        "vehicles[0].controller",
        ["unknown controller 'nope'", "cbf_qp"],
    ),
    "start_beyond_route_end": (
        S1_START,
        "start = { s = 99999 }",
        "vehicles[1].start.s",
        ["beyond the end", "'main'"],
    ),
    "distance_to_merge_beyond_route_start": (
        S1_START,
        "start = { distance_to_merge = [52.0, 99999.0] }",
        "vehicles[1].start.distance_to_merge",
        ["beyond the start", "'main'"],
    ),
    "overlapping_spawn": (
        "alpha = [3.0, 0.1]\ntask = true\n",
        "alpha = [3.0, 0.1]\ntask = true\n" + THIRD_CAR_ON_EGO,
        "vehicles[2].start",
        ["'s2'", "'ego'", "overlaps"],
    ),
    "duplicate_id": ('id = "s1"', 'id = "ego"', "vehicles[1].id", ["duplicate id 'ego'"]),
    "negative_noise_std": (
        "motion_std = 1.0",
        "motion_std = 1.0\nposition_std = -1",
        "noise.position_std",
        ["greater than or equal to 0"],
    ),
    "dropout_above_one": (
        "motion_std = 1.0",
        "motion_std = 1.0\ndropout = 1.5",
        "noise.dropout",
        ["less than or equal to 1"],
    ),
    "unknown_filter": (
        "motion_std = 1.0",
        'motion_std = 1.0\nfilter = "foo"',
        "noise.filter",
        ["'ukf'", "'kf'"],
    ),
    "unknown_noise_key": (
        "motion_std = 1.0",
        "motion_std = 1.0\nbogus_std = 1.0",
        "noise.bogus_std",
        ["unknown key"],
    ),
    # strict types: no coercion from text, booleans or fractions
    "speed_as_text": (
        'speed = 20.0\ncontroller = "impact_aware"',
        'speed = "20"\ncontroller = "impact_aware"',
        "vehicles[0].speed",
        ["valid number"],
    ),
    "duration_as_bool": ("duration = 12.0", "duration = true", "duration", ["valid number"]),
    "task_as_number": ("task = true\n", "task = 1\n", "vehicles[0].task", ["valid boolean"]),
    "fractional_seed": ("seed = 0\n", "seed = 1.5\n", "seed", ["valid integer"]),
    "noise_as_text": ("motion_std = 1.0", 'motion_std = "1.0"', "noise.motion_std", ["number"]),
    "param_as_text": (
        "alpha = [3.0, 0.1]",
        'alpha = [3.0, 0.1]\nparams = { active_tol = "1e-6" }',
        "vehicles[1].params.active_tol",
        ["valid number"],
    ),
    "sensor_rate_not_dividing": (
        "motion_std = 1.0",
        "motion_std = 1.0\nrate = 7.0",
        "noise.rate",
        ["must divide the control rate"],
    ),
    # α longer than the basis q (checked at load, not after the run)
    "alpha_longer_than_q": (
        "alpha = [3.0, 0.1]",
        "alpha = [3.0, 0.1, 0.01]",
        "vehicles[1].alpha",
        ["3 terms", "cbf_qp", "q = 2"],
    ),
    "alpha_longer_than_the_learner": (
        "alpha = [3.0, 0.1]",
        "alpha = [3.0, 0.1, 0.01]\nparams = { q = 3 }",
        "vehicles[1].alpha",
        ["3 terms", "learner", "estimates 2"],
    ),
    "prior_alpha_longer_than_q": (
        'controller = "impact_aware"',
        'controller = "impact_aware"\nparams = { prior_alpha = [1.0, 0.05, 0.01] }',
        "vehicles[0].params",
        ["prior_alpha has 3 terms, more than q = 2"],
    ),
    # the learner's rule δ_f ≤ δ_c, at load (not when the learner is built at reset)
    "learning_gates_out_of_order": (
        'target = "s1"\n',
        'target = "s1"\ndelta_f = 2.0\n',
        "learning",
        ["delta_f (2.0) must be ≤ delta_c (1.0)"],
    ),
    # "-" joins a pair's ids in ttc_min/pet_min/drac_max keys ("x-y" + "z" = "x" + "y-z")
    "vehicle_id_with_a_dash": (
        'id = "s1"',
        'id = "x-y"',
        "vehicles[1].id",
        ["should match pattern"],
    ),
    "set_alpha_longer_than_q": (
        'target = "s1"\n',
        'target = "s1"\n\n[[events]]\ntrigger = { type = "time", at = 1.0 }\n'
        'action = { type = "set_alpha", vehicle = "s1", alpha = [1.0, 0.1, 0.01] }\n',
        "events[0].action.alpha",
        ["3 terms", "s1's controller cbf_qp (vehicles[1]) has q = 2"],
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_scenario_file_exits_2_with_one_message(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old, new, field, fragments = BAD_FILES[case]
    path = write_ramp(tmp_path, edit(ramp_text(), old, new), "bad.toml")

    with pytest.raises(ScenarioError) as exc_info:
        scenario.load(path)
    msg = str(exc_info.value)
    assert msg.startswith(f"bad.toml: {field}: "), msg
    assert "\n" not in msg
    for fragment in fragments:
        assert fragment in msg

    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2
    assert one_error(err) == msg
    assert_nothing_written(out, {"bad.toml"})


def test_a_file_that_is_not_utf8_exits_2_with_one_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    path.write_bytes(ramp_text().encode().replace(b'"ramp_merge"', b'"ramp\xff\xfemerge"', 1))
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2
    line = ramp_text().splitlines().index('name = "ramp_merge"') + 1
    msg = f"bad.toml: not UTF-8 text: byte 0xff at line {line} (TOML files are UTF-8)"
    assert one_error(err) == msg
    assert_nothing_written(out, {"bad.toml"})
    import gymnasium as gym

    with pytest.raises(ScenarioError, match=r"bad\.toml: not UTF-8"):
        gym.make("bullet_cbf/Scenario-v0", scenario=str(path))


RAISING_INIT = """
from bullet_cbf.control import Controller


class Broken(Controller):
    def __init__(self, **params):
        super().__init__(**params)
        raise RuntimeError("no licence for this controller")

    def act(self, obs):
        return 0.0
"""


@pytest.mark.parametrize("relative", [False, True], ids=["absolute", "relative to the file"])
def test_a_set_controller_whose_class_raises_in_init_exits_2_at_load(
    relative: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    (tmp_path / "broken.py").write_text(RAISING_INIT)
    spec = "broken.py:Broken" if relative else f"{tmp_path / 'broken.py'}:Broken"
    event = (
        '\n[[events]]\ntrigger = { type = "time", at = 1.0 }\n'
        f'action = {{ type = "set_controller", vehicle = "s1", controller = "{spec}" }}\n'
    )
    path = write_ramp(tmp_path, ramp_text() + event, "bad.toml")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # a relative path is the scenario file's, not the cwd's
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2
    msg = one_error(err)
    assert msg.startswith("bad.toml: events[0].action.controller: ")
    assert "RuntimeError: no licence for this controller" in msg
    assert not out.exists()


def test_relative_controller_paths_resolve_against_the_scenario_files_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    study = tmp_path / "study"
    (study / "ctrl").mkdir(parents=True)
    (study / "ctrl" / "slow.py").write_text(CONTROLLER_FILE)
    text = edit(ramp_text(), 'controller = "impact_aware"', 'controller = "ctrl/slow.py:Slow"')
    path = write_ramp(study, text, "study.toml")
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "ctrl").mkdir(parents=True)
    (elsewhere / "ctrl" / "slow.py").write_text(CONTROLLER_FILE.replace("3.0", "7.0"))
    monkeypatch.chdir(elsewhere)
    rc, _, err = run_cli(capsys, "run", path, "--duration", 0.5, "--out", tmp_path / "run")
    assert rc == 0, err
    assert {r["cmd_speed"] for r in rows_of(read_csv(tmp_path / "run"), "ego")} == {"3"}
    # a batch's workers resolve it the same way
    rc, _, err = run_cli(
        capsys, "batch", path, "--trials", 1, "--workers", 1, "--duration", 0.5,
        "--no-progress", "--out", tmp_path / "batch",
    )  # fmt: skip
    assert rc == 0, err
    rows = [json.loads(x) for x in (tmp_path / "batch" / "results.jsonl").read_text().splitlines()]
    assert rows[0]["status"] == "ok", rows[0].get("error")
    # while --controller on the command line is relative to the current folder
    rc, _, err = run_cli(
        capsys, "run", path, "--duration", 0.5, "--controller", "ego=ctrl/slow.py:Slow",
        "--out", tmp_path / "run2",
    )  # fmt: skip
    assert rc == 0, err
    assert {r["cmd_speed"] for r in rows_of(read_csv(tmp_path / "run2"), "ego")} == {"7"}


def test_a_folder_named_like_a_shipped_scenario_does_not_hide_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ramp_merge").mkdir()  # e.g. a results folder
    assert scenario.find("ramp_merge") == SCENARIOS_DIR / "ramp_merge.toml"
    assert scenario.load("ramp_merge").source == "ramp_merge.toml"
    (tmp_path / "roundabout").write_text(ramp_text())  # a file of that name wins
    assert scenario.find("roundabout") == Path("roundabout")
    assert scenario.load("roundabout").spec.name == "ramp_merge"


def test_invalid_toml_exits_2_with_one_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_ramp(tmp_path, edit(ramp_text(), "duration = 12.0", "duration = = 12"), "bad.toml")
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2
    msg = one_error(err)
    assert msg.startswith("bad.toml: not valid TOML: ")
    line = (
        ramp_text()
        .splitlines()
        .index(next(x for x in ramp_text().splitlines() if x.startswith("duration = 12.0")))
        + 1
    )
    assert f"line {line}" in msg  # where: the TOML parser's line (there is no field yet)
    assert_nothing_written(out, {"bad.toml"})


def test_missing_file_exits_2_with_one_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", tmp_path / "missing.toml", "--out", out)
    assert rc == 2
    assert one_error(err).startswith("missing.toml: cannot read")
    assert_nothing_written(out, set())


def test_unknown_scenario_name_lists_the_shipped_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", "no_such_scenario", "--out", out)
    assert rc == 2
    msg = one_error(err)
    assert msg.startswith("no_such_scenario: ")
    assert "roundabout" in msg and "ramp_merge" in msg
    assert_nothing_written(out, set())


def test_failed_run_leaves_an_existing_output_folder_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_ramp(tmp_path, edit(ramp_text(), 'route = "main"', 'route = "x"'), "bad.toml")
    out = tmp_path / "out"
    out.mkdir()
    (out / "trajectory.csv").write_text("old\n")
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2
    one_error(err)
    assert [p.name for p in out.iterdir()] == ["trajectory.csv"]
    assert (out / "trajectory.csv").read_text() == "old\n"
    assert {p.name for p in tmp_path.iterdir()} == {"bad.toml", "out"}


def test_random_ranges_that_can_overlap_are_rejected() -> None:
    """ego 58–66 m and s1 66.5–74 m before the merge on the same route can spawn 0.5 m apart."""
    text = edit(ramp_text(), S1_START, "start = { distance_to_merge = [66.5, 74.0] }")
    text = edit(text, 'route = "main"', 'route = "ramp"')
    with pytest.raises(ScenarioError, match="overlaps"):
        sc = scenario.loads(text, "bad.toml")
        # if loading passes, at least no trial seed may spawn the cars overlapping
        gaps = {seed: abs(sc.starts(seed)["ego"] - sc.starts(seed)["s1"]) for seed in range(20)}
        seed = min(gaps, key=gaps.get)
        assert gaps[seed] < 5.0  # cars on one route, centres < a car length apart
        Simulation(sc, seed=seed, duration=0.05).close()


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("safety_radius = 6.0    # [m]", "safety_radius = inf", "defaults.safety_radius"),
        ("alpha = [3.0, 0.1]", "alpha = [inf, 0.1]", "vehicles[1].alpha"),
    ],
)
def test_non_finite_numbers_are_rejected(old: str, new: str, field: str) -> None:
    with pytest.raises(ScenarioError) as exc_info:
        scenario.loads(edit(ramp_text(), old, new), "bad.toml")
    assert str(exc_info.value).startswith(f"bad.toml: {field}")


# -- 2. CLI options ----------------------------------------------------------------------
def test_unknown_option_prints_usage_and_exits_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc_info:
        cli.main(["run", "roundabout", "--bogus"])
    assert exc_info.value.code == 2
    err = capsys.readouterr().err
    assert "usage:" in err
    assert "--bogus" in err
    assert list(tmp_path.iterdir()) == []  # no default runs/ folder either


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        ([], "required"),
        (["run"], "scenario"),
        (["run", "roundabout", "--seed", "abc"], "--seed"),
        (["run", "roundabout", "--duration", "soon"], "--duration"),
    ],
)
def test_malformed_command_lines_exit_2(
    argv: list[str], fragment: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc_info:
        cli.main(argv)
    assert exc_info.value.code == 2
    err = capsys.readouterr().err
    assert "usage:" in err and fragment in err


def test_top_level_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc_info:
        cli.main(["--help"])
    assert exc_info.value.code == 0
    out = capsys.readouterr().out
    assert "bullet-cbf" in out
    for command in ("run", "bench"):
        assert re.search(rf"^\s+{command}\s", out, re.MULTILINE), command


def test_run_help_mentions_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc_info:
        cli.main(["run", "--help"])
    assert exc_info.value.code == 0
    out = capsys.readouterr().out
    for option in ("--seed", "--out", "--controller", "--duration", "--gui", "--no-progress"):
        assert option in out, option
    assert "VEHICLE=SPEC" in out
    assert "roundabout" in out and "ramp_merge" in out


@pytest.mark.parametrize("value", ["0", "-1"])
def test_non_positive_duration_exits_2(
    value: str, ramp_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ramp_file.parent / "out"
    rc, _, err = run_cli(capsys, "run", ramp_file, "--duration", value, "--out", out)
    assert rc == 2
    assert one_error(err).startswith("--duration")
    assert_nothing_written(out, {ramp_file.name})


@pytest.mark.parametrize(
    ("option", "value"), [("--seed", "-1"), ("--duration", "nan"), ("--duration", "inf")]
)
def test_bad_option_values_exit_2(
    option: str, value: str, ramp_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ramp_file.parent / "out"
    rc, _, err = run_cli(capsys, "run", ramp_file, f"{option}={value}", "--out", out)
    assert rc == 2
    assert one_error(err).startswith(option)
    assert_nothing_written(out, {ramp_file.name})


# -- 3. bad --controller values ----------------------------------------------------------
BAD_CONTROLLERS = {
    "ego": "--controller: expected VEHICLE=SPEC, got 'ego'",
    "=nominal": "--controller: expected VEHICLE=SPEC",
    "ego=": "--controller: expected VEHICLE=SPEC",
    "nobody=nominal": "--controller: no vehicle 'nobody' in ramp_merge.toml",
    "ego=does_not_exist": "--controller ego=does_not_exist: unknown controller 'does_not_exist'",
    "ego=no_such_module_xyz:Cls": "cannot import controller module 'no_such_module_xyz'",
    "ego={tmp}/missing.py:Cls": "controller file not found",
    "ego={tmp}/ctrl.py:Missing": "no class 'Missing'",
}


@pytest.mark.parametrize("value", sorted(BAD_CONTROLLERS))
def test_bad_controller_option_exits_2(
    value: str, ramp_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tmp = ramp_file.parent
    (tmp / "ctrl.py").write_text("X = 1\n")
    out = tmp / "out"
    rc, _, err = run_cli(
        capsys, "run", ramp_file, "--controller", value.format(tmp=tmp), "--out", out
    )
    assert rc == 2
    assert BAD_CONTROLLERS[value] in one_error(err)
    assert_nothing_written(out, {ramp_file.name, "ctrl.py"})


def test_controller_module_with_a_syntax_error_exits_2(
    ramp_file: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    pkg = ramp_file.parent / "pkgs" / "scn_cli_broken_pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text("def oops(:\n")
    monkeypatch.syspath_prepend(str(pkg.parent))
    monkeypatch.delitem(sys.modules, "scn_cli_broken_pkg", raising=False)
    out = ramp_file.parent / "out"
    spec = "ego=scn_cli_broken_pkg.mod:Cls"
    rc, _, err = run_cli(capsys, "run", ramp_file, "--controller", spec, "--out", out)
    assert rc == 2
    assert "scn_cli_broken_pkg.mod" in one_error(err)
    assert not out.exists()


# -- 4. determinism ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "source",
    [
        "copy",
        "shipped",
    ],
)
def test_same_seed_same_bytes_other_seed_other_trajectory(
    source: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    name = str(write_ramp(tmp_path)) if source == "copy" else "ramp_merge"
    outs = {}
    for label, seed in (("a", 3), ("b", 3), ("c", 4)):
        outs[label] = tmp_path / label
        rc, _, err = run_cli(
            capsys, "run", name, "--seed", seed, "--duration", 2, "--out", outs[label]
        )
        assert rc == 0, err
    a, b, c = outs["a"], outs["b"], outs["c"]
    for file in ("trajectory.csv", "summary.json"):
        assert (a / file).read_bytes() == (b / file).read_bytes(), file
    assert (a / "trajectory.csv").read_bytes() != (c / "trajectory.csv").read_bytes()
    assert read_summary(a)["seed"] == 3 and read_summary(c)["seed"] == 4
    # the ego's random start (38–46 m before the merge) differs between the seeds
    first_a = rows_of(read_csv(a), "ego")[0]
    first_c = rows_of(read_csv(c), "ego")[0]
    assert abs(float(first_a["route_s"]) - float(first_c["route_s"])) > 0.01


# -- 5. output contents ------------------------------------------------------------------
def test_output_folder_holds_exactly_the_run_files(ramp_run: Path) -> None:
    assert sorted(p.name for p in ramp_run.iterdir()) == RUN_FILES
    assert sorted(p.name for p in ramp_run.parent.iterdir()) == ["out", "ramp_merge.toml"]


def test_trajectory_has_the_columns_and_one_row_per_vehicle_per_tick(ramp_run: Path) -> None:
    text = (ramp_run / "trajectory.csv").read_text()
    header = text.splitlines()[0].split(",")
    for column in REQUIRED_COLUMNS:
        assert column in header, column
    rows = read_csv(ramp_run)
    duration, vehicles = 2.0, ["ego", "s1"]
    assert len(rows) == round(duration * CONTROL_RATE) * len(vehicles)
    ticks: dict[float, list[str]] = {}
    for r in rows:
        ticks.setdefault(float(r["t"]), []).append(r["vehicle"])
    expected_t = [round((k + 1) / CONTROL_RATE, 9) for k in range(round(duration * CONTROL_RATE))]
    assert sorted(ticks) == pytest.approx(expected_t)
    assert all(sorted(v) == vehicles for v in ticks.values())
    for r in rows:
        for column in ("x", "y", "z", "yaw", "speed", "cmd_speed", "steer"):
            assert math.isfinite(float(r[column])), (column, r)
    # the ego's estimates of s1 are logged (and are close to the truth)
    s1 = rows_of(rows, "s1")
    assert all(r["est_x"] and r["est_vx"] for r in s1)
    err = [
        math.hypot(float(r["est_x"]) - float(r["x"]), float(r["est_y"]) - float(r["y"])) for r in s1
    ]
    assert max(err) < 5.0


def test_summary_has_the_documented_keys(ramp_run: Path) -> None:
    summary = read_summary(ramp_run)
    for key in SUMMARY_KEYS:
        assert key in summary, key
    assert summary["seed"] == 3
    scenario_bytes = (ramp_run.parent / "ramp_merge.toml").read_bytes()
    assert summary["scenario_sha256"] == hashlib.sha256(scenario_bytes).hexdigest()
    assert summary["versions"]["bullet_cbf"] == bullet_cbf.__version__
    assert {"python", "numpy", "pybullet"} <= set(summary["versions"])
    assert isinstance(summary["collisions"], list)
    for c in summary["collisions"]:
        assert set(c) >= {"t", "a", "b", "impulse"}
    assert summary["min_distance"] > 0
    assert set(summary["completion_time"]) == {"ego", "s1", "task"}
    for key in ("infeasible_steps", "emergency_brakes"):
        assert set(summary[key]) == {"ego", "s1"}
        assert all(isinstance(n, int) and n >= 0 for n in summary[key].values())
    assert summary["controllers"] == {"ego": "impact_aware", "s1": "cbf_qp"}
    assert summary["controller_errors"] == []


def test_snapshot_is_a_multicoloured_800px_png(ramp_run: Path) -> None:
    with Image.open(ramp_run / "snapshot.png") as im:
        assert im.format == "PNG"
        assert im.size == (800, 800)
        pix = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
    assert len(np.unique(pix, axis=0)) >= 4
    r, g, b = pix[:, 0], pix[:, 1], pix[:, 2]
    grey = (abs(r - g) < 12) & (abs(g - b) < 12) & (r > 40) & (r < 200)
    green = (g > r + 25) & (g > b + 25)
    blue = b > r + 100  # the ego
    yellow = (r > 180) & (g > 130) & (b < 80)  # s1, the learner's target
    for name, mask in (("road", grey), ("grass", green), ("ego", blue), ("s1", yellow)):
        assert mask.sum() > 50, name


def test_run_replaces_the_folder_of_an_earlier_run(
    ramp_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ramp_file.parent / "out"
    rc, _, err = run_cli(capsys, "run", ramp_file, "--duration", 1, "--seed", 1, "--out", out)
    assert rc == 0, err
    first = read_summary(out)
    (out / "figures").mkdir()  # what 'plot' adds is the run's own too
    (out / "figures" / "distance.png").write_bytes(b"png")
    rc, stdout, err = run_cli(capsys, "run", ramp_file, "--duration", 1, "--out", out)
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == RUN_FILES
    assert sorted(p.name for p in out.parent.iterdir()) == ["out", "ramp_merge.toml"]
    assert first["seed"] == 1 and read_summary(out)["seed"] == 0
    assert str(out) in stdout
    assert f"wrote {len(RUN_FILES)} files" in stdout


# -- 6. controller swap-in ----------------------------------------------------------------
CONTROLLER_FILE = """
import math

from bullet_cbf.control import Controller


class Slow(Controller):
    def act(self, obs):
        return 3.0


class Boom(Controller):
    def act(self, obs):
        raise RuntimeError("boom")


class NotANumber(Controller):
    def act(self, obs):
        return math.nan


class Infinite(Controller):
    def act(self, obs):
        return math.inf
"""


@pytest.fixture
def ctrl_file(tmp_path: Path) -> Path:
    path = tmp_path / "my_ctrl.py"
    path.write_text(CONTROLLER_FILE)
    return path


def test_file_controller_swap_in(
    ramp_file: Path, ctrl_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ramp_file.parent / "out"
    spec = f"{ctrl_file}:Slow"
    rc, _, err = run_cli(
        capsys, "run", ramp_file, "--duration", 1, "--controller", f"ego={spec}", "--out", out
    )
    assert rc == 0, err
    rows = read_csv(out)
    ego = rows_of(rows, "ego")
    assert len(ego) == round(1 * CONTROL_RATE)
    assert all(float(r["cmd_speed"]) == 3.0 for r in ego)
    assert all(r["infeasible"] == "0" for r in ego)
    assert any(float(r["cmd_speed"]) != 3.0 for r in rows_of(rows, "s1"))
    summary = read_summary(out)
    assert summary["controllers"]["ego"] == spec
    assert summary["controller_errors"] == []


def test_registered_name_swap_in(ramp_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = ramp_file.parent / "out"
    rc, _, err = run_cli(
        capsys, "run", ramp_file, "--duration", 1, "--controller", "s1=nominal", "--out", out
    )
    assert rc == 0, err
    s1 = rows_of(read_csv(out), "s1")
    assert len(s1) == round(1 * CONTROL_RATE)
    # nominal: the desired speed is the nominal speed (capped by the curvature limit)
    assert all(float(r["cmd_speed"]) == float(r["nominal_speed"]) for r in s1)
    assert read_summary(out)["controllers"] == {"ego": "impact_aware", "s1": "nominal"}


def test_import_string_swap_in(
    ramp_file: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    root = ramp_file.parent / "pkgs"
    pkg = root / "scn_cli_controllers_pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text(
        "from bullet_cbf.control import Controller, Decision\n\n\n"
        "class Fixed(Controller):\n"
        "    def act(self, obs):\n"
        "        return Decision(speed=5.0, info={'active': 'none'})\n"
    )
    monkeypatch.syspath_prepend(str(root))
    for name in ("scn_cli_controllers_pkg", "scn_cli_controllers_pkg.mod"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    out = ramp_file.parent / "out"
    spec = "scn_cli_controllers_pkg.mod:Fixed"
    try:
        rc, _, err = run_cli(
            capsys, "run", ramp_file, "--duration", 1, "--controller", f"ego={spec}", "--out", out
        )
    finally:
        for name in ("scn_cli_controllers_pkg.mod", "scn_cli_controllers_pkg"):
            sys.modules.pop(name, None)
    assert rc == 0, err
    ego = rows_of(read_csv(out), "ego")
    assert all(float(r["cmd_speed"]) == 5.0 for r in ego)
    assert all(r["active"] == "none" for r in ego)
    assert read_summary(out)["controllers"]["ego"] == spec


@pytest.mark.parametrize(
    ("cls", "error"),
    [
        ("Boom", "RuntimeError: boom"),
        ("NotANumber", "non-finite speed (nan)"),
        ("Infinite", "non-finite speed (inf)"),
    ],
)
def test_failing_controller_brakes_and_is_recorded(
    cls: str, error: str, ramp_file: Path, ctrl_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ramp_file.parent / "out"
    rc, stdout, err = run_cli(
        capsys,
        "run",
        ramp_file,
        "--duration",
        1,
        "--controller",
        f"ego={ctrl_file}:{cls}",
        "--out",
        out,
    )
    assert rc == 0, err
    n = round(1 * CONTROL_RATE)
    assert f"0 collisions, {n} controller errors" in stdout.splitlines()[0]  # both said
    rows = read_csv(out)
    ego = rows_of(rows, "ego")
    assert len(ego) == n and len(rows) == 2 * n  # the run completed
    assert all(float(r["cmd_speed"]) == 0.0 for r in ego)
    assert all(r["infeasible"] == "1" for r in ego)
    assert all(r["infeasible"] == "0" for r in rows_of(rows, "s1"))
    summary = read_summary(out)
    errors = summary["controller_errors"]
    assert len(errors) == n
    assert all(e["vehicle"] == "ego" for e in errors)
    assert error in errors[0]["error"]
    assert summary["infeasible_steps"]["ego"] == n
    assert summary["emergency_brakes"]["ego"] == 1
    assert summary["infeasible_steps"]["s1"] == 0
    # the car brakes: slower at the end than at the start (it started at 20 m/s)
    assert float(ego[-1]["speed"]) < float(ego[0]["speed"]) - 3.0


# -- 7. controller parameters --------------------------------------------------------------
BOGUS_PARAM = ("alpha = [3.0, 0.1]", "alpha = [3.0, 0.1]\nparams = { bogus = 1 }")
"""s1 (a cbf_qp car) gets an unknown controller parameter."""


def test_unknown_controller_parameter_exits_2_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # today this is only caught when the Simulation builds the controller (ControllerError)
    path = write_ramp(tmp_path, edit(ramp_text(), *BOGUS_PARAM), "bad.toml")
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2
    assert "bogus" in one_error(err)
    assert_nothing_written(out, {"bad.toml"})


def test_unknown_controller_parameter_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError) as exc_info:
        scenario.loads(edit(ramp_text(), *BOGUS_PARAM), "bad.toml")
    msg = str(exc_info.value)
    assert msg.startswith("bad.toml: vehicles[1].params")
    assert "bogus" in msg


# -- 8. two simulations in one process ------------------------------------------------------
def _scenario(which: str) -> scenario.Scenario:
    if which == "ramp_merge":
        return scenario.loads(ramp_text(), "ramp_merge.toml")
    return scenario.load(which)


@pytest.mark.parametrize("which", ["ramp_merge", "roundabout"])
def test_two_simulations_stepped_alternately_match_lone_runs(which: str) -> None:
    n = 20
    sc = _scenario(which)
    alone = {}
    for seed in (1, 2):
        with Simulation(sc, seed=seed) as sim:
            alone[seed] = output.trajectory_csv([sim.step() for _ in range(n)])
    assert alone[1] != alone[2]

    with Simulation(sc, seed=1) as a, Simulation(sc, seed=2) as b:
        assert a.world.client != b.world.client
        ticks_a, ticks_b = [], []
        for _ in range(n):
            ticks_a.append(a.step())
            ticks_b.append(b.step())
    assert output.trajectory_csv(ticks_a) == alone[1]
    assert output.trajectory_csv(ticks_b) == alone[2]


# -- 9. shipped scenarios --------------------------------------------------------------------
SPAWN_RANGES = {
    "roundabout": (("ego",), (38.0, 46.0)),
    "roundabout_entry": (("ego",), (38.0, 46.0)),
    "ramp_merge": (("ego", "s1"), (58.0, 66.0)),
    "ramp_merge_cautious": (("ego", "s1"), (58.0, 66.0)),
    "ramp_merge_paper": (("ego", "s1"), (38.0, 46.0)),
}
"""Shipped scenario → its randomly placed cars and their range before the merge [m]
(the paper's 38–46 m; the ramp's efficiency scenarios add the 20 m a car with inertia
needs, ramp_merge_paper keeps the paper's)."""


@pytest.mark.parametrize("name", list(SPAWN_RANGES))
def test_shipped_scenario_loads_by_name(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # from any folder, not only the checkout
    sc = scenario.load(name)
    assert sc.source == f"{name}.toml"
    assert sc.spec.name == name
    assert sc.vehicle_ids[0] == "ego"
    random_cars, (lo, hi) = SPAWN_RANGES[name]
    for vid in random_cars:
        merge_s = sc.track.route(sc.vehicle(vid).route).merge_s
        dists = [merge_s - sc.starts(seed)[vid] for seed in range(12)]
        assert all(lo <= d <= hi for d in dists), (vid, dists)
        assert max(dists) - min(dists) > 2.0  # really drawn, not one fixed value
        assert sc.starts(5) == sc.starts(5)


def test_roundabout_has_the_ego_and_seven_drivers() -> None:
    sc = scenario.load("roundabout")
    assert sc.vehicle_ids == ["ego", *(f"s{k}" for k in range(1, 8))]
    controllers = {v: sc.resolve(sc.vehicle(v), "controller") for v in sc.vehicle_ids}
    assert controllers["ego"] == "impact_aware"
    assert all(controllers[f"s{k}"] == "cbf_qp" for k in range(1, 8))
    assert sc.vehicle("ego").task


def test_ramp_copy_ego_starts_58_to_66_m_before_the_merge() -> None:
    sc = scenario.loads(ramp_text(), "ramp_merge.toml")
    merge_s = sc.track.route("ramp").merge_s
    dists = [merge_s - sc.starts(seed)["ego"] for seed in range(12)]
    assert all(58.0 <= d <= 66.0 for d in dists), dists
    assert len(set(dists)) == len(dists)


def test_shipped_scenario_by_path_equals_by_name() -> None:
    by_name = scenario.load("roundabout")
    by_path = scenario.load(SCENARIOS_DIR / "roundabout.toml")
    assert by_name.sha256 == by_path.sha256
    assert by_name.starts(7) == by_path.starts(7)


# -- the real process: exit status and streams ------------------------------------------------
def test_console_exit_status_in_a_subprocess(tmp_path: Path) -> None:
    env = dict(os.environ)
    root = str(Path(bullet_cbf.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    bad = write_ramp(tmp_path, edit(ramp_text(), 'route = "main"', 'route = "mian"'), "bad.toml")
    good = write_ramp(tmp_path)

    def run(*argv: object) -> subprocess.CompletedProcess[str]:
        cmd = [sys.executable, "-m", "bullet_cbf.cli", "run", *map(str, argv)]
        return subprocess.run(
            cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
        )

    res = run(bad, "--out", tmp_path / "bad_out")
    assert res.returncode == 2, res.stderr
    # exactly our one message: not even pybullet's build-time banner
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert "pybullet build" not in res.stdout
    assert lines == [
        "bullet-cbf: error: bad.toml: vehicles[1].route: unknown route 'mian' "
        "(known: main, ramp, ramp_reverse)"
    ]
    assert not (tmp_path / "bad_out").exists()

    res = run(good, "--duration", 1, "--no-progress", "--out", tmp_path / "good_out")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "good_out").iterdir()) == RUN_FILES
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "bad.toml",
        "good_out",
        "ramp_merge.toml",
    ]


@pytest.mark.parametrize("name", ["ramp_merge", "ramp_merge_cautious"])
def test_ramp_ego_drives_at_least_2_m_of_descent_on_a_real_grade(name) -> None:
    """Issue 12: in every trial the ego comes down ≥ 2 m before the merge, grade ≤ 8 %.

    The task (both cars 20 m past the merge point) takes the ego over the whole stretch
    from its spawn to the merge point, so every finished trial drives this descent.
    """
    sc = scenario.load(name)
    route = sc.track.route("ramp")
    z_merge = route.path.sample(route.merge_s).z
    drops = [route.path.sample(sc.starts(seed)["ego"]).z - z_merge for seed in range(50)]
    assert min(drops) >= 2.0, min(drops)
    s = np.linspace(0.0, route.merge_s, 2000)
    z = np.array([route.path.sample(x).z for x in s])
    grade = np.abs(np.diff(z) / np.diff(s))
    assert grade.max() <= 0.08 + 1e-9, grade.max()
    assert z[0] - z[-1] == pytest.approx(3.5)  # from the overpass deck to the main lane
