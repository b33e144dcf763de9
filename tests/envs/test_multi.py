"""Claims about the multi-agent env :class:`bullet_cbf.envs.multi.ParallelScenarioEnv`.

* PettingZoo's ``parallel_api_test`` passes on the roundabout with 2 and with all 8
  cars as agents;
* seeding: the same seed and actions give the same observations, bytes and all;
* each agent observes through its own trackers (``sim.estimates[agent]``);
* the agents' cars are driven by their actions, the others by their controllers;
  a done agent's car goes on under the scenario's controller for it;
* rewards are the gymnasium env's terms per agent; with one agent (the ego) the
  parallel env *is* the gymnasium env, step for step.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test

import bullet_cbf  # noqa: F401
from bullet_cbf.envs import CbfSafetyFilter, ParallelScenarioEnv, parallel_env
from bullet_cbf.envs.seats import AgentDriver
from bullet_cbf.scenario import ScenarioError


@pytest.mark.parametrize("agents", [["ego", "s5"], None], ids=["2 agents", "all 8"])
def test_parallel_api_test_on_the_roundabout(agents):
    env = parallel_env("roundabout", agents=agents)
    assert len(env.possible_agents) == (2 if agents else 8)
    # the api test resets with options={"options": 1}: ignored, with a warning
    with pytest.warns(UserWarning, match="'options' is not a scenario field"):
        parallel_api_test(env, num_cycles=1000)
    env.reset(seed=0)
    infos = env.step({a: env.action_space(a).sample() for a in env.agents})[4]
    assert all({"cost", "cost_terms", "episode_cost"} <= set(i) for i in infos.values())
    env.close()


def test_seeding_reproduces_the_observations():
    def rollout(env, seed):
        rng = np.random.default_rng(4)
        obs, _ = env.reset(seed=seed)
        out = [{a: o.tobytes() for a, o in obs.items()}]
        for _ in range(60):
            actions = {a: rng.uniform(-1, 1, 1).astype(np.float32) for a in env.agents}
            obs, rewards, *_ = env.step(actions)
            out.append(({a: o.tobytes() for a, o in obs.items()}, rewards))
            if not env.agents:
                break
        return out

    first = parallel_env("roundabout", agents=["ego", "s1", "s5"])
    second = parallel_env("roundabout", agents=["ego", "s1", "s5"])
    a = rollout(first, 3)
    rollout(first, 4)
    assert a == rollout(first, 3) == rollout(second, 3)
    assert rollout(first, 4) != a
    # reset() without a seed draws trials from the env's generator, seeded once
    first.reset(seed=9)
    draws = [first.reset()[1]["ego"]["seed"] for _ in range(3)]
    second.reset(seed=9)
    assert draws == [second.reset()[1]["ego"]["seed"] for _ in range(3)]
    first.close()
    second.close()


def test_each_agent_observes_through_its_own_trackers():
    env = parallel_env("roundabout", agents=["ego", "s5"], normalize=False, neighbours=2)
    env.reset(seed=1)
    for _ in range(20):
        obs, *_ = env.step({a: np.array([0.0], np.float32) for a in env.agents})
    sim = env.sim
    for agent in ("ego", "s5"):
        names = env.feature_names(agent)
        me = sim.agents[agent].state
        est = sim.estimates[agent]
        rel = {k: e.position + e.velocity * sim.dt - [me.x, me.y] for k, e in est.items()}
        nearest = min(rel, key=lambda k: float(np.hypot(*rel[k])))
        x, y = obs[agent][names.index("x[0]")], obs[agent][names.index("y[0]")]
        assert np.hypot(x, y) == pytest.approx(np.hypot(*rel[nearest]), abs=1e-3)
    # the two agents' trackers are different filters on different measurements
    both = set(sim.estimates["ego"]) & set(sim.estimates["s5"]) - {"ego", "s5"}
    assert both
    k = sorted(both)[0]
    assert not np.array_equal(sim.estimates["ego"][k].position, sim.estimates["s5"][k].position)
    assert "alpha_1" in env.feature_names("ego") and "alpha_1" not in env.feature_names("s5")
    env.close()


def test_agents_drive_and_the_others_keep_their_controllers():
    env = parallel_env("roundabout", agents=["s1", "s5"], config={"duration": 3.0})
    env.reset(seed=0)
    sim = env.sim
    seats = {k for k, a in sim.agents.items() if isinstance(a.controller, AgentDriver)}
    assert seats == {"s1", "s5"}
    assert type(sim.agents["ego"].controller).__name__ == "ImpactAware"
    for _ in range(10):
        _, _, _, _, infos = env.step(
            {"s1": np.array([-1.0], np.float32), "s5": np.array([1.0], np.float32)}
        )
    assert infos["s1"]["desired_speed"] == 0.0 and sim.agents["s1"].cmd == 0.0
    assert infos["s5"]["desired_speed"] == 25.0
    assert sim.agents["s5"].state.speed < sim.agents["s5"].limit + 1.0  # the curve limit
    env.close()


def test_a_done_agent_leaves_and_its_car_goes_on_under_its_controller():
    """s4 is driven at full speed into the roundabout; once it is done (goal or crash)
    it leaves ``agents`` and the scenario's cbf_qp drives its car from the next tick."""
    env = parallel_env("roundabout", agents=["ego", "s4"])
    env.reset(seed=0)
    done_at = None
    while "s4" in env.agents:
        actions = {a: np.array([1.0 if a == "s4" else 0.0], np.float32) for a in env.agents}
        _, _, terms, truncs, infos = env.step(actions)
        if terms.get("s4") or truncs.get("s4"):
            done_at = infos["s4"]["t"]
    assert done_at is not None and "ego" in env.agents
    driver = env.sim.agents["s4"].controller
    assert isinstance(driver, AgentDriver) and type(driver.fallback).__name__ == "CbfQp"
    s_before = env.sim.agents["s4"].s
    env.step({"ego": np.array([0.0], np.float32)})
    assert env.sim.agents["s4"].s > s_before or env.sim.agents["s4"].completed is not None
    with pytest.raises(ValueError, match="not live agents"):
        env.step({"ego": np.array([0.0], np.float32), "s4": np.array([0.0], np.float32)})
    with pytest.raises(ValueError, match="none for"):
        env.step({})
    env.close()


def test_one_agent_is_the_gymnasium_env_step_for_step():
    actions = np.random.default_rng(2).uniform(-1, 1, size=(300, 1)).astype(np.float32)
    single = CbfSafetyFilter(gym.make("bullet_cbf/RampMerge-v0"))
    multi = ParallelScenarioEnv("ramp_merge", agents=["ego"], safety_filter=True)
    a, ia = single.reset(seed=6)
    b, ib = multi.reset(seed=6)
    assert a.tobytes() == b["ego"].tobytes() and ia == ib["ego"]
    for action in actions:
        a, ra, ta, ca, ia = single.step(action)
        b, rb, tb, cb, ib = multi.step({"ego": action})
        assert a.tobytes() == b["ego"].tobytes()
        assert (ra, ta, ca, ia) == (rb["ego"], tb["ego"], cb["ego"], ib["ego"])
        if ta or ca:
            break
    assert not multi.agents
    single.close()
    multi.close()


def test_bad_agents_are_clear_errors():
    with pytest.raises(ScenarioError, match="agents: no vehicle 's9'"):
        parallel_env("roundabout", agents=["s9"])
    with pytest.raises(ScenarioError, match="distinct"):
        parallel_env("roundabout", agents=["s1", "s1"])
    with pytest.raises(ValueError, match="'s1' is driven by the agent"):
        parallel_env("roundabout", agents=["s1"], controllers={"s1": "idm"})
