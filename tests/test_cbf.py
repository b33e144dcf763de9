"""The barrier forms of :mod:`bullet_cbf.cbf`: what each row states, and the speed-loop model.

The acceleration-level rows are checked against ψ differentiated numerically along
the motion the model describes (not against their own algebra), and the model
against the physical car: the low level must do at least what the model assumes.
"""

from __future__ import annotations

import numpy as np
import pytest
from cbf_reference import barrier_rate, hocbf_rows, speed_box
from observations import ALPHA, R, make_obs

from bullet_cbf import cbf
from bullet_cbf.cbf import (
    HOCBF_BETA,
    HOCBF_GAMMA,
    MODEL_ACCEL,
    MODEL_DECEL,
    SPEED_LOOP_GAIN,
    barrier_h,
    kappa,
)
from bullet_cbf.qp import SpeedQp, command_bounds, observation_rows, solve_closed_form


def psi_along_model(
    p_i, t_i, u, curv, p_k, v_k, a_k, s: float, eps: float, alpha=ALPHA, radius=R
) -> float:
    """ψ = ḣ + α·H(h) after ``eps`` seconds of the modelled motion (2nd-order Taylor).

    Car i: speed u̇ = k_v (s − u) along t_i, which turns at u κ (so the velocity
    turns with it); car k: constant acceleration a_k.
    """
    n_i = np.array([-t_i[1], t_i[0]])
    a_i = SPEED_LOOP_GAIN * (s - u) * t_i + u * u * curv * n_i
    v_i = u * t_i
    pi = p_i + v_i * eps + 0.5 * a_i * eps**2
    pk = p_k + v_k * eps + 0.5 * a_k * eps**2
    vi, vk = v_i + a_i * eps, v_k + a_k * eps
    h = barrier_h(pi, pk, radius)
    return float(barrier_rate(pi, pk, vi, vk, radius) + kappa(h, alpha))


def random_state(rng):
    heading = rng.uniform(-np.pi, np.pi)
    t_i = np.array([np.cos(heading), np.sin(heading)])
    return (
        rng.normal(scale=5.0, size=2),
        t_i,
        rng.uniform(0.0, 20.0),
        rng.uniform(-0.05, 0.05),
        rng.normal(scale=12.0, size=2),
        rng.normal(scale=10.0, size=2),
        rng.normal(scale=2.0, size=2),
    )


def test_hocbf_row_is_the_acceleration_level_condition():
    """a·s − c = ψ̇(s) + βψ + γψ³, with ψ̇ from central differences of ψ along the model."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        p_i, t_i, u, curv, p_k, v_k, a_k = random_state(rng)
        a, c, psi = hocbf_rows(p_i, t_i, u, curv, p_k[None], v_k[None], a_k[None], ALPHA, R)
        psi0 = psi_along_model(p_i, t_i, u, curv, p_k, v_k, a_k, 0.0, 0.0)
        assert psi[0] == pytest.approx(psi0, rel=1e-12, abs=1e-12)
        for s in (0.0, u, u + 1.0):
            eps = 1e-5
            dpsi = (
                psi_along_model(p_i, t_i, u, curv, p_k, v_k, a_k, s, eps)
                - psi_along_model(p_i, t_i, u, curv, p_k, v_k, a_k, s, -eps)
            ) / (2 * eps)
            want = dpsi + HOCBF_BETA * psi0 + HOCBF_GAMMA * psi0**3
            assert a[0] * s - c[0] == pytest.approx(want, rel=1e-5, abs=1e-5)


def test_hocbf_rows_broadcast_over_targets_and_neighbours():
    """The lookahead's (targets × nodes) call equals one call per target."""
    rng = np.random.default_rng(5)
    p_j, v_j = rng.normal(scale=10, size=(3, 2)), rng.normal(scale=8, size=(3, 2))
    pos, vel, acc = (rng.normal(scale=10, size=(4, 2)) for _ in range(3))
    speed = np.hypot(*v_j.T)
    t_j, curv = v_j / speed[:, None], rng.uniform(-0.05, 0.05, 3)
    alphas = rng.uniform(0.1, 2.0, size=(3, 2))
    a, c, psi = hocbf_rows(
        p_j[:, None], t_j[:, None], speed[:, None], curv[:, None],
        pos[None], vel[None], acc[None], alphas[:, None, :], R,
    )  # fmt: skip
    for j in range(3):
        aj, cj, pj = hocbf_rows(p_j[j], t_j[j], speed[j], curv[j], pos, vel, acc, alphas[j], R)
        np.testing.assert_allclose(a[j], aj, rtol=1e-12)
        np.testing.assert_allclose(c[j], cj, rtol=1e-12)
        np.testing.assert_allclose(psi[j], pj, rtol=1e-12)


def test_the_command_box_keeps_the_model_within_the_car():
    def box(form, u, lo, hi):
        return cbf.command_box(form != "paper", u, lo, hi, cbf.BOX_BELOW, cbf.BOX_ABOVE)

    for u in (3.5, 12.0, 23.5):  # both ends inside [0, 25]
        lo, hi = box("hocbf", u, 0.0, 25.0)
        assert SPEED_LOOP_GAIN * (lo - u) == pytest.approx(-MODEL_DECEL)
        assert SPEED_LOOP_GAIN * (hi - u) == pytest.approx(MODEL_ACCEL)
    assert box("hocbf", 0.5, 0.0, 25.0) == (0.0, 0.5 + MODEL_ACCEL / SPEED_LOOP_GAIN)
    assert box("hocbf", 30.0, 0.0, 25.0) == (25.0, 25.0)  # above the range: its top
    assert box("paper", 12.0, 0.0, 25.0) == (0.0, 25.0)
    assert box("hocbf", 12.0, 0.0, 25.0) == tuple(
        x.item() for x in speed_box("hocbf", 12.0, 0.0, 25.0)
    )


@pytest.mark.parametrize("form", cbf.BARRIERS)
def test_casadi_qp_agrees_with_closed_form_on_cbf_rows(form):
    """Every form's rows from random observations (``brake``: its behaviour rows, hocbf's):
    the DAQP solve is the exact answer."""
    rng = np.random.default_rng({"hocbf": 1, "paper": 2, "brake": 3}[form])
    qp = SpeedQp(max_rows=8)
    feasible = infeasible = 0
    for _ in range(500):
        n = int(rng.integers(1, 6))
        others = {
            f"c{k}": (rng.normal(scale=15, size=2), rng.normal(scale=8, size=2),
                      rng.normal(scale=2, size=2))
            for k in range(n)
        }  # fmt: skip
        heading = rng.uniform(-np.pi, np.pi)
        obs = make_obs(
            tangent=(np.cos(heading), np.sin(heading)),
            speed=float(rng.uniform(0.0, 22.0)),
            others=others,
            barrier=form,
            curvature=float(rng.uniform(-0.04, 0.04)),
        )
        _, a, c = observation_rows(obs, ALPHA, responsible=False)
        lo, hi = command_bounds(obs)
        g = -2.0 * float(rng.uniform(0.0, 25.0))
        res, ref = qp.solve(2.0, g, a, c, lo, hi), solve_closed_form(2.0, g, a, c, lo, hi)
        assert res.feasible == ref.feasible
        if ref.feasible:
            feasible += 1
            assert abs(res.x - ref.x) <= 1e-6
            np.testing.assert_array_equal(res.active(), ref.active())
        else:
            infeasible += 1
    assert feasible >= 100 and infeasible >= 20, (feasible, infeasible)


def test_unreachable_reads_the_command_in_its_form():
    # the paper's row takes the command for the velocity the car has now
    assert cbf.unreachable("paper", 20.0, 19.0, 0.05, 8.0)
    assert not cbf.unreachable("paper", 20.0, 19.7, 0.05, 8.0)
    # a speed-loop target 3.5 m/s below asks for 7 m/s², which the car has
    assert not cbf.unreachable("hocbf", 20.0, 16.5, 0.05, 8.0)
    assert cbf.unreachable("hocbf", 20.0, 15.0, 0.05, 8.0)


@pytest.mark.parametrize(("u0", "step"), [(15.0, MODEL_ACCEL / SPEED_LOOP_GAIN), (15.0, 0.5),
                                           (15.0, -0.5), (15.0, -MODEL_DECEL / SPEED_LOOP_GAIN),
                                           (4.0, -MODEL_DECEL / SPEED_LOOP_GAIN)])  # fmt: skip
def test_the_car_is_at_least_as_fast_as_the_speed_loop_model(u0, step):
    """Holding a command u0 + Δ, the real speed moves at least as far towards it as the
    model u̇ = k_v (s − u) says one control period earlier, at every tick of the first
    second (the command acts from the next physics step on, the model at once), and
    never beyond the command by more than the speed loop's 0.3 m/s overshoot."""
    from bullet_cbf import scenario
    from bullet_cbf.sim import Simulation

    data = scenario.load("ramp_merge").spec.model_dump()
    data["vehicles"] = [v for v in data["vehicles"] if v["id"] == "s1"]
    data["vehicles"][0].update(
        controller="constant", params={"speed": u0 + step}, speed=u0, task=False
    )
    data["learning"], data["noise"] = {}, {"motion_std": 0.0}
    with Simulation(scenario.from_dict(data, "step"), seed=0, duration=1.0) as sim:
        speeds = [sim.agents["s1"].state.speed]
        while not sim.step().done:
            speeds.append(sim.agents["s1"].state.speed)
    t = np.arange(len(speeds)) * sim.dt
    model = u0 + step * (1.0 - np.exp(-SPEED_LOOP_GAIN * np.maximum(t - sim.dt, 0.0)))
    done = (np.asarray(speeds) - u0) / step  # fraction of the step covered
    want = (model - u0) / step
    assert np.all(done >= want - 0.01), (done - want).min()
    assert np.all(np.asarray(speeds) * np.sign(step) <= (u0 + step) * np.sign(step) + 0.3)
