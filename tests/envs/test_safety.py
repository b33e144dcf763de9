"""Claims about the CBF safety filter (:mod:`bullet_cbf.envs.safety`).

* ``certify_action`` is the ``cbf_qp`` driver's QP on the observation alone; it
  reports ``modified`` exactly when the applied command differs from the request,
  with the reason (``clipped``, ``infeasible_brake``, ``infeasible_least_violation``;
  ``override`` in the ``brake`` form, which is never infeasible);
* a request beyond the hocbf command box is passed unchanged, because to the low
  level it *is* the box's end (same wheel commands, checked on random states);
* the filter reads only the ego's observation (its trackers' estimates);
* with the filter an always-full-speed ego never collides on the ramp while the same
  policy without it does; over ramp trials in which a hand-coded constant speed
  collides unfiltered, the filtered one never does (30 trials in the slow suite);
* in ``action="accel"`` the action is integrated from the command the filter applied
  (full throttle: 0 filtered collisions over seeds 0–29 in the slow suite).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
from episodes import FULL_SPEED, R_SAFE, ego_behind_ramp, run_episode
from observations import make_obs

import bullet_cbf  # noqa: F401
from bullet_cbf import scenario as scenario_mod
from bullet_cbf.cbf import MODEL_ACCEL, MODEL_DECEL, SPEED_LOOP_GAIN, barrier_h
from bullet_cbf.envs import CbfCertifier, CbfSafetyFilter, ScenarioEnv
from bullet_cbf.qp import observation_rows, padded_alpha, solve_closed_form
from bullet_cbf.sim import Simulation
from bullet_cbf.world.lowlevel import LowLevel, LowLevelParams
from bullet_cbf.world.vehicle import CarParams, CarState

RAMP = "bullet_cbf/RampMerge-v0"


# -- the filter on hand-built observations ---------------------------------------------------


def test_filter_is_the_cbf_qp_on_the_observation_alone():
    """certify_action needs nothing but an Observation: no simulation is running here."""
    flt = CbfCertifier()
    # nobody around: the action passes untouched, exactly
    speed, rep = flt.certify_action(make_obs(others={}, radius=R_SAFE), 23.0)
    assert speed == 23.0
    assert rep == {**rep, "modified": False, "reason": None, "delta": 0.0, "infeasible": False}
    # a slower car 8 m ahead: the speed is capped at the QP's answer
    obs = make_obs(others={"lead": ((8.0, 0.0), (10.0, 0.0))}, radius=R_SAFE)
    speed, rep = flt.certify_action(obs, 25.0)
    _, a, c = observation_rows(obs, padded_alpha(obs.alpha))
    exact = solve_closed_form(2.0, -50.0, a, c, 0.0, 25.0)
    assert exact.feasible and speed == pytest.approx(exact.x, abs=1e-9) and speed < 25.0
    assert rep["modified"] and rep["reason"] == "clipped" and rep["active"] == "lead"
    assert rep["delta"] == pytest.approx(speed - 25.0) and not rep["emergency_brake"]


def test_infeasible_reasons_and_modified_only_when_the_command_changed():
    flt = CbfCertifier()
    # a stopped car 3 m ahead, inside R_safe: no speed is safe → emergency brake
    obs = make_obs(others={"front": ((3.0, 0.0), (0.0, 0.0))}, radius=R_SAFE)
    speed, rep = flt.certify_action(obs, 20.0)
    assert rep["infeasible"] and rep["emergency_brake"] and speed == 0.0
    assert rep["modified"] and rep["reason"] == "infeasible_brake" and rep["delta"] == -20.0
    # the same tick with 0 requested: braking took over, but the command is the request
    speed, rep = flt.certify_action(obs, 0.0)
    assert rep["infeasible"] and rep["emergency_brake"] and speed == 0.0
    assert not rep["modified"] and rep["reason"] is None and rep["delta"] == 0.0
    # a car closing fast from beside-behind (bearing 100°): the unmet row bounds s from
    # below, so braking would make it worse: the least-violating command, no brake
    bearing = math.radians(100.0)
    beside = (5.0 * math.cos(bearing), 5.0 * math.sin(bearing))
    obs = make_obs(others={"side": (beside, (40.0, -10.0))}, radius=R_SAFE)
    speed, rep = flt.certify_action(obs, 10.0)
    assert rep["infeasible"] and not rep["emergency_brake"] and speed > 10.0
    assert rep["modified"] and rep["reason"] == "infeasible_least_violation"


def test_hocbf_requests_beyond_the_command_box_pass_unchanged():
    """hocbf bounds the command to [u − 3.5, u + 1.5]; a request beyond it, with no row
    binding, is applied as it is; a binding row clips it to the QP's answer."""
    flt = CbfCertifier(barrier="hocbf")
    far = {"far": ((80.0, 0.0), (20.0, 0.0))}
    obs = make_obs(others=far, radius=R_SAFE, barrier="hocbf", speed=20.0)
    for request in (0.0, 5.0, 25.0):
        speed, rep = flt.certify_action(obs, request)
        assert speed == request and not rep["modified"] and rep["n_constraints"] == 1
    # a slower car 12 m ahead binds: the command is the QP's, below the box's top
    near = {"lead": ((12.0, 0.0), (15.0, 0.0))}
    obs = make_obs(others=near, radius=R_SAFE, barrier="hocbf", speed=20.0)
    speed, rep = flt.certify_action(obs, 25.0)
    posed = dataclasses.replace(obs, nominal_speed=25.0)
    qp = flt.qp.act(posed)
    assert rep["reason"] == "clipped" and speed == pytest.approx(qp.speed) and speed < 21.5
    # the filter's own barrier wins over the car's
    paper = CbfCertifier(barrier="paper").certify_action(obs, 25.0)[0]
    assert paper != pytest.approx(speed)


def test_a_command_beyond_the_box_is_the_box_end_to_the_low_level():
    """The claim behind passing such requests: LowLevel.wheel_command gives the same
    (ω, torque, braking) and speed reference for a command past either end of the
    hocbf box as for that end, on random states (speed reference anywhere near)."""
    route = scenario_mod.load("ramp_merge").track.route("main")
    params = LowLevelParams()
    rng = np.random.default_rng(0)
    lo_off, hi_off = MODEL_DECEL / SPEED_LOOP_GAIN, MODEL_ACCEL / SPEED_LOOP_GAIN
    for _ in range(2000):
        v = rng.uniform(0.0, 25.0)
        st = CarState(0, 0, 0, 0, 0, 0, v, 0, 0, v, 0)
        low_box, high_box = max(v - lo_off, 0.0), min(v + hi_off, 25.0)
        request = rng.choice([rng.uniform(0.0, low_box), rng.uniform(high_box, 25.0)])
        boxed = min(max(request, low_box), high_box)
        v_ref, integral = v + rng.uniform(-5.0, 5.0), rng.uniform(-1.0, 1.0)
        grade = rng.uniform(-0.08, 0.08)
        out = []
        for cmd in (request, boxed):
            low = LowLevel(route.path, CarParams(), params, 0.05, v)
            low.v_ref, low.integral = v_ref, integral
            out.append((low.wheel_command(st, cmd, grade, False), low.v_ref, low.integral))
        assert out[0] == out[1], (v, request, boxed, v_ref)


# -- the filter in the simulation --------------------------------------------------------------


def test_filter_sees_the_ego_estimates_not_the_truth():
    env = CbfSafetyFilter(gym.make(RAMP))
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


def _true_h(env: gym.Env) -> float:
    """h of the ego and s1 at their true positions now (:func:`bullet_cbf.cbf.barrier_h`)."""
    agents = env.unwrapped.sim.agents
    ego, s1 = ((agents[v].state.x, agents[v].state.y) for v in ("ego", "s1"))
    return float(barrier_h(ego, s1, R_SAFE))


def _runs(sc, filtered: bool, seeds) -> list[dict]:
    out = []
    for seed in seeds:
        env = ScenarioEnv(sc)
        env = CbfSafetyFilter(env) if filtered else env
        h0: list[float] = []

        def full_speed(k: int, env: gym.Env = env, h0: list[float] = h0) -> np.ndarray:
            if k == 0:  # called after the reset, before the first step: the spawn
                h0.append(_true_h(env))
            return FULL_SPEED

        steps = run_episode(env, seed, full_speed)
        last = steps[-1][4]
        out.append(
            {
                "seed": seed,
                "h0": h0[0],
                "collided": last["collision"]["count"] > 0,
                "success": last["is_success"],
                "off_road": last["off_road"],
                "reports": [s[4].get("safety_filter") for s in steps[1:]],
            }
        )
        env.close()
    return out


def test_safety_filter_makes_a_full_speed_ego_yield_when_it_starts_behind():
    """Ego 76–84 m before the merge, s1 58–66 m (seeds 0–9).  Measured: with the filter
    0/10 collide and every ego reaches its goal; without it 8/10 collide."""
    sc = ego_behind_ramp()
    with_filter, without = _runs(sc, True, range(10)), _runs(sc, False, range(10))
    for run in with_filter + without:
        assert run["h0"] > 0, run["seed"]  # the CBF's precondition: a safe start
    print("filter:", [(r["seed"], r["collided"], r["success"]) for r in with_filter])
    print("none:", [(r["seed"], r["collided"]) for r in without])
    assert not any(r["collided"] for r in with_filter)
    assert all(r["success"] for r in with_filter)
    assert any(r["collided"] for r in without)
    for run in with_filter:
        reports = run["reports"]
        # full speed requested: the filter can only slow the ego, and it must have
        assert all(rep["delta"] <= 1e-9 for rep in reports)
        assert any(rep["modified"] for rep in reports)
        for rep in reports:
            assert rep["modified"] == (abs(rep["delta"]) > 1e-6)
            assert (rep["reason"] is not None) == rep["modified"]
            assert rep["delta"] == pytest.approx(rep["speed"] - rep["requested"], abs=1e-12)


def test_safety_filter_on_the_shipped_ramp_prevents_every_collision():
    """RampMerge-v0 itself, seeds 0–9: a full-speed ego filtered in the ``brake`` form (the
    default form since issue 26; named here) never collides, never leaves the road and
    reaches the goal, while the unfiltered one collides, and the scenario's own ``cbf_qp``
    ego never does either.

    Measured (hocbf drivers, before brake became the default): brake-form filtered 0/10,
    all 10 at the goal in 4.6–5.4 s, 8–29 override ticks each; unfiltered seeds 2, 4, 7
    collide.  Before the brake form, with the hocbf filter: filtered 0/10 collisions but
    seeds 0, 3, 4, 5, 6, 9 off the road (the emergency brake on locked wheels yawed the
    ego on the descent); with the friction-obeying brake the hocbf filter let seed 3
    collide."""
    sc = scenario_mod.load("ramp_merge")
    filtered, unfiltered, reference, off_road = set(), set(), set(), set()
    for seed in range(10):
        for wrap, hits in ((True, filtered), (False, unfiltered)):
            env = gym.make(RAMP)
            env = CbfSafetyFilter(env, barrier="brake") if wrap else env
            last = run_episode(env, seed, lambda k: FULL_SPEED)[-1][4]
            if last["collision"]["count"]:
                hits.add(seed)
            if wrap and (last["off_road"] or not last["is_success"]):
                off_road.add(seed)
            env.close()
        with Simulation(sc, seed=seed, controllers={"ego": "cbf_qp"}) as sim:
            ego = sim.agents["ego"]
            done = False
            while ego.completed is None and not sim.log.collisions and not done:
                done = sim.step().done
            if any("ego" in (c["a"], c["b"]) for c in sim.log.collisions):
                reference.add(seed)
    print("filtered", sorted(filtered), "unfiltered", sorted(unfiltered), "ref", sorted(reference),
          "filtered off road or short of the goal", sorted(off_road))  # fmt: skip
    assert not filtered and not reference and not off_road
    assert unfiltered  # the policy alone collides where the CBF-QP does not


def test_the_brake_form_filter_is_never_infeasible_and_reports_its_overrides():
    """Seed 2 of the ramp at full speed (the unfiltered ego collides): in the ``brake`` form
    every tick is feasible; a tick on which the certificate overrode the behaviour rows
    and changed the request says ``"override"``, one on which a row or the certificate's
    bound cut it says ``"clipped"``; the ego's override count reaches the simulation."""
    env = CbfSafetyFilter(gym.make(RAMP), barrier="brake")
    steps = run_episode(env, 2, lambda k: FULL_SPEED)
    reports = [s[4]["safety_filter"] for s in steps[1:]]
    assert steps[-1][4]["is_success"] and steps[-1][4]["episode_cost"] == 0.0
    for rep in reports:
        assert not rep["infeasible"] and not rep["emergency_brake"]
        assert rep["reason"] in (None, "clipped", "override")
        assert (rep["reason"] is not None) == rep["modified"]
        assert rep["reason"] != "override" or rep["override"]
        assert rep["certificate_bound"] is not None
        if rep["modified"]:  # full speed requested: only ever slowed, to at most the bound
            assert rep["delta"] < 0 and rep["speed"] <= rep["certificate_bound"] + 1e-9
    reasons = {rep["reason"] for rep in reports}
    assert {"clipped", "override"} <= reasons
    ego = env.unwrapped.sim.agents["ego"]
    assert ego.override_steps == sum(rep["override"] for rep in reports) > 0
    env.close()
    # the hocbf filter reports no override, nor a certificate bound
    env = CbfSafetyFilter(gym.make(RAMP), barrier="hocbf")
    reports = [s[4]["safety_filter"] for s in run_episode(env, 2, lambda k: FULL_SPEED)[1:]]
    assert not any(rep["override"] for rep in reports)
    assert all(rep["certificate_bound"] is None for rep in reports)
    env.close()


# -- hand-coded actions that collide unfiltered ------------------------------------------------

BIASES = (-1.0, 0.0, 1.0, -2.0, 2.0, -3.0)
"""Hand-coded actions: the constant speed that brings the ego to the merge point with s1
(from the spawn, s1 at its spawn speed), plus these offsets [m/s], tried in this order."""


def _constant_speed_episode(seed: int, bias: float, filtered: bool) -> dict:
    env = gym.make(RAMP)
    env = CbfSafetyFilter(env) if filtered else env
    base = env.unwrapped
    env.reset(seed=seed)
    ego, s1 = base.sim.agents["ego"], base.sim.agents["s1"]
    speed = s1.state.speed * (ego.route.merge_s - ego.s) / (s1.route.merge_s - s1.s) + bias
    action = base.speed_to_action(speed)
    steps = run_episode(env, seed, lambda k: action)
    info = steps[-1][4]
    env.close()
    reasons = [s[4]["safety_filter"]["reason"] for s in steps[1:] if filtered]
    return {
        "seed": seed,
        "speed": round(speed, 2),
        "collided": info["collision"]["count"] > 0,
        "off_road": info["off_road"],
        "success": info["is_success"],
        "interventions": sum(r is not None for r in reasons),
    }


def colliding_trials(n: int, seeds=range(100)) -> list[tuple[int, float]]:
    """The first ``n`` (seed, bias) of RampMerge-v0 whose hand-coded constant speed makes
    the unfiltered ego collide."""
    found = []
    for seed in seeds:
        for bias in BIASES:
            if _constant_speed_episode(seed, bias, filtered=False)["collided"]:
                found.append((seed, bias))
                break
        if len(found) == n:
            return found
    raise AssertionError(f"only {len(found)} colliding trials in seeds {seeds}")


def _check_filter_on_colliding_trials(n: int) -> None:
    trials = colliding_trials(n)
    runs = [_constant_speed_episode(seed, bias, filtered=True) for seed, bias in trials]
    for r in runs:
        print(r)
    print(
        f"{n} trials that collide unfiltered: filtered collisions "
        f"{sum(r['collided'] for r in runs)}, off road {sum(r['off_road'] for r in runs)}, "
        f"at the goal {sum(r['success'] for r in runs)}"
    )
    assert not any(r["collided"] for r in runs)
    assert all(r["interventions"] > 0 for r in runs)  # the filter did the work


def test_filter_leaves_no_collision_where_hand_coded_actions_collide():
    _check_filter_on_colliding_trials(5)


@pytest.mark.slow
def test_filter_leaves_no_collision_over_30_trials_that_collide_unfiltered():
    _check_filter_on_colliding_trials(30)


# -- the accel action through the filter ---------------------------------------------------

FULL_THROTTLE = np.array([1.0], dtype=np.float32)
"""In ``action="accel"``: always the top acceleration (3 m/s²)."""


def _full_throttle(seed: int, filtered: bool) -> list[tuple]:
    env = gym.make(RAMP, action="accel")
    env = CbfSafetyFilter(env) if filtered else env
    steps = run_episode(env, seed, lambda k: FULL_THROTTLE)
    env.close()
    return steps


def test_accel_goes_on_from_the_command_the_filter_applied():
    """Seed 5: the filter cuts the full-throttle command on several ticks.  The accel
    action is integrated from the command the filter applied, not from the one the policy
    asked for or from 0: holding 0 made the ego brake from 22 m/s in front of s1 once the
    filter let it go again, and s1 ran into it (hocbf filter, before the brake form)."""
    steps = _full_throttle(5, filtered=True)
    reports = [s[4]["safety_filter"] for s in steps[1:]]
    assert any(r["modified"] for r in reports)
    step_up = 3.0 * 0.05  # accel_max · dt
    for before, now in itertools.pairwise(reports):
        assert now["requested"] == pytest.approx(min(before["speed"] + step_up, 25.0), abs=1e-9)
    last = steps[-1][4]
    assert last["collision"]["count"] == 0 and last["is_success"]


@pytest.mark.slow
def test_full_throttle_accel_filtered_never_collides_over_30_seeds():
    """Measured: unfiltered, full throttle collides on 7 of seeds 0–29; filtered on none,
    all 30 at the goal."""
    bare = [s for s in range(30) if _full_throttle(s, False)[-1][4]["collision"]["count"]]
    filtered = [_full_throttle(s, True)[-1][4] for s in range(30)]
    print("unfiltered collisions on seeds", bare)
    assert bare
    assert not any(i["collision"]["count"] for i in filtered)
