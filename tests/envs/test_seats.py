"""Claims about a driven car's reward presets and cost signal (:mod:`bullet_cbf.envs.seats`).

* ``reward="time"`` (default) values time: at equal safety and deviation, the sooner
  arrival has the higher return, by 10 per second; ``reward="progress"`` is the reward
  before issue 28 (no time term: both arrivals score the same progress);
* ``info["cost"]`` is the sum of its three indicators; the safety-disc indicator is the
  true distance inside another car's safety radius; a collision costs at its tick;
  ``episode_cost`` sums the episode's costs (gymnasium and PettingZoo envs alike);
* a bad preset or weight is an error that names the keyword.
"""

from __future__ import annotations

import math

import gymnasium as gym
import pytest
from episodes import FULL_SPEED, run_episode

import bullet_cbf  # noqa: F401
from bullet_cbf.envs import parallel_env
from bullet_cbf.envs.seats import COST_TERMS, REWARDS, RewardWeights

RAMP = "bullet_cbf/RampMerge-v0"
NOMINAL_S1 = {"controllers": {"s1": "nominal"}, "comfort_weight": 0.0}
"""s1 never reacts (no deviation term) and the constant actions pay no comfort."""


def _constant(env, seed: int, speed: float) -> tuple[float, dict, dict]:
    steps = run_episode(env, seed, lambda k: env.unwrapped.speed_to_action(speed))
    terms: dict[str, float] = {}
    for s in steps[1:]:
        for k, v in s[4]["reward_terms"].items():
            terms[k] = terms.get(k, 0.0) + v
    return sum(s[1] for s in steps), terms, steps[-1][4]


def test_the_time_reward_prefers_the_sooner_arrival_and_the_progress_reward_does_not():
    ret, info = {}, {}
    for reward in ("time", "progress"):
        env = gym.make(RAMP, reward=reward, **NOMINAL_S1)
        for speed in (10.0, 12.5):  # s1 at 20 m/s is through the merge long before the ego
            ret[reward, speed], terms, info[reward, speed] = _constant(env, 1, speed)
            assert info[reward, speed]["is_success"]
            assert terms["deviation"] == 0.0 and terms["collision"] == 0.0
            dt = env.unwrapped.sim.dt
            t = info[reward, speed]["completion_time"]
            weight = 10.0 if reward == "time" else 0.0
            assert terms["time"] == pytest.approx(-weight * t, abs=weight * dt)
        env.close()
    t_slow, t_fast = info["time", 10.0]["completion_time"], info["time", 12.5]["completion_time"]
    assert t_fast < t_slow - 1.0
    # progress: the route to the goal either way (within a tick's travel)
    assert abs(ret["progress", 12.5] - ret["progress", 10.0]) < 1.0
    # time: ten per second sooner
    gain = ret["time", 12.5] - ret["time", 10.0]
    assert gain == pytest.approx(10.0 * (t_slow - t_fast), abs=1.5)
    assert REWARDS["progress"].time == 0.0 and REWARDS["time"].time == 10.0


def test_weights_override_their_preset_and_bad_ones_name_the_keyword():
    env = gym.make(RAMP, reward="progress", time_weight=2.0)
    assert env.unwrapped.weights == RewardWeights(time=2.0)
    env.close()
    with pytest.raises(ValueError, match="reward: 'fast' is not one of time, progress"):
        gym.make(RAMP, reward="fast")
    with pytest.raises(ValueError, match="time_weight"):
        gym.make(RAMP, time_weight=-1.0)
    with pytest.raises(ValueError, match="time_weight"):
        gym.make(RAMP, time_weight="10")


def test_cost_is_collision_safety_disc_and_off_road_on_true_states():
    """Seed 2 of the ramp: the unfiltered full-speed ego enters s1's disc, then hits it."""
    env = gym.make(RAMP)
    env.reset(seed=2)
    sim = env.unwrapped.sim
    total, discs = 0.0, 0
    while True:
        *_, terminated, truncated, info = env.step(FULL_SPEED)
        terms = info["cost_terms"]
        assert set(terms) == set(COST_TERMS)
        assert info["cost"] == sum(terms.values())
        ego, s1 = sim.agents["ego"].state, sim.agents["s1"]
        inside = math.hypot(ego.x - s1.state.x, ego.y - s1.state.y) < s1.radius
        assert terms["safety_disc"] == float(inside)
        assert terms["collision"] == float(info["collision"]["step"])
        assert terms["off_road"] == float(info["off_road"])
        discs += inside
        total += info["cost"]
        assert info["episode_cost"] == total
        if terminated or truncated:
            break
    assert info["collision"]["step"] and terms["collision"] == 1.0
    assert discs >= 2 and info["episode_cost"] >= 3.0  # the disc before the contact, and it
    env.close()


def test_a_safe_episode_costs_nothing():
    env = gym.make(RAMP, **NOMINAL_S1)
    *_, info = _constant(env, 1, 12.5)
    assert info["is_success"] and info["episode_cost"] == 0.0 and info["cost"] == 0.0
    env.close()


def test_the_pettingzoo_env_reports_the_cost_as_the_gymnasium_env_does():
    """One agent (s1 on its cbf_qp), seed 2 at full speed: the same costs, step for step."""
    gym_env = gym.make(RAMP)
    expected = [s[4] for s in run_episode(gym_env, 2, lambda k: FULL_SPEED)[1:]]
    gym_env.close()
    env = parallel_env("ramp_merge", agents=["ego"])
    env.reset(seed=2)
    got = []
    while env.agents:
        got.append(env.step({"ego": FULL_SPEED})[4]["ego"])
    env.close()
    keys = ("cost", "cost_terms", "episode_cost")
    assert [{k: i[k] for k in keys} for i in got] == [{k: i[k] for k in keys} for i in expected]
    assert got[-1]["cost_terms"]["collision"] == 1.0 and got[-1]["episode_cost"] >= 3.0
