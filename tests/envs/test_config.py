"""Claims about ``gym.make(id, config={...})`` and ``reset(options={...})`` (:mod:`.config`).

* a config changes what it says and nothing else: α, noise, duration, the others'
  controllers and events reach the simulation;
* a mistake is the scenario schema's ScenarioError, naming the field as a file would;
* reset options hold for that episode only, equal options reuse one validated
  scenario, and options that would change the spaces are refused;
* the filter with nobody around is the bare env, byte for byte (here: a config that
  drops s1).
"""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
from episodes import FULL_SPEED, run_episode

import bullet_cbf  # noqa: F401
from bullet_cbf import scenario
from bullet_cbf.envs import CbfSafetyFilter
from bullet_cbf.envs.config import apply_config
from bullet_cbf.scenario import ScenarioError

RAMP = "bullet_cbf/RampMerge-v0"


def test_config_reaches_the_simulation():
    env = gym.make(
        RAMP,
        config={
            "duration": 3.0,
            "noise": {"position_std": 0.5},
            "vehicles": {"s1": {"alpha": [0.5, 0.02], "controller": "idm"}},
            "events": [{"trigger": {"type": "time", "at": 1.0}, "action": {"type": "end_trial"}}],
        },
    )
    env.reset(seed=0)
    sim = env.unwrapped.sim
    assert sim.duration == 3.0
    assert sim.noise.position_std == 0.5 and sim.noise.motion_std == 1.0  # merged, kept
    assert sim.agents["s1"].alpha.tolist() == [0.5, 0.02]
    assert type(sim.agents["s1"].controller).__name__ == "Idm"
    steps = run_episode(env, 0, lambda k: FULL_SPEED)
    assert steps[-1][3] and steps[-1][4]["t"] == pytest.approx(1.0)  # the event ended it
    env.close()


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"duration": -1.0}, "ramp_merge.toml + config: duration: Input should be greater than 0"),
        ({"duraton": 5.0}, "ramp_merge.toml + config: duraton: unknown key"),
        ({"noise": {"position_std": "big"}}, "noise.position_std: Input should be a valid number"),
        ({"noise": {"colour": 1}}, "noise.colour: unknown key"),
        (
            {"vehicles": {"s1": {"alpha": [-1.0]}}},
            "vehicles[1].alpha[0]: Input should be greater than or equal to 0",
        ),
        ({"vehicles": {"s9": {"alpha": [1.0]}}}, "vehicles.s9: no vehicle 's9' (ego, s1)"),
        ({"vehicles": {"s1": {"controller": "nobody"}}}, "vehicles[1].controller: unknown"),
        ({"vehicles": {"ego": {"controller": "idm"}}}, "vehicles.ego.controller: 'ego' is driven"),
        (
            {"events": [{"trigger": {"type": "time", "at": 1.0}, "action": {"type": "jump"}}]},
            "events[0].action",
        ),
    ],
)
def test_a_bad_config_is_the_schema_error(config, message):
    with pytest.raises(ScenarioError) as err:
        gym.make(RAMP, config=config)
    assert message in str(err.value)


def test_the_same_messages_as_a_scenario_file():
    """The config's error is the file's, with the source named ``<file> + config``."""
    data = scenario.load("ramp_merge").spec.model_dump(mode="json")
    data["vehicles"][1]["alpha"] = [-1.0]
    with pytest.raises(ScenarioError) as from_file:
        scenario.from_dict(data, "ramp_merge.toml")
    with pytest.raises(ScenarioError) as from_config:
        apply_config(scenario.load("ramp_merge"), {"vehicles": {"s1": {"alpha": [-1.0]}}})
    assert str(from_config.value) == str(from_file.value).replace(
        "ramp_merge.toml", "ramp_merge.toml + config"
    )


def test_reset_options_hold_for_one_episode():
    env = gym.make(RAMP)
    base = env.unwrapped
    env.reset(seed=0, options={"duration": 2.0, "vehicles": {"s1": {"alpha": [0.4, 0.01]}}})
    first = base.sim
    assert first.duration == 2.0 and first.agents["s1"].alpha.tolist() == [0.4, 0.01]
    env.reset(seed=0, options={"config": {"duration": 2.0}})  # HighwayEnv's form
    assert base.sim.duration == 2.0 and base.sim.agents["s1"].alpha.tolist() == [3.0, 0.1]
    same = base.sim
    env.reset(seed=1, options={"config": {"duration": 2.0}})
    assert base.sim is same  # equal options: the same validated scenario, one simulation
    env.reset(seed=0)
    assert base.sim.duration == 12.0 and base.sim.agents["s1"].alpha.tolist() == [3.0, 0.1]
    env.close()


def test_reset_options_are_checked_like_a_config():
    env = gym.make(RAMP)
    with pytest.raises(ScenarioError, match=r"ramp_merge.toml \+ options: duraton: unknown key"):
        env.reset(seed=0, options={"duraton": 2.0})
    with pytest.raises(ScenarioError, match="the cars cannot change"):
        data = scenario.load("ramp_merge").spec.model_dump(mode="json")
        env.reset(seed=0, options={"vehicles": data["vehicles"][:1], "learning": {"target": None}})
    with pytest.raises(ScenarioError, match="observation space"):
        env.reset(seed=0, options={"noise": {"range": 80.0}})  # rescales x and y
    with pytest.raises(ScenarioError, match="'ego' is driven"):
        env.reset(seed=0, options={"vehicles": {"ego": {"controller": "idm"}}})
    obs, _ = env.reset(seed=0, options={})  # check_env's call
    assert obs in env.observation_space
    env.close()


def test_filter_without_neighbours_is_the_bare_env_byte_for_byte():
    """A config without s1: the filter never binds, and — because it passes requests
    beyond the command box unchanged (see bullet_cbf.envs.safety) — the filtered run
    is the unfiltered one, observations and rewards alike, under random actions."""
    data = scenario.load("ramp_merge").spec.model_dump(mode="json")
    config = {"vehicles": data["vehicles"][:1], "learning": {"target": None}}
    actions = np.random.default_rng(1).uniform(-1, 1, size=(300, 1)).astype(np.float32)
    runs = []
    for wrap in (False, True):
        env = gym.make(RAMP, config=config)
        env = CbfSafetyFilter(env) if wrap else env
        steps = run_episode(env, 5, lambda k: actions[k])
        runs.append([(s[0].tobytes(), s[1], s[2], s[3]) for s in steps])
        if wrap:
            assert not any(s[4]["safety_filter"]["modified"] for s in steps[1:])
            # ... though the box did differ from the request on most steps
            boxed = 0
            for (*_, before), (*_, info) in itertools.pairwise(steps):
                boxed += abs(info["desired_speed"] - before["speed"]) > 3.5
            assert boxed > 10
        env.close()
    assert runs[0] == runs[1] and len(runs[0]) > 50
