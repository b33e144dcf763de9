"""What a falsification search minimises: each objective's definition on a summary, the
violation rule (< 0 is a violation; a collision is one whatever the objective), the STL
signals and their robustness (rtamt), and the same objective from a run folder."""

from __future__ import annotations

import math

import pytest

from bullet_cbf.falsify.objective import (
    is_violation,
    objective_of,
    robustness,
    signals,
    stl_robustness,
    used_signals,
)
from bullet_cbf.metrics import TTC_HORIZON
from bullet_cbf.scenario import ScenarioError


def summary(**changes: object) -> dict:
    base = {
        "min_h": 0.25,
        "min_distance": 5.5,
        "min_distance_pair": ["ego", "s1"],
        "safety_radius": {"ego": 6.0, "s1": 5.0, "s2": 7.0},
        "ttc_min": {"ego-s1": 1.5, "ego-s2": None, "s1-s2": 0.75},
        "collisions": [],
        "completion_time": {"ego": 1.0, "s1": None, "s2": None, "task": None},
        "control_rate": 20.0,
    }
    return base | changes


def test_each_objective_is_its_metric_as_a_robustness() -> None:
    assert robustness("min_h", summary()) == 0.25
    # d − R of the closest pair, R the smaller of its two radii (metrics' rule for h)
    assert robustness("min_distance", summary()) == 0.5
    assert robustness("min_ttc", summary()) == 0.75
    never = summary(ttc_min={"ego-s1": None})
    assert robustness("min_ttc", never) == TTC_HORIZON  # never on a collision course
    assert robustness("stl", summary(), stl=-0.1234567891) == -0.123457  # summary's digits


def test_below_zero_is_a_violation_and_a_collision_is_one_whatever_the_objective() -> None:
    assert is_violation("min_h", -1e-6, 0)
    assert not is_violation("min_h", 0.0, 0)
    assert not is_violation("min_distance", 0.3, 0)
    assert is_violation("min_distance", -0.3, 0)
    assert is_violation("min_ttc", 0.0, 0)  # TTC ≤ 0: the footprints overlap now
    assert not is_violation("min_ttc", 0.05, 0)
    assert is_violation("stl", -0.5, 0)
    for objective in ("min_h", "min_distance", "min_ttc", "stl"):
        assert is_violation(objective, 3.0, 1)  # a collision, however far the objective
    assert not is_violation("min_h", None, 0)  # a failed trial has no objective


def ticks() -> list:
    """Three ticks: s1 drives away from the ego, which completes at t = 1.0."""
    out = []
    for k, t in enumerate((0.95, 1.0, 1.05)):
        out.append((t, {"ego": (0.0, 0.0, 10.0), "s1": (7.0 + k, 0.0, 12.0), "s2": (0.0, 20.0, 0)}))
    return out


def test_the_stl_signals_are_distances_barriers_speeds_and_done() -> None:
    names = ["d_ego_s1", "h_s1_ego", "v_s1", "done_ego", "done_s1"]
    got = signals(ticks(), summary(), names)
    assert got["time"] == [0.95, 1.0, 1.05]
    assert got["d_ego_s1"] == [7.0, 8.0, 9.0]
    assert got["h_s1_ego"] == pytest.approx([(49 - 25) / 25, (64 - 25) / 25, (81 - 25) / 25])
    assert got["v_s1"] == [12.0, 12.0, 12.0]
    assert got["done_ego"] == [0.0, 1.0, 1.0] and got["done_s1"] == [0.0, 0.0, 0.0]
    with pytest.raises(ScenarioError, match="'d_ego_s9' is no signal"):
        used_signals("always (d_ego_s9 >= 1)", ["ego", "s1"])


def test_stl_robustness_is_rtamts_at_t0() -> None:
    pytest.importorskip(
        "rtamt", reason="rtamt is not installed (pip install 'bullet-cbf[falsify]')"
    )
    data = signals(ticks(), summary(), ["d_ego_s1", "done_ego"])
    assert stl_robustness("always (d_ego_s1 >= 6.0)", data, 0.05) == pytest.approx(1.0)
    assert stl_robustness("always (d_ego_s1 >= 8.0)", data, 0.05) == pytest.approx(-1.0)
    spec = "always (d_ego_s1 >= 6.0) and eventually (done_ego >= 0.5)"
    assert stl_robustness(spec, data, 0.05) == pytest.approx(0.5)
    value = objective_of("stl", "always (d_ego_s1 >= 8.5)", summary(), ticks(), 0.05)
    assert value == -1.5 and is_violation("stl", value, 0)
    assert math.isclose(objective_of("min_h", None, summary(), [], 0.05), 0.25)
