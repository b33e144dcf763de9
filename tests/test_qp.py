"""The speed QP and the safety controllers: what must hold at their solutions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from cbf_reference import barrier_rate, speed_constraint_rows
from observations import ALPHA, R, make_obs

from bullet_cbf import control
from bullet_cbf.cbf import DEFAULT_ALPHA, barrier_h, kappa
from bullet_cbf.observation import LearnedAlpha, Observation
from bullet_cbf.qp import (
    SOLVER_OPTIONS,
    SpeedQp,
    command_bounds,
    fallback,
    feasible_interval,
    observation_rows,
    solve_closed_form,
)


def ramp(distance: float, speed: float = 20.0, angle_deg: float = 20.0):
    """(position, velocity) of a car on a ramp ``distance`` m before the merge at (0, 0)."""
    u = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    return -distance * u, speed * u


def constraint_at(obs: Observation, s: float, k: str, alpha=ALPHA) -> float:
    """ḣ_ik + α·H(h_ik) [1/s] with v_i = s·t_i, straight from the cbf formulas."""
    e = obs.others[k]
    h = barrier_h(obs.me.position, e.position, R)
    hd = barrier_rate(obs.me.position, e.position, s * obs.me.tangent, e.velocity, R)
    return float(hd + kappa(h, alpha))


def rate_at(obs: Observation, s: float, k: str) -> float:
    e = obs.others[k]
    return float(barrier_rate(obs.me.position, e.position, s * obs.me.tangent, e.velocity, R))


def test_rows_are_the_cbf_condition():
    rng = np.random.default_rng(3)
    p_i, t_i = rng.normal(size=2), np.array([0.6, 0.8])
    p_k, v_k = rng.normal(scale=10, size=(5, 2)), rng.normal(scale=10, size=(5, 2))
    a, c = speed_constraint_rows(p_i, t_i, p_k, v_k, ALPHA, R)
    for s in (0.0, 7.5, 21.0):
        f = barrier_rate(p_i, p_k, s * t_i, v_k, R) + kappa(barrier_h(p_i, p_k, R), ALPHA)
        np.testing.assert_allclose(a * s - c, f, rtol=1e-12, atol=1e-12)


def test_casadi_qp_agrees_with_closed_form():
    rng = np.random.default_rng(0)
    qp = SpeedQp(max_rows=8)
    kinds = {"active": 0, "inactive": 0, "infeasible": 0}
    for _ in range(1000):
        n = int(rng.integers(1, 9))
        a = rng.normal(size=n)
        # Rows through a random feasible point, sometimes pushed to infeasibility.
        c = a * rng.uniform(0.0, 25.0) - rng.exponential(4.0, size=n)
        if rng.random() < 0.15:
            c += rng.exponential(30.0, size=n)
        h, g = rng.uniform(0.5, 4.0), -rng.uniform(0.0, 80.0)
        res = qp.solve(h, g, a, c, 0.0, 25.0)
        ref = solve_closed_form(h, g, a, c, 0.0, 25.0)
        assert res.feasible == ref.feasible
        if not ref.feasible:
            kinds["infeasible"] += 1
            continue
        assert abs(res.x - ref.x) <= 1e-6
        assert np.all(res.margin >= -1e-6 * (1 + np.abs(c)))
        np.testing.assert_array_equal(res.active(), ref.active())
        kinds["active" if ref.active().size else "inactive"] += 1
    assert min(kinds.values()) >= 50, kinds


def test_more_rows_than_room_rebuilds():
    qp = SpeedQp(max_rows=2)
    a, c = np.ones(5), np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    res = qp.solve(2.0, 0.0, a, c, 0.0, 25.0)
    assert res.feasible and res.x == pytest.approx(5.0) and qp.max_rows >= 5


@pytest.mark.parametrize("solver", sorted(SOLVER_OPTIONS))
def test_buffered_evaluation_is_the_function_call(solver):
    """``SpeedQp`` evaluates its Function through a FunctionBuffer; the same problems
    through ``Function.__call__`` (which raises where the buffer's flag is set) give the
    same solutions and stats, bit for bit, feasible and infeasible alike."""
    rng = np.random.default_rng(1)
    buffered, called = SpeedQp(max_rows=8, solver=solver), SpeedQp(max_rows=8, solver=solver)
    failed = 0
    for _ in range(300):
        n = int(rng.integers(0, 9))
        a, c = rng.normal(size=n), rng.normal(scale=5.0, size=n)
        h, g = 2.0, -2.0 * rng.uniform(0.0, 20.0)
        res = buffered.solve(h, g, a, c, 0.0, 25.0)
        called._pack(h, g, a, c, 0.0, 25.0)
        try:
            x = float(called._fn(called._buf))
        except RuntimeError:
            x = np.nan
        failed += np.isnan(x)
        raised = buffered._fbuf.ret() != 0
        assert raised == np.isnan(x)
        if not raised:
            assert x == buffered._out[0]
            assert res.x == min(max(x, 0.0), 25.0) or not res.feasible
        ours, theirs = buffered._fbuf.stats(), called._fn.stats()
        assert (ours["success"], ours["return_status"]) == (
            theirs["success"],
            theirs["return_status"],
        )
    if solver == "qpoases":
        assert failed > 0  # the raising path was exercised


def test_a_solver_exception_is_an_unsolved_qp(monkeypatch):
    """An exception from the solver's evaluation (a plugin's C++ error) makes an
    infeasible result with x = NaN, as a raising Function call did; the next solve works."""
    qp = SpeedQp()

    def broken():
        raise RuntimeError("plugin failure")

    good = qp._eval
    monkeypatch.setattr(qp, "_eval", broken)
    res = qp.solve(2.0, -20.0, np.array([1.0]), np.array([0.0]), 0.0, 25.0)
    assert not res.feasible and np.isnan(res.x) and np.isnan(res.margin).all()
    monkeypatch.setattr(qp, "_eval", good)
    assert qp.solve(2.0, -20.0, np.array([1.0]), np.array([0.0]), 0.0, 25.0).x == pytest.approx(
        10.0
    )


@pytest.mark.parametrize("solver", ["daqp", "qpoases"])
def test_infeasible_problem_is_reported(solver):
    # s ≥ 20 and s ≤ 10 at once.
    a, c = np.array([1.0, -1.0]), np.array([20.0, -10.0])
    lo, hi = feasible_interval(a, c, 0.0, 25.0)
    assert lo > hi and not solve_closed_form(2.0, -40.0, a, c, 0.0, 25.0).feasible
    qp = SpeedQp(solver=solver)
    assert not qp.solve(2.0, -40.0, a, c, 0.0, 25.0).feasible
    # ... and the next, feasible tick is solved again.
    assert qp.solve(2.0, -40.0, a[:1], c[:1], 0.0, 25.0).x == pytest.approx(20.0)


def test_cbf_qp_infeasible_means_stop_and_flag():
    # Oncoming car 5.5 m ahead at 20 m/s: even standing still violates ḣ + αH ≥ 0.
    obs = make_obs(others={"car1": ((5.5, 0.0), (-20.0, 0.0))})
    assert constraint_at(obs, 0.0, "car1") < 0
    d = control.create("cbf_qp").act(obs)
    assert d.infeasible and d.speed == 0.0 and d.info["infeasible"] is True


def test_cbf_qp_merge_respects_the_barrier():
    obs = make_obs(position=(-15.0, 0.0), others={"car1": ramp(14.0)})
    assert constraint_at(obs, 20.0, "car1") < 0  # the nominal speed would be unsafe
    d = control.create("cbf_qp").act(obs)
    assert not d.infeasible
    assert constraint_at(obs, d.speed, "car1") >= -1e-6
    assert d.speed < 20.0 and d.active == ("car1",) and d.info["n_active"] == 1
    assert d.nominal_speed == 20.0 and d.info["solve_time_us"] > 0


def hocbf_margin(obs: Observation, s: float, k: str) -> float:
    """ψ̇_ik(s) + βψ_ik + γψ_ik³ [1/s²] of neighbour k (the row's identity is in test_cbf)."""
    _, a, c = observation_rows(obs, obs.alpha, ids=[k], responsible=False, barrier="hocbf")
    return float(a[0] * s - c[0])


def test_hocbf_cbf_qp_merge_brakes_within_the_box():
    # A car merging from a 20° ramp that would reach the merge point 4 m ahead of us:
    # the acceleration-level driver asks for a deceleration its speed loop can give,
    # and its condition holds at the command.  (The band where the condition binds and
    # is feasible is narrow: 30 m out it is slack at 35 m and infeasible at 25 m.)
    obs = make_obs(position=(-34.0, 0.0), others={"car1": ramp(30.0)}, barrier="hocbf")
    assert hocbf_margin(obs, 20.0, "car1") < 0  # holding the speed would violate it
    d = control.create("cbf_qp").act(obs)
    lo, hi = command_bounds(obs)
    assert not d.infeasible and lo <= d.speed < 20.0 and (lo, hi) == (16.5, 21.5)
    assert hocbf_margin(obs, d.speed, "car1") >= -1e-6
    assert d.active == ("car1",)


def test_infeasible_fallback_brakes_only_when_braking_helps():
    # rows that bound s from above (cars ahead): the emergency brake, as the paper
    a, c = np.array([-1.0, -2.0]), np.array([-5.0, 30.0])  # s ≤ 5 and s ≤ −15
    assert fallback(a, c, 10.0, 15.0) == (0.0, True)
    # a row that bounds s from below (a car closing from behind): full throttle
    assert fallback(np.array([1.0]), np.array([40.0]), 10.0, 15.0) == (15.0, False)
    # conflicting bounds inside the box: their midpoint
    s, brake = fallback(np.array([1.0, -1.0]), np.array([14.0, -12.0]), 10.0, 15.0)
    assert (s, brake) == (13.0, False)


def test_impact_aware_outruns_a_car_behind_it_cannot_escape():
    # Infeasible against a fast car closing from behind (its own row is a lower bound
    # on its speed beyond the box): the ego accelerates instead of braking in its way.
    obs = make_obs(speed=10.0, others={"tgt": ((-7.0, -1.0), (25.0, 0.0))}, barrier="hocbf")
    d = control.create("impact_aware", {"c2": 0.0}).act(obs)
    assert d.infeasible and d.emergency_brake is False
    assert d.speed == pytest.approx(command_bounds(obs)[1])


def test_cbf_qp_head_on_respects_the_barrier():
    # A car 15 m ahead coming towards us; a far car behind stays inactive.
    obs = make_obs(others={"car1": ((15.0, 0.5), (-15.0, 0.0)), "car2": ((-40.0, 0.0), (5.0, 0))})
    assert constraint_at(obs, 20.0, "car1") < 0
    d = control.create("cbf_qp").act(obs)
    for k in ("car1", "car2"):
        assert constraint_at(obs, d.speed, k) >= -1e-6
    assert d.speed < 20.0 and d.active == ("car1",)


def several_neighbours() -> Observation:
    return make_obs(
        position=(-15.0, 0.0),
        others={
            "car1": ramp(14.0),
            "car2": ((10.0, 3.0), (-10.0, 0.0)),
            "car3": ((-30.0, 0.0), (18.0, 0.0)),
        },
    )


def test_impact_aware_without_c2_is_the_cbf_qp():
    obs = several_neighbours()
    base = control.create("cbf_qp").act(obs)
    ia = control.create("impact_aware", {"c2": 0.0}).act(obs)
    assert ia.speed == pytest.approx(base.speed, abs=1e-9)
    assert ia.active == base.active and ia.infeasible == base.infeasible


def test_solver_choice_does_not_change_the_answer():
    obs = several_neighbours()
    speeds = [control.create("cbf_qp", {"solver": s}).act(obs).speed for s in ("daqp", "qpoases")]
    assert speeds[0] == pytest.approx(speeds[1], abs=1e-9)


def test_impact_aware_yields_to_a_target_predicted_to_violate():
    obs = make_obs(position=(-40.0, 0.0), others={"tgt": ramp(38.0)})
    plain = control.create("impact_aware", {"c2": 0.0}).act(obs)
    aware = control.create("impact_aware").act(obs)
    assert aware.info["m"]["tgt"] < 0  # the target would have to react at t_f
    assert rate_at(obs, aware.speed, "tgt") > rate_at(obs, plain.speed, "tgt") + 1e-3
    assert constraint_at(obs, aware.speed, "tgt") >= -1e-6  # still safe itself


def test_impact_aware_uses_learned_alpha_only_with_samples():
    ctrl = control.create("impact_aware", {"prior_alpha": [0.5, 0.0]})
    obs = make_obs(
        others={"a": ((20, 0), (0, 0)), "b": ((0, 20), (0, 0))},
        learned={
            "a": LearnedAlpha(np.array([3.0, 0.1]), samples=4),
            "b": LearnedAlpha(np.array([3.0, 0.1]), samples=0),
        },
    )
    np.testing.assert_array_equal(ctrl.target_alpha(obs, "a"), [3.0, 0.1])
    np.testing.assert_array_equal(ctrl.target_alpha(obs, "b"), [0.5, 0.0])
    # without its own prior: the scenario's, which an observation always carries (one
    # made without it carries [defaults] alpha's default, where the learner starts)
    plain = control.create("impact_aware")
    np.testing.assert_array_equal(plain.target_alpha(obs, "b"), DEFAULT_ALPHA)
    unset = dataclasses.replace(obs, prior_alpha=None)  # the earlier protocol's "not given"
    np.testing.assert_array_equal(plain.target_alpha(unset, "b"), DEFAULT_ALPHA)
    given = dataclasses.replace(obs, prior_alpha=np.array([0.7, 0.2]))
    np.testing.assert_array_equal(plain.target_alpha(given, "b"), [0.7, 0.2])
    np.testing.assert_array_equal(plain.target_alpha(given, "a"), [3.0, 0.1])


def test_impact_aware_acts_on_predicted_target_infeasibility():
    # The ego crawls (1 m/s) just ahead of the lane a target merges along at 6 m/s:
    # at t_f the target is close behind the ego's flank with h < 0 and even
    # stopping cannot restore its constraint against the ego -> its CBF-QP is
    # predicted infeasible.  The only remedy is on the ego's side: clear the way.
    # Without its own row against the car behind (constrain_behind False) only the
    # lookahead can move the ego.
    obs = make_obs(speed=1.0, nominal=1.0, others={"tgt": ((-6.0, -1.5), (6.0, 0.0))})
    aware = control.create("impact_aware", {"constrain_behind": False}).act(obs)
    assert (
        aware.info["predicted_infeasible"] and "tgt" in aware.info["predicted_infeasible_targets"]
    )
    plain = control.create("impact_aware", {"c2": 0.0, "constrain_behind": False}).act(obs)
    assert plain.speed == pytest.approx(1.0)  # the target is behind: no own constraint
    assert aware.speed > plain.speed  # pulls ahead to give the target room


def test_impact_aware_keeps_its_row_against_a_car_behind():
    # Default: the ego's own CBF covers every neighbour (paper), so the car closing
    # from behind is a lower bound on the ego's speed even without the lookahead.
    obs = make_obs(speed=1.0, nominal=1.0, others={"tgt": ((-6.0, -1.5), (6.0, 0.0))})
    d = control.create("impact_aware", {"c2": 0.0}).act(obs)
    assert d.info["n_constraints"] == 1 and not d.info["infeasible"]
    assert d.active == ("tgt",) and d.speed > 1.0


@pytest.mark.parametrize(
    ("name", "bad"), [("cbf_qp", "alhpa"), ("impact_aware", "c3"), ("idm", "headway")]
)
def test_unknown_parameter_is_named(name, bad):
    with pytest.raises(control.ControllerError, match=bad):
        control.create(name, {bad: 1.0})


def test_alpha_longer_than_basis_is_an_error():
    with pytest.raises(control.ControllerError, match="alpha"):
        control.create("cbf_qp").act(make_obs(alpha=[1.0, 0.1, 0.01]))


def test_idm_brakes_behind_a_slower_leader():
    obs = make_obs(others={"lead": ((15.0, 0.5), (10.0, 0.0))})
    d = control.create("idm").act(obs)
    assert d.speed < obs.me.speed and d.info["accel"] < 0


def test_idm_cruises_when_free():
    # Cars behind, beside and far off the cone are not leaders.
    others = {"behind": ((-10.0, 0.0), (25.0, 0)), "side": ((5.0, 10.0), (0.0, 0.0))}
    idm = control.create("idm")
    at_v0 = idm.act(make_obs(others=others))
    assert at_v0.speed == pytest.approx(20.0) and at_v0.info["leader_gap"] is None
    slow = idm.act(make_obs(speed=10.0, others=others))
    assert slow.speed > 10.0
