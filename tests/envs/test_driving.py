"""Claims about the Gymnasium environment :class:`bullet_cbf.envs.driving.ScenarioEnv`.

* gymnasium's and SB3's ``check_env`` pass on every registered id with *default
  arguments*, with no display and no warning at all (every warning is an error
  here; the one exception is gymnasium's notice that a wrapped env is wrapped);
  ``human`` is declared only where a display opens;
* ``reset(seed=s)`` twice + the same actions ⇒ byte-identical observations;
* a random policy runs 1000 steps on each id, every observation in the space;
* the action box is [−1, 1] for every action type and maps as documented;
* reward terms, termination and truncation, ``is_success``, the one ``collision``
  record, rendering (also under RecordVideo) and ``close()`` do what the docstrings
  say.

The observation's encoding, the config/options and the safety filter have their own
test modules (``test_envs_encoding``, ``test_envs_config``, ``test_envs_safety``).
"""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
import tomllib
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from episodes import FULL_SPEED, run_episode
from gymnasium.utils.env_checker import check_env

import bullet_cbf  # noqa: F401  (registers the ids)
from bullet_cbf import scenario as scenario_mod
from bullet_cbf.envs import ENV_IDS, CbfSafetyFilter, ScenarioEnv
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.scenario import ScenarioError, shipped_names

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]

CASES = {
    "bullet_cbf/RampMerge-v0": {},
    "bullet_cbf/Roundabout-v0": {},
    "bullet_cbf/RampMergeCautious-v0": {},
    "bullet_cbf/Scenario-v0": {"scenario": str(SCENARIOS_DIR / "ramp_merge.toml")},
}
"""Every registered id with the kwargs it is made with here."""


@pytest.fixture
def headless(monkeypatch):
    """No display, whatever the machine has."""
    monkeypatch.delenv("DISPLAY", raising=False)


# -- registration and the checkers -------------------------------------------------------


def test_every_registered_id_is_tested_and_import_stays_light():
    ours = {k for k in gym.registry if k.startswith("bullet_cbf/")}
    assert ours == set(ENV_IDS) == set(CASES)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for first in ("gymnasium, bullet_cbf", "bullet_cbf, gymnasium"):  # either order registers
        code = (
            f"import sys; import {first}; "
            "print(' '.join(sorted(k for k in gymnasium.registry if k.startswith('bullet_cbf/'))));"
            "print('pybullet' in sys.modules, 'casadi' in sys.modules, 'pettingzoo' in sys.modules)"
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
        )
        ids, heavy = out.stdout.strip().splitlines()
        assert ids.split() == sorted(ENV_IDS), first  # registered by `import bullet_cbf` alone
        assert heavy == "False False False"  # registering does not import the simulator
    # and `import bullet_cbf` alone does not import gymnasium (a batch worker never uses it)
    code = "import sys, bullet_cbf; print('gymnasium' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        *((k, v) for k, v in sorted(CASES.items())),
        ("bullet_cbf/RampMerge-v0", {"action": "accel"}),
        ("bullet_cbf/RampMerge-v0", {"normalize": False}),
    ],
    ids=[*sorted(CASES), "RampMerge-v0-accel", "RampMerge-v0-raw"],
)
def test_gymnasium_and_sb3_checkers_pass_headless_with_default_arguments(env_id, kwargs, headless):
    """check_env(env) with its defaults remakes the env in every declared render mode
    and checks close(): on a headless machine "human" must not be declared."""
    env = gym.make(env_id, **kwargs)
    assert env.unwrapped.metadata["render_modes"] == ["rgb_array"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
        direct = ScenarioEnv(kwargs.get("scenario", env.unwrapped.spec.kwargs["scenario"]))
        check_env(direct)  # constructed without gymnasium.make: it has a spec all the same
        direct.close()
        sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
        sb3.check_env(env)
        sb3.check_env(CbfSafetyFilter(gym.make(env_id, **kwargs)))
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(env)
        check_env(CbfSafetyFilter(gym.make(env_id, **kwargs)))
        # barrier="brake" too, and the cost is in the step info the checkers saw
        sb3.check_env(CbfSafetyFilter(gym.make(env_id, **kwargs), barrier="brake"))
    env.reset(seed=0)
    info = env.step(env.action_space.sample())[4]
    assert {"cost", "cost_terms", "episode_cost"} <= set(info)
    env.close()


def test_human_is_declared_only_where_a_display_opens(monkeypatch):
    from bullet_cbf.envs import driven

    monkeypatch.setattr(driven, "display_available", lambda: True)
    assert ScenarioEnv("ramp_merge").metadata["render_modes"] == ["rgb_array", "human"]
    monkeypatch.setattr(driven, "display_available", lambda: False)
    assert ScenarioEnv("ramp_merge").metadata["render_modes"] == ["rgb_array"]
    # the class keeps both, so that gymnasium.make(render_mode="human") reaches the
    # constructor, which says clearly why it cannot open (next test)
    assert ScenarioEnv.metadata["render_modes"] == ["human", "rgb_array"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the guard is for X11")
def test_human_mode_without_a_display_is_a_clear_error(headless):
    with pytest.raises(RuntimeError, match="needs a display"):
        gym.make("bullet_cbf/RampMerge-v0", render_mode="human")


# -- seeding -------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["bullet_cbf/RampMerge-v0", "bullet_cbf/Roundabout-v0"])
def test_same_seed_same_actions_give_identical_observations(env_id):
    actions = np.random.default_rng(7).uniform(-1.0, 1.0, size=(80, 1)).astype(np.float32)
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
    assert np.all(space.low >= -1) and np.all(space.high <= 1)  # normalised by default
    episodes, ends = 1, {"terminated": 0, "truncated": 0}
    for _ in range(1000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and obs in space
        assert math.isfinite(reward)
        assert info["t"] > 0 and {"reward_terms", "completion_time", "is_success"} <= set(info)
        if terminated or truncated:
            ends["terminated" if terminated else "truncated"] += 1
            obs, info = env.reset()
            assert obs in space
            episodes += 1
    print(env_id, "episodes", episodes, ends)
    assert episodes >= 2  # 1000 ticks = 50 s, longer than any shipped duration
    env.close()


# -- actions -------------------------------------------------------------------------------


def test_every_action_type_is_a_symmetric_unit_box():
    for action in ("speed", "accel"):
        env = gym.make("bullet_cbf/RampMerge-v0", action=action)
        box = env.action_space
        assert box.dtype == np.float32 and box.shape == (1,)
        assert box.low.tolist() == [-1.0] and box.high.tolist() == [1.0]
        env.close()


def test_speed_action_maps_the_box_onto_zero_to_speed_max():
    """−1 stops, 0 is half of speed_max, +1 is speed_max (25 m/s shipped); beyond the box
    clips; speed_to_action is the inverse."""
    env = gym.make("bullet_cbf/RampMerge-v0")
    base = env.unwrapped
    env.reset(seed=1)
    for a, speed in ((-1.0, 0.0), (0.0, 12.5), (0.5, 18.75), (1.0, 25.0), (3.0, 25.0)):
        _, _, _, _, info = env.step(np.array([a], dtype=np.float32))
        assert info["desired_speed"] == pytest.approx(speed)
        if abs(a) <= 1:
            assert base.speed_to_action(speed) == pytest.approx([a])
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


# -- reward, termination, info --------------------------------------------------------------


def test_reward_terms_progress_and_others_deviation():
    # A nominal s1 never deviates from its nominal speed; a cbf_qp s1 reacts to the ego.
    terms = {}
    for s1 in ("nominal", "cbf_qp"):
        ctrl = {} if s1 == "cbf_qp" else {"controllers": {"s1": s1}}
        env = gym.make("bullet_cbf/RampMerge-v0", comfort_weight=0.0, **ctrl)
        steps = run_episode(env, 2, lambda k: FULL_SPEED)
        for (_, _, _, _, before), (_, reward, _, _, info) in itertools.pairwise(steps):
            rt = info["reward_terms"]
            assert reward == sum(rt.values())
            assert rt["progress"] == pytest.approx(info["route_s"] - before["route_s"], abs=1e-12)
            assert rt["comfort"] == 0.0
        terms[s1] = [s[4]["reward_terms"]["deviation"] for s in steps[1:]]
        env.close()
    assert max(abs(x) for x in terms["nominal"]) < 1e-12
    assert min(terms["cbf_qp"]) < -0.1  # s1 slowed by more than 1 m/s for the ego


def test_a_collision_terminates_with_the_penalty_and_one_record():
    """Seed 2 of the ramp: the unfiltered full-speed ego hits s1 (measured, 2.35 s)."""
    env = gym.make("bullet_cbf/RampMerge-v0")
    steps = run_episode(env, 2, lambda k: FULL_SPEED)
    _, reward, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    hit = info["collision"]
    assert hit["step"] and hit["other"] == "s1" and hit["impulse"] > 0
    assert hit["count"] == 1 and hit["total"] >= 1
    assert info["reward_terms"]["collision"] == -100.0
    assert reward == sum(info["reward_terms"].values())
    assert info["completion_time"] is None and info["is_success"] is False
    summary = env.unwrapped.sim.summary()["collisions"]
    assert {(c["a"], c["b"]) for c in summary} == {("ego", "s1")}
    assert not any(s[4]["collision"]["step"] for s in steps[:-1])
    env.close()


def test_reaching_the_goal_terminates_with_success():
    env = gym.make("bullet_cbf/RampMerge-v0", goal_reward=5.0)
    steps = run_episode(env, 1, lambda k: np.array([0.4], dtype=np.float32))  # 17.5 m/s
    _, _, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    assert info["is_success"] and info["completion_time"] == info["t"]
    assert info["reward_terms"]["goal"] == 5.0
    assert not any(s[4]["is_success"] for s in steps[:-1])
    ego = env.unwrapped.sim.agents["ego"]
    assert ego.s >= ego.goal_s()
    env.close()


def test_truncation_at_the_duration():
    env = gym.make("bullet_cbf/Roundabout-v0", duration=0.5)
    steps = run_episode(env, 0, lambda k: np.array([-0.2], dtype=np.float32))
    assert len(steps) - 1 == 10  # 0.5 s / 0.05 s
    _, _, terminated, truncated, info = steps[-1]
    assert truncated and not terminated and info["t"] == pytest.approx(0.5)
    assert not info["is_success"]
    assert all(not s[3] for s in steps[:-1])
    env.close()


def test_stepping_past_the_end_of_an_episode_raises_like_the_pettingzoo_env():
    env = gym.make("bullet_cbf/Roundabout-v0", duration=0.2)
    env.reset(seed=0)
    for _ in range(4):
        *_, terminated, truncated, _ = env.step(np.array([0.0], dtype=np.float32))
    assert truncated and not terminated
    with pytest.raises(gym.error.ResetNeeded, match="the episode has ended"):
        env.step(np.array([0.0], dtype=np.float32))
    env.reset(seed=1)  # and a reset starts the next one
    env.step(np.array([0.0], dtype=np.float32))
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
    steps = run_episode(env, 1, lambda k: np.array([0.6], dtype=np.float32))
    control = [(round(s[4]["t"], 2), s[4]["agent_in_control"]) for s in steps[1:]]
    assert all(flag == (t <= 0.5 + 1e-9) for t, flag in control), control
    _, _, terminated, truncated, info = steps[-1]
    assert truncated and not terminated and info["t"] == pytest.approx(1.0)
    assert info["stop_reason"] is not None
    assert all("safety_filter" in s[4] for s in steps[1:])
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


def test_record_video_writes_an_episode(tmp_path, headless):
    pytest.importorskip("moviepy")
    env = gym.make(
        "bullet_cbf/RampMerge-v0", render_mode="rgb_array", render_size=128, duration=1.0
    )
    folder = tmp_path / "videos"
    env = gym.wrappers.RecordVideo(env, str(folder), episode_trigger=lambda k: True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # moviepy's own imports
        run_episode(env, 0, lambda k: FULL_SPEED)
        env.close()
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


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


def _clients() -> int:
    return sum(p.getConnectionInfo(i)["isConnected"] for i in range(256))


def test_no_client_leaks_from_50_dropped_envs_or_failed_constructions(tmp_path):
    """Envs dropped without close() (the gymnasium wrapper, the bare env and the PettingZoo
    env) release their pybullet clients, and so does every env that fails to start."""
    pytest.importorskip("pettingzoo")
    from bullet_cbf.envs import parallel_env

    before = _clients()
    for k in range(50):
        if k % 3 == 0:
            env = gym.make("bullet_cbf/RampMerge-v0")
            env.reset(seed=k)
        elif k % 3 == 1:
            env = ScenarioEnv("ramp_merge")
            env.reset(seed=k)
        else:
            env = parallel_env("ramp_merge")
            env.reset(seed=k)
        del env
    assert _clients() == before
    raises = tmp_path / "raises.py"
    raises.write_text(
        "class InReset:\n    def reset(self):\n        raise RuntimeError('no')\n"
        "    def act(self, obs):\n        return 1.0\n"
    )
    for _ in range(5):
        with pytest.raises(ValueError):  # refused when made
            ScenarioEnv("ramp_merge", controllers={"s1": "no_such_controller"})
        env = ScenarioEnv("ramp_merge", controllers={"s1": f"{raises}:InReset"})
        with pytest.raises(ValueError, match=r"InReset\.reset: RuntimeError: no"):
            env.reset(seed=0)  # the simulation failed to start: its world is released
        del env
    assert _clients() == before


def test_sizes_are_bounded_before_anything_is_allocated():
    import time

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="render_size <= 4096"):
        ScenarioEnv("ramp_merge", render_size=10**6)
    with pytest.raises(ValueError, match=r"neighbours: must be from 0 to 100 \(got 1000000000\)"):
        ScenarioEnv("ramp_merge", neighbours=10**9)
    assert time.perf_counter() - t0 < 5.0


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="scenario") as err:
        gym.make("bullet_cbf/Scenario-v0")
    for name in shipped_names():  # every shipped scenario is named
        assert name in str(err.value)
    with pytest.raises(ScenarioError, match="no such scenario"):
        gym.make("bullet_cbf/Scenario-v0", scenario="nowhere")
    with pytest.raises(ValueError, match="controllers: 'ego' is driven by the agent"):
        gym.make("bullet_cbf/RampMerge-v0", controllers={"ego": "cbf_qp"})
    with pytest.raises(ScenarioError, match="no vehicle 's9'"):
        gym.make("bullet_cbf/RampMerge-v0", controllers={"s9": "cbf_qp"})
    with pytest.raises(ValueError, match="action"):
        gym.make("bullet_cbf/RampMerge-v0", action="jerk")
    with pytest.raises(ValueError, match="comfort_weight"):
        gym.make("bullet_cbf/RampMerge-v0", comfort_weight=-1.0)
    with pytest.raises(ValueError, match="collision_penalty"):
        gym.make("bullet_cbf/RampMerge-v0", collision_penalty=math.inf)
    env = gym.make("bullet_cbf/RampMerge-v0", disable_env_checker=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    env.close()
    with pytest.raises(TypeError, match="bullet_cbf env"):
        CbfSafetyFilter(gym.make("CartPole-v1"))
