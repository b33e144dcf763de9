"""Claims about the Gymnasium environments and the CBF safety filter (:mod:`bullet_cbf.envs`).

* gymnasium's ``check_env`` passes on every registered id, with no warning at all
  (every warning is an error here; the one exception is gymnasium's notice that a
  *made* env is wrapped, which is about the wrappers, not the env);
* ``reset(seed=s)`` twice + the same actions ⇒ byte-identical observations;
* a random policy runs 1000 steps on each id, every observation in the space;
* with the safety filter an always-full-speed ego never collides on the ramp over
  10 seeds, while the same policy without it collides;
* the filter reads only the ego's observation (its trackers' estimates);
* reward terms, termination and truncation, the observation layout, rendering,
  and ``close()`` do what the docstrings say.

Rendering in "human" mode needs a display (pybullet's GUI exits the process without
one), so the render part of ``check_env`` is replayed here for the other modes.
"""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
import tomllib
import warnings
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker
from observations import make_obs

import bullet_cbf  # noqa: F401  (registers the ids)
from bullet_cbf import scenario as scenario_mod
from bullet_cbf.envs import ENV_IDS, CbfSafetyFilter, ScenarioEnv
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.qp import observation_rows, padded_alpha, solve_closed_form
from bullet_cbf.scenario import ScenarioError
from bullet_cbf.sim import Simulation

ROOT = Path(__file__).resolve().parents[1]

CASES = {
    "bullet_cbf/RampMerge-v0": {},
    "bullet_cbf/Roundabout-v0": {},
    "bullet_cbf/Scenario-v0": {"scenario": str(SCENARIOS_DIR / "ramp_merge.toml")},
}
"""Every registered id with the kwargs it is made with here."""

FULL_SPEED = np.array([1.0], dtype=np.float32)
"""The aggressive policy: always the top of the speed range."""

R_SAFE = scenario_mod.load("ramp_merge").spec.defaults.safety_radius
"""The ramp's safety radius [m]."""


def ego_behind_ramp():
    """The shipped ramp with the ego drawn 46–54 m before the merge (s1 stays at 38–46 m).

    On the shipped ramp both cars are drawn 38–46 m out, and a near-level draw
    (seed 0: 41.4 / 40.4 m) is a conflict no ego can resolve safely: the ego's
    CBF-QP brakes (feasible, 8 m/s²) while s1's own CBF-QP, wanting more than
    speed_max to pass, turns infeasible and emergency-brakes beside it; they touch
    at t = 1.4 s with the filter, and equally with the scenario's own ``cbf_qp`` or
    ``impact_aware`` ego (same trajectory: the filter binds from the first tick).
    Here the ego always starts behind (h > 0 at spawn, checked) and must yield.
    """
    data = tomllib.loads((SCENARIOS_DIR / "ramp_merge.toml").read_text())
    data["vehicles"][0]["start"] = {"distance_to_merge": [46.0, 54.0]}
    return scenario_mod.from_dict(data, "ramp_merge(ego 46-54 m)")


def run_episode(env: gym.Env, seed: int, policy: Callable[[int], np.ndarray]) -> list[tuple]:
    """Steps of one episode (obs, reward, terminated, truncated, info), reset included."""
    obs, info = env.reset(seed=seed)
    steps = [(obs, 0.0, False, False, info)]
    k = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(k))
        steps.append((obs, reward, terminated, truncated, info))
        k += 1
        if terminated or truncated:
            return steps


# -- registration and the gymnasium checker --------------------------------------------


def test_every_registered_id_is_tested_and_import_stays_light():
    ours = {k for k in gym.registry if k.startswith("bullet_cbf/")}
    assert ours == set(ENV_IDS) == set(CASES)
    code = (
        "import sys, gymnasium, bullet_cbf; "
        "print(' '.join(sorted(k for k in gymnasium.registry if k.startswith('bullet_cbf/')))); "
        "print('pybullet' in sys.modules, 'casadi' in sys.modules)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    ids, heavy = out.stdout.strip().splitlines()
    assert ids.split() == sorted(ENV_IDS)  # registered by `import bullet_cbf` alone
    assert heavy == "False False"  # registering does not import the simulator


def _check_renders(env: gym.Env) -> None:
    """check_env's render section, minus "human" (it needs a display)."""
    if env.render_mode is not None:
        env_render_passive_checker(env)
    for mode in env.metadata["render_modes"]:
        if mode == "human":
            continue
        other = env.spec.make(render_mode=mode)
        other.reset()
        env_render_passive_checker(other)
        other.close()


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        *((k, v) for k, v in sorted(CASES.items())),
        ("bullet_cbf/RampMerge-v0", {"action": "accel"}),
        ("bullet_cbf/Scenario-v0", {"scenario": ego_behind_ramp(), "neighbours": 2}),
    ],
    ids=[*sorted(CASES), "RampMerge-v0-accel", "Scenario-v0-object"],
)
def test_check_env_passes_without_warnings(env_id, kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(env_id, render_mode="rgb_array", **kwargs)
        check_env(env.unwrapped, skip_render_check=True)
        _check_renders(env.unwrapped)
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(env, skip_render_check=True)
        filtered = CbfSafetyFilter(gym.make(env_id, **kwargs))
        check_env(filtered, skip_render_check=True)
        env.close()
        filtered.close()


# -- seeding -------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["bullet_cbf/RampMerge-v0", "bullet_cbf/Roundabout-v0"])
def test_same_seed_same_actions_give_identical_observations(env_id):
    actions = np.random.default_rng(7).uniform(0.0, 1.0, size=(80, 1)).astype(np.float32)
    first, second = gym.make(env_id), gym.make(env_id)

    def rollout(env, seed):
        obs, _ = env.reset(seed=seed)
        out = [obs.tobytes()]
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a)
            out.append((obs.tobytes(), reward, terminated, truncated, info))
            if terminated or truncated:
                break
        return out

    a = rollout(first, 11)
    rollout(first, 12)  # something else in between
    b = rollout(first, 11)
    c = rollout(second, 11)  # a fresh env (its own pybullet client)
    assert len(a) > 20
    assert a == b == c
    assert rollout(first, 12)[1:] != a[1:]
    first.close()
    second.close()


# -- random policy ---------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", sorted(CASES))
def test_random_policy_1000_steps(env_id):
    env = gym.make(env_id, **CASES[env_id])
    env.action_space.seed(5)
    obs, info = env.reset(seed=5)
    space = env.observation_space
    episodes, ends = 1, {"terminated": 0, "truncated": 0}
    for _ in range(1000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and obs in space
        assert math.isfinite(reward)
        assert info["t"] > 0 and {"reward_terms", "completion_time"} <= set(info)
        if terminated or truncated:
            ends["terminated" if terminated else "truncated"] += 1
            obs, info = env.reset()
            assert obs in space
            episodes += 1
    print(env_id, "episodes", episodes, ends)
    assert episodes >= 2  # 1000 ticks = 50 s, longer than any shipped duration
    env.close()


# -- the safety filter ---------------------------------------------------------------------


def _aggressive_runs(filtered: bool, seeds=range(10)) -> list[dict]:
    out = []
    sc = ego_behind_ramp()
    for seed in seeds:
        env = ScenarioEnv(sc)
        if filtered:
            env = CbfSafetyFilter(env)
        steps = run_episode(env, seed, lambda k: FULL_SPEED)
        last = steps[-1][4]
        out.append(
            {
                "seed": seed,
                # the reset's ego_min_distance is the true spawn distance to s1
                "h0": (steps[0][4]["ego_min_distance"] / R_SAFE) ** 2 - 1,
                "ego_collisions": last["ego_collisions"],
                "completion_time": last["completion_time"],
                "t": last["t"],
                "min_distance": last["ego_min_distance"],
                "reports": [s[4].get("safety_filter") for s in steps[1:]],
                "steps": steps,
            }
        )
        env.close()
    return out


@pytest.fixture(scope="module")
def aggressive():
    return {"filter": _aggressive_runs(True), "none": _aggressive_runs(False)}


def test_safety_filter_prevents_every_collision_on_the_ramp(aggressive):
    """Measured (seeds 0–9): with the filter 0/10 collisions, every ego at its goal in
    3.3–3.7 s, min distance ≥ 6.7 m (> R_safe = 6 m), no infeasible tick for either car;
    without it 10/10 collide, 1.3–2.5 s in."""
    with_filter, without = aggressive["filter"], aggressive["none"]
    for run in with_filter + without:
        assert run["h0"] > 0, run["seed"]  # the CBF's precondition: a safe start
    summary = [(r["seed"], r["ego_collisions"], r["completion_time"]) for r in with_filter]
    print("filter:", summary)
    print("none:", [(r["seed"], r["ego_collisions"], r["t"]) for r in without])
    assert all(r["ego_collisions"] == 0 for r in with_filter), summary
    assert all(r["completion_time"] is not None for r in with_filter), summary
    assert sum(r["ego_collisions"] > 0 for r in without) >= 1
    for run in with_filter:
        reports = run["reports"]
        assert all(set(rep) >= {"modified", "delta", "infeasible"} for rep in reports)
        # full speed requested: the filter can only slow the ego, and it must have
        assert all(rep["delta"] <= 1e-9 for rep in reports)
        assert any(rep["modified"] for rep in reports)
        for rep in reports:
            assert rep["modified"] == (rep["infeasible"] or rep["delta"] < -1e-6)
            assert rep["delta"] == pytest.approx(rep["speed"] - rep["requested"], abs=1e-12)


def test_collision_terminates_with_the_penalty(aggressive):
    crashed = [r for r in aggressive["none"] if r["ego_collisions"]]
    for run in crashed:
        _, reward, terminated, truncated, info = run["steps"][-1]
        assert terminated and not truncated and info["collision"]
        assert info["reward_terms"]["collision"] == -100.0
        assert reward == sum(info["reward_terms"].values())
        assert info["completion_time"] is None
    for run in aggressive["filter"]:  # ... and reaching the goal terminates too
        _, _, terminated, truncated, info = run["steps"][-1]
        assert terminated and not truncated and info["completion_time"] == info["t"]


def test_safety_filter_on_the_shipped_ramp_prevents_every_collision():
    """RampMerge-v0 itself, seeds 0–9: a filtered full-speed ego never collides, while the
    unfiltered full-speed ego does on some seeds (the filter is what makes it safe).

    Measured: unfiltered 4/10 collide (seeds 1, 2, 7, 8); filtered 0/10; the scenario's own
    ``cbf_qp`` ego 0/10.  (Before the ramp's 25°/50 m taper, seed 0 started the cars
    level 8.4 m apart and both CBF-QPs went infeasible: see :func:`ego_behind_ramp`.)"""
    sc = scenario_mod.load("ramp_merge")
    filtered, unfiltered, reference = set(), set(), set()
    for seed in range(10):
        for wrap, hits in ((True, filtered), (False, unfiltered)):
            env = gym.make("bullet_cbf/RampMerge-v0")
            env = CbfSafetyFilter(env) if wrap else env
            if run_episode(env, seed, lambda k: FULL_SPEED)[-1][4]["ego_collisions"]:
                hits.add(seed)
            env.close()
        with Simulation(sc, seed=seed, controllers={"ego": "cbf_qp"}) as sim:
            ego = sim.agents["ego"]
            done = False
            while ego.completed is None and not sim.collisions and not done:
                done = sim.step().done
            if any("ego" in (c["a"], c["b"]) for c in sim.collisions):
                reference.add(seed)
    print(
        "filtered", sorted(filtered), "unfiltered", sorted(unfiltered), "cbf_qp", sorted(reference)
    )
    assert not filtered, filtered
    assert filtered <= reference
    assert unfiltered - reference  # the policy alone collides where the CBF-QP does not


def test_filter_is_the_cbf_qp_on_the_observation_alone():
    """certify_action needs nothing but an Observation: no simulation is running here."""
    flt = CbfSafetyFilter(gym.make("bullet_cbf/RampMerge-v0"))
    # nobody around: the action passes untouched, exactly
    speed, rep = flt.certify_action(make_obs(others={}, radius=R_SAFE), 23.0)
    assert speed == 23.0 and rep == {**rep, "modified": False, "delta": 0.0, "infeasible": False}
    # a slower car 8 m ahead: the speed is capped at the QP's answer
    obs = make_obs(others={"lead": ((8.0, 0.0), (10.0, 0.0))}, radius=R_SAFE)
    speed, rep = flt.certify_action(obs, 25.0)
    _, a, c = observation_rows(obs, padded_alpha(obs.alpha))
    exact = solve_closed_form(2.0, -50.0, a, c, 0.0, 25.0)
    assert exact.feasible and speed == pytest.approx(exact.x, abs=1e-9) and speed < 25.0
    assert rep["modified"] and rep["active"] == "lead"
    assert rep["delta"] == pytest.approx(speed - 25.0)
    # squeezed between a stopped car ahead and a fast one behind, both inside R_safe:
    # no speed is safe → emergency brake
    obs = make_obs(
        others={"front": ((3.0, 0.0), (0.0, 0.0)), "back": ((-3.0, 0.0), (30.0, 0.0))},
        radius=R_SAFE,
    )
    speed, rep = flt.certify_action(obs, 20.0)
    assert rep["infeasible"] and rep["modified"] and speed == 0.0 and rep["delta"] == -20.0
    flt.close()


def test_filter_sees_the_ego_estimates_not_the_truth():
    env = CbfSafetyFilter(gym.make("bullet_cbf/RampMerge-v0"))
    seen = []
    certify = env.certify_action

    def spy(obs, speed):
        sim = env.unwrapped.sim
        seen.append(obs.others is sim.estimates["ego"] and obs.vehicle == "ego")
        # estimates are noisy: never equal to the true positions
        for k, est in obs.others.items():
            st = sim.agents[k].state
            seen.append(not np.array_equal(est.position, [st.x, st.y]))
        return certify(obs, speed)

    env.certify_action = spy
    run_episode(env, 3, lambda k: FULL_SPEED)
    assert len(seen) > 20 and all(seen)
    env.close()


# -- reward, truncation, actions ---------------------------------------------------------


def test_reward_terms_progress_and_others_deviation():
    # A nominal s1 never deviates from its nominal speed; a cbf_qp s1 reacts to the ego
    # beside it (seed 0: the level start, where it emergency-brakes for 17 ticks).
    terms = {}
    for s1 in ("nominal", "cbf_qp"):
        ctrl = {} if s1 == "cbf_qp" else {"controllers": {"s1": s1}}
        env = gym.make("bullet_cbf/RampMerge-v0", comfort_weight=0.0, **ctrl)
        steps = run_episode(env, 0, lambda k: FULL_SPEED)
        for (_, _, _, _, before), (_, reward, _, _, info) in itertools.pairwise(steps):
            rt = info["reward_terms"]
            assert reward == sum(rt.values())
            assert rt["progress"] == pytest.approx(info["route_s"] - before["route_s"], abs=1e-12)
            assert rt["comfort"] == 0.0
        terms[s1] = [s[4]["reward_terms"]["deviation"] for s in steps[1:]]
        env.close()
    assert max(abs(x) for x in terms["nominal"]) < 1e-12
    assert min(terms["cbf_qp"]) == pytest.approx(-0.1 * 20.0)  # braking to 0 from 20 m/s


def test_truncation_at_the_duration():
    env = gym.make("bullet_cbf/Roundabout-v0", duration=0.5)
    steps = run_episode(env, 0, lambda k: np.array([0.4], dtype=np.float32))
    assert len(steps) - 1 == 10  # 0.5 s / 0.05 s
    _, _, terminated, truncated, info = steps[-1]
    assert truncated and not terminated and info["t"] == pytest.approx(0.5)
    assert all(not s[3] for s in steps[:-1])
    env.close()


def test_accel_action_integrates_the_desired_speed():
    env = gym.make("bullet_cbf/RampMerge-v0", action="accel")
    decel, accel = env.unwrapped.accel_range
    _, info = env.reset(seed=1)
    v = info["desired_speed"]
    for _ in range(5):
        _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
        v = min(v + accel * 0.05, 25.0)
        assert info["desired_speed"] == pytest.approx(v)
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([-0.5], dtype=np.float32))
        v += 0.5 * decel * 0.05
        assert info["desired_speed"] == pytest.approx(v)
    assert (decel, accel) == (-8.0, 3.0)  # LowLevelParams' limits
    env.close()


def test_scripted_events_take_the_ego_and_end_the_episode():
    """A scripted set_speed on the ego overrides the agent (info says so) and a scripted
    end_trial truncates the episode; the filter keeps reporting throughout."""
    data = tomllib.loads((SCENARIOS_DIR / "ramp_merge.toml").read_text())
    data["events"] = [
        {
            "trigger": {"type": "time", "at": 0.5},
            "action": {"type": "set_speed", "vehicle": "ego", "speed": 5.0},
        },
        {"trigger": {"type": "time", "at": 1.0}, "action": {"type": "end_trial"}},
    ]
    env = CbfSafetyFilter(ScenarioEnv(scenario_mod.from_dict(data, "ramp_merge+events")))
    steps = run_episode(env, 1, lambda k: np.array([0.8], dtype=np.float32))
    control = [(round(s[4]["t"], 2), s[4]["agent_in_control"]) for s in steps[1:]]
    assert all(flag == (t <= 0.5 + 1e-9) for t, flag in control), control
    _, _, terminated, truncated, info = steps[-1]
    assert truncated and not terminated and info["t"] == pytest.approx(1.0)
    assert info["stop_reason"] is not None
    assert all("safety_filter" in s[4] for s in steps[1:])
    env.close()


# -- observation ----------------------------------------------------------------------------


def test_observation_layout_and_content():
    env = gym.make("bullet_cbf/Roundabout-v0", neighbours=3)
    base = env.unwrapped
    lay = base.layout
    assert [lay[k] for k in ("ego", "neighbours", "mask", "learned", "cms")] == [
        slice(0, 5),
        slice(5, 23),
        slice(23, 26),
        slice(26, 30),
        slice(30, 33),
    ]
    assert env.observation_space.shape == (9 + 8 * 3,)
    obs, info = env.reset(seed=4)
    assert not obs[lay["mask"]].any()  # no estimates before the first tick
    counts = set()
    for _ in range(120):
        obs, _, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
        sim = base.sim
        ego = sim.agents["ego"]
        est = sim.estimates["ego"]
        n = min(3, len(est))
        counts.add(len(est))
        mask = obs[lay["mask"]]
        assert mask.tolist() == [1.0] * n + [0.0] * (3 - n)
        nb = obs[lay["neighbours"]].reshape(3, 6)
        assert not nb[n:].any() and not obs[lay["cms"]][n:].any()  # zero padding
        # the n nearest estimates (predicted one tick on), in order, in the ego frame
        me = np.array([ego.state.x, ego.state.y])
        rel = {k: e.position + e.velocity * sim.dt - me for k, e in est.items()}
        nearest = sorted(rel, key=lambda k: float(np.hypot(*rel[k])))[:n]
        heading = np.array([math.cos(ego.state.yaw), math.sin(ego.state.yaw)])
        for i, k in enumerate(nearest):
            assert math.hypot(nb[i, 0], nb[i, 1]) == pytest.approx(np.hypot(*rel[k]), abs=1e-3)
            assert nb[i, 0] == pytest.approx(heading @ rel[k], abs=1e-3)  # x: ahead along yaw
            assert nb[i, 5] == float(k == "s5")  # the learner's target is flagged
        e5 = obs[lay["ego"]]
        assert e5[0] == pytest.approx(ego.state.speed, abs=1e-4)
        assert e5[1] == pytest.approx(info["distance_to_merge"], abs=1e-3)
        assert e5[2] == pytest.approx(ego.s / ego.route.length, abs=1e-6)
        learned = obs[lay["learned"]]
        la = sim.learned["s5"]
        assert learned[:2].tolist() == pytest.approx(la.alpha[:2].tolist(), abs=1e-6)
        assert learned[2] == float(la.samples > 0)
        if terminated or truncated:
            break
    assert max(counts) > 3  # more estimates than slots happened: only the nearest kept
    env.close()


# -- rendering, closing, errors -------------------------------------------------------------


def test_rgb_array_frame_is_centred_on_the_ego():
    env = gym.make("bullet_cbf/RampMerge-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    centre = frame[170:230, 170:230].astype(int)  # ±6 m around the ego
    blue = (centre[..., 2] > 180) & (centre[..., 0] < 90)  # the ego's colour
    assert blue.sum() > 20
    env.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the guard is for X11")
def test_human_mode_without_a_display_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        gym.make("bullet_cbf/RampMerge-v0", render_mode="human")


def test_close_releases_the_pybullet_client():
    env = gym.make("bullet_cbf/RampMerge-v0")
    env.reset(seed=0)
    client = env.unwrapped.client
    assert p.getConnectionInfo(physicsClientId=client)["isConnected"] == 1
    env.close()
    assert p.getConnectionInfo(physicsClientId=client)["isConnected"] == 0
    assert env.unwrapped.client is None
    env.close()  # twice is fine
    obs, _ = env.reset(seed=0)  # and the env can start again
    assert obs in env.observation_space
    env.close()


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="scenario"):
        gym.make("bullet_cbf/Scenario-v0")
    with pytest.raises(ScenarioError, match="no such scenario"):
        gym.make("bullet_cbf/Scenario-v0", scenario="nowhere")
    with pytest.raises(ValueError, match="controllers: 'ego' is the ego"):
        gym.make("bullet_cbf/RampMerge-v0", controllers={"ego": "cbf_qp"})
    with pytest.raises(ScenarioError, match="no vehicle 's9'"):
        gym.make("bullet_cbf/RampMerge-v0", controllers={"s9": "cbf_qp"})
    with pytest.raises(ValueError, match="action"):
        gym.make("bullet_cbf/RampMerge-v0", action="jerk")
    with pytest.raises(ValueError, match="comfort_weight"):
        gym.make("bullet_cbf/RampMerge-v0", comfort_weight=-1.0)
    env = gym.make("bullet_cbf/RampMerge-v0", disable_env_checker=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    env.close()
    with pytest.raises(TypeError, match="bullet_cbf env"):
        CbfSafetyFilter(gym.make("CartPole-v1"))
