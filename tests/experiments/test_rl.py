"""Claims about the RL benchmark (:mod:`bullet_cbf.experiments.rl`).

* a driver measured in the ego's seat drives exactly as in a plain simulation with that
  driver (same trial, same completion time), and is scored by the env's reward and cost;
* the bar: a higher mean return *and* no more collisions per episode;
* ``reproduce rl`` refuses options it does not take and folders that are not its own
  (exit 2, one message naming the option or the folder), writing nothing.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import one_error, run_cli

from bullet_cbf import scenario
from bullet_cbf.experiments import rl
from bullet_cbf.sim import Simulation


def test_a_driver_in_the_seat_drives_as_in_the_plain_simulation():
    env = rl.make_env()
    for driver in ("cbf_qp", "impact_aware"):
        ep = rl.episode(env, 10_000, driver=driver)
        with Simulation(
            scenario.load("ramp_merge_cautious"), seed=10_000, controllers={"ego": driver}
        ) as sim:
            while sim.agents["ego"].completed is None and not sim.step().done:
                pass
            assert ep["completion_time"] == sim.agents["ego"].completed, driver
        assert ep["success"] and ep["cost"] == 0.0 and ep["interventions"] == 0
    env.close()


def _summary(ret: float, collisions: int, episodes: int = 20) -> dict:
    return {"return": {"mean": ret}, "collisions": collisions, "episodes": episodes}


def test_the_bar_is_a_higher_return_with_no_more_collisions():
    base = _summary(1.0, 1)
    assert rl.beats_constant(_summary(2.0, 1), base)
    assert rl.beats_constant(_summary(2.0, 0), base)
    assert not rl.beats_constant(_summary(1.0, 0), base)  # equal return is not better
    assert not rl.beats_constant(_summary(9.0, 2), base)  # more collisions
    assert rl.beats_constant(_summary(2.0, 3, episodes=60), base)  # the same rate, pooled
    assert not rl.beats_constant(_summary(2.0, 4, episodes=60), base)


def test_summaries_count_episodes_not_ticks():
    eps = [
        {"return": 1.0, "success": True, "collision": False, "off_road": False, "cost": 0.0,
         "completion_time": 4.0, "interventions": 3, "overrides": 1, "saturated_share": 0.5},
        {"return": 3.0, "success": False, "collision": True, "off_road": False, "cost": 4.0,
         "completion_time": None, "interventions": 0, "overrides": 0, "saturated_share": 0.0},
    ]  # fmt: skip
    s = rl.summarise(eps)
    assert s["episodes"] == 2 and s["collisions"] == 1 and s["success_rate"] == 0.5
    assert s["return"]["mean"] == 2.0 and s["cost"]["mean"] == 2.0
    assert s["completion_time"] == {"mean": 4.0, "std": 0.0, "n": 1}
    assert s["interventions"]["mean"] == 1.5


def test_reproduce_rl_refuses_what_it_does_not_take(tmp_path: Path, capsys):
    out = tmp_path / "rl"
    rc, _, err = run_cli(capsys, "reproduce", "rl", "--barrier", "brake", "--out", out)
    assert rc == 2 and "--barrier" in one_error(err)
    (tmp_path / "thesis").mkdir()
    (tmp_path / "thesis" / "thesis.tex").write_text("x")
    rc, _, err = run_cli(capsys, "reproduce", "rl", "--out", tmp_path / "thesis")
    assert rc == 2 and "is not a 'reproduce rl' folder" in one_error(err)
    assert sorted(p.name for p in (tmp_path / "thesis").iterdir()) == ["thesis.tex"]
    assert not out.exists()


@pytest.mark.parametrize("bad", [0, -3])
def test_reproduce_rl_trials_must_be_positive(tmp_path: Path, capsys, bad: int):
    rc, _, err = run_cli(capsys, "reproduce", "rl", "--trials", bad, "--out", tmp_path / "x")
    assert rc == 2 and "--trials" in one_error(err)
