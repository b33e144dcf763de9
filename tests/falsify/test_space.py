"""The space file of ``bullet-cbf falsify``: paths land where they say, a counterexample's
TOML is the same scenario, and bad spaces exit 2 with one line naming the file and the
field, before anything is written."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import assert_nothing_written, one_error, run_cli

from bullet_cbf import scenario
from bullet_cbf.falsify.space import (
    SPACES_DIR,
    load_space,
    loads_space,
    scenario_toml,
    shipped_spaces,
)
from bullet_cbf.scenario import ScenarioError

GOOD = """scenario = "ramp_merge_paper"
[overrides]
"defaults.barrier" = "paper"
"noise.motion_std" = 0.0
[[param]]
path = "vehicles.s1.speed"
low = 15.0
high = 25.0
[[param]]
path = "vehicles.ego.alpha.1"
low = 0.01
high = 0.2
log = true
[[param]]
path = "vehicles.ego.start.distance_to_merge"
low = 38.0
high = 46.0
"""


def test_the_shipped_spaces_load() -> None:
    names = shipped_spaces()
    assert {"ramp_paper_form", "ramp_hocbf", "roundabout_entry_hocbf"} <= set(names)
    for name in names:
        space = load_space(name)
        assert space.spec.param and space.path == SPACES_DIR / f"{name}.toml"


def test_parameters_and_overrides_land_where_their_paths_say() -> None:
    space = loads_space(GOOD, "good.toml")
    values = {"vehicles.s1.speed": 17.5, "vehicles.ego.alpha.1": 0.07}
    values["vehicles.ego.start.distance_to_merge"] = 41.25
    sc = scenario.from_dict(space.data(values, 1234), "evaluation")
    ego, s1 = sc.vehicle("ego"), sc.vehicle("s1")
    assert s1.speed == 17.5 and s1.alpha == (3.0, 0.1)  # s1's own α untouched
    assert ego.alpha == (1.0, 0.07)  # the ego's α was left to [defaults]: its first term kept
    assert ego.start.distance_to_merge == 41.25  # the random range fixed to one value
    assert sc.spec.defaults.barrier == "paper" and sc.noise.motion_std == 0.0
    assert sc.spec.seed == 1234
    assert space.base["vehicles"][0]["alpha"] is None  # each evaluation edits a copy


@pytest.mark.parametrize("name", scenario.shipped_names())
def test_a_scenario_written_as_toml_is_the_same_scenario(name: str) -> None:
    sc = scenario.load(name)
    again = scenario.loads(scenario_toml(sc.spec.model_dump(mode="json"), "# header\n"), "x")
    assert again.spec == sc.spec


BAD = {
    "unknown path": (
        GOOD.replace("vehicles.s1.speed", "vehicles.s1.sped"),
        "param[0] (vehicles.s1.sped = 15): vehicles[1].sped: unknown key",
    ),
    "unknown vehicle": (
        GOOD.replace("vehicles.s1.speed", "vehicles.s9.speed"),
        "param[0].path: 'vehicles.s9.speed': no vehicle 's9' (vehicles: ego, s1)",
    ),
    "low >= high": (GOOD.replace("high = 25.0", "high = 15.0"), "param[0]: low (15) must be"),
    "a string field": (
        GOOD.replace("vehicles.s1.speed", "vehicles.s1.route"),
        "vehicles[1].route: Input should be a valid string",
    ),
    "a table": (
        GOOD.replace("vehicles.s1.speed", "vehicles.s1.start"),
        "vehicles[1].start: Input should be an object",
    ),
    "a boolean field": (GOOD.replace("vehicles.s1.speed", "vehicles.s1.task"), "valid boolean"),
    "into a number": (
        GOOD.replace("vehicles.s1.speed", "vehicles.s1.speed.0"),
        "'vehicles.s1.speed.0': vehicles.s1.speed is a number, not a table or a list",
    ),
    "index out of range": (
        GOOD.replace("vehicles.ego.alpha.1", "vehicles.ego.alpha.2"),
        "index 2 is out of range (vehicles.ego.alpha has 2 elements)",
    ),
    "outside the field's range": (
        GOOD.replace("high = 25.0", "high = 50.0"),
        "param[0] (vehicles.s1.speed = 50): vehicles[1].speed: Input should be less than",
    ),
    "empty space": (GOOD[: GOOD.index("[[param]]")], "the space is empty"),
    "log with low <= 0": (GOOD.replace("low = 0.01", "low = 0.0"), "log = true needs low > 0"),
    "text for a number": (GOOD.replace("low = 15.0", 'low = "15"'), "param[0].low"),
    "unknown key": (GOOD.replace("[overrides]", 'objectve = "min_h"\n[overrides]'), "objectve"),
    "bad override": (GOOD.replace('= "paper"', '= "papr"'), 'overrides."defaults.barrier"'),
    "the seed": (GOOD.replace("vehicles.s1.speed", "seed"), "sets each evaluation's seed"),
    "overlapping paths": (
        GOOD.replace("vehicles.s1.speed", "vehicles.ego.start"),
        "overlaps param[0].path",
    ),
    "stl without a formula": (GOOD.replace("[overrides]", 'objective = "stl"\n[overrides]'), "stl"),
    "no such scenario": (GOOD.replace("ramp_merge_paper", "ramp_nope"), "scenario: 'ramp_nope'"),
    "not TOML": ("scenario = ", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_space_exits_2_with_one_line_and_writes_nothing(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text, expected = BAD[case]
    (tmp_path / "space.toml").write_text(text)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, "falsify", tmp_path / "space.toml", "--budget", 2, "--out", out)
    msg = one_error(err)
    assert rc == 2 and msg.startswith("space.toml: ") and expected in msg, msg
    assert_nothing_written(out, {"space.toml"})


def test_a_space_names_its_scenario_relative_to_its_own_folder(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    text = scenario.load("ramp_merge_paper").text.replace('name = "ramp_merge_paper"', 'name = "x"')
    (tmp_path / "sub" / "mine.toml").write_text(text)
    (tmp_path / "sub" / "space.toml").write_text(GOOD.replace("ramp_merge_paper", "mine.toml"))
    assert load_space(tmp_path / "sub" / "space.toml").scenario.spec.name == "x"
    with pytest.raises(ScenarioError, match=r"^space.toml: scenario: 'mine.toml' is no file"):
        loads_space(GOOD.replace("ramp_merge_paper", "mine.toml"), "space.toml")


def test_an_stl_formula_is_checked_at_load() -> None:
    pytest.importorskip(
        "rtamt", reason="rtamt is not installed (pip install 'bullet-cbf[falsify]')"
    )
    head = 'objective = "stl"\nstl = "{}"\n'
    ok = loads_space(head.format("always (d_ego_s1 >= 6.0)") + GOOD, "s.toml")
    assert ok.spec.stl == "always (d_ego_s1 >= 6.0)"
    for formula, expected in (
        ("always (d_ego_s9 >= 6.0)", "'d_ego_s9' is no signal of this scenario"),
        ("always (d_ego_s1 >= ", "not a formula rtamt reads"),
        ("always (1 >= 0)", "the formula names no signal"),
    ):
        with pytest.raises(ScenarioError) as info:
            loads_space(head.format(formula) + GOOD, "s.toml")
        msg = str(info.value)
        assert msg.startswith("s.toml: stl: ") and expected in msg and "\n" not in msg, msg
