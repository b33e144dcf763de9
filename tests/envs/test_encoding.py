"""Claims about the observation vector (:mod:`bullet_cbf.envs.encoding`).

* the layout: blocks in order, the K nearest estimates in the ego frame (predicted one
  tick on), the learner's target flagged, zero padding;
* normalised = raw / the documented scale, clipped to the box; the box is [−1, 1];
* no entry is constant by construction: on the ramp (one other car) there is no
  padding slot, no ``is_target`` and no ``cms`` block; a ring car has no
  ``distance_to_merge`` and no curvature limit; every kinematic entry varies over a
  few episodes, and uses a fair share of its range;
* the observation is built from the car's own estimates, never the truth.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import bullet_cbf  # noqa: F401
from bullet_cbf import scenario
from bullet_cbf.envs.encoding import ALPHA_SCALE, COV_TRACE_SCALE, encoder_for

KINEMATIC = ("speed", "distance_to_merge", "progress", "speed_limit", "nominal_speed", "x", "y")
KINEMATIC += ("vx", "vy", "cov_trace", "mask")
"""Entries that move whenever the cars do (learning entries depend on the data)."""


def base_name(name: str) -> str:
    return name.split("[")[0]


def test_layout_and_content_in_raw_units():
    env = gym.make("bullet_cbf/Roundabout-v0", neighbours=3, normalize=False)
    base = env.unwrapped
    lay = base.layout
    nf = 6  # x, y, vx, vy, cov_trace, is_target
    assert [lay[k] for k in ("ego", "neighbours", "mask", "learned", "cms")] == [
        slice(0, 5),
        slice(5, 5 + 3 * nf),
        slice(23, 26),
        slice(26, 30),
        slice(30, 33),
    ]
    assert env.observation_space.shape == (33,) and len(base.feature_names) == 33
    obs, info = env.reset(seed=4)
    assert not obs[lay["mask"]].any()  # no estimates before the first tick
    counts = set()
    for _ in range(120):
        obs, _, terminated, truncated, info = env.step(np.array([0.0], dtype=np.float32))
        sim = base.sim
        ego = sim.agents["ego"]
        est = sim.estimates["ego"]
        n = min(3, len(est))
        counts.add(len(est))
        mask = obs[lay["mask"]]
        assert mask.tolist() == [1.0] * n + [0.0] * (3 - n)
        nb = obs[lay["neighbours"]].reshape(3, nf)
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
            truth = sim.agents[k].state
            assert not np.allclose(rel[k] + me, [truth.x, truth.y], atol=1e-6)  # estimates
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


@pytest.mark.parametrize("env_id", ["bullet_cbf/RampMerge-v0", "bullet_cbf/Roundabout-v0"])
def test_normalised_is_raw_over_the_documented_scale(env_id):
    raw_env, norm_env = gym.make(env_id, normalize=False), gym.make(env_id)
    names = norm_env.unwrapped.feature_names
    assert names == raw_env.unwrapped.feature_names
    sc = norm_env.unwrapped.scenario
    speed_max = sc.spec.defaults.speed_max
    sensing = sc.spec.noise.get("range", 60.0)
    scale = {
        "speed": speed_max,
        "distance_to_merge": 100.0,  # merge_clip
        "progress": 1.0,
        "speed_limit": speed_max,
        "nominal_speed": speed_max,
        "x": sensing,
        "y": sensing,
        "vx": speed_max,
        "vy": speed_max,
        "cov_trace": COV_TRACE_SCALE,
        "alpha_1": ALPHA_SCALE[0],
        "alpha_2": ALPHA_SCALE[1],
    }
    scales = np.array([scale.get(base_name(n), 1.0) for n in names])
    low = norm_env.observation_space.low
    assert set(low.tolist()) <= {-1.0, 0.0} and set(norm_env.observation_space.high) == {1.0}
    actions = np.random.default_rng(3).uniform(-1, 1, size=(60, 1)).astype(np.float32)
    a, _ = raw_env.reset(seed=8)
    b, _ = norm_env.reset(seed=8)
    for action in actions:
        expected = np.clip(a / scales, low, 1.0)
        assert b == pytest.approx(expected, abs=1e-6)
        a, _, done, cut, _ = raw_env.step(action)
        b, *_ = norm_env.step(action)
        if done or cut:
            break
    raw_env.close()
    norm_env.close()


def test_features_that_cannot_change_are_left_out():
    ramp = scenario.load("ramp_merge")
    enc = encoder_for(ramp, "ego")
    # one other car, which is the learner's target: one slot, no flag, no cms block
    assert enc.neighbours == 1 and "cms" not in enc.layout
    assert not any(n.startswith("is_target") for n in enc.names)
    assert {"distance_to_merge", "speed_limit", "nominal_speed"} <= set(enc.names)
    main = encoder_for(ramp, "s1")  # the main lane is straight: no curvature limit
    assert main.names[:2] == ["speed", "distance_to_merge"] and "speed_limit" not in main.names
    assert "learned" not in main.layout  # only the observer learns
    ring = encoder_for(scenario.load("roundabout"), "s5")
    assert ring.names[:2] == ["speed", "progress"]  # no merge point, constant limit
    assert ring.neighbours == 7 and "learned" not in ring.layout
    ego = encoder_for(scenario.load("roundabout"), "ego")
    assert ego.neighbours == 7 and "is_target[6]" in ego.names and "cms[6]" in ego.names
    assert ego.size == 5 + 7 * 6 + 7 + 4 + 7


@pytest.mark.parametrize("env_id", ["bullet_cbf/RampMerge-v0", "bullet_cbf/Roundabout-v0"])
def test_every_kinematic_entry_varies_and_uses_its_range(env_id):
    """Over 4 episodes with random actions.  Measured: every kinematic entry's largest
    |value| ≥ 0.25 (progress on the ramp: the ramp route is 510 m, the episode 90 m of
    it); 0.30–1.0 for the positions, relative velocities and speeds."""
    env = gym.make(env_id)
    env.action_space.seed(0)
    names = env.unwrapped.feature_names
    rows = []
    for episode in range(4):
        obs, _ = env.reset(seed=episode)
        rows.append(obs)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            rows.append(obs)
            done = terminated or truncated
    x = np.array(rows)
    for j, name in enumerate(names):
        if base_name(name) in KINEMATIC:
            assert np.ptp(x[:, j]) > 0.01, name
            assert np.abs(x[:, j]).max() > 0.2, name
    env.close()


def test_multi_agent_observations_have_no_constant_entry():
    pytest.importorskip("pettingzoo")
    from bullet_cbf.envs import parallel_env

    env = parallel_env("roundabout")
    rows = {a: [] for a in env.possible_agents}
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    while env.agents:
        for a, o in obs.items():
            rows[a].append(o)
        obs, *_ = env.step({a: rng.uniform(-1, 1, 1).astype(np.float32) for a in env.agents})
    for a, seen in rows.items():
        x = np.array(seen)
        names = env.feature_names(a)
        # a slot is filled once the car sees that many others (s6 starts 150 m out on
        # its arm, beyond some cars' 100 m range): judge the slots that were used
        used = {i for i in range(7) if x[:, names.index(f"mask[{i}]")].max() > 0}
        assert used, a
        for j, name in enumerate(names):
            slot = int(name.split("[")[1][:-1]) if "[" in name else None
            if base_name(name) in KINEMATIC and (slot is None or slot in used):
                assert np.ptp(x[:, j]) > 0.001, (a, name)
    env.close()
