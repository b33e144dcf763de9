"""The ``brake`` barrier form (:mod:`bullet_cbf.backup`): feasible by construction, the
certificate forward-invariant under braking, and safe in short physics runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bullet_cbf import backup, backup_kernels, cbf_kernels, scenario
from bullet_cbf.cbf import BOX_ABOVE, BOX_BELOW
from bullet_cbf.qp import BEHIND_COS
from bullet_cbf.sim import Simulation
from bullet_cbf.sim.compiled import warm_kernels

DT, LO, HI, R = 0.05, 0.0, 25.0, 6.0
coord = st.floats(-60.0, 60.0, allow_nan=False)
speed = st.floats(0.0, 25.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def bound(p_i, t_i, v, p_k, v_k):
    return backup.pair_bound(*p_i, *t_i, v, *p_k, *v_k, R, DT, LO, HI, *backup.constants())


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(coord, coord, speed, angle), min_size=1, max_size=7),
    speed,
    angle,
    st.lists(st.tuples(st.floats(-5, 5), st.floats(-50, 50)), max_size=7),
    speed,
)
def test_the_hard_set_is_never_empty_and_the_decision_lies_in_it(others, v, yaw, rows, nominal):
    """For any neighbours and any behaviour rows: U ≥ the brake command, the decision
    lies in [lo, U], an override only when the behaviour does not fit, and the numba
    kernels give the numpy/closed-form answer."""
    t_i = np.array([math.cos(yaw), math.sin(yaw)])
    p = np.array([(x, y) for x, y, _, _ in others])
    vk = np.array([(s * math.cos(a), s * math.sin(a)) for _, _, s, a in others])
    u_k, _ = backup.certificate_bounds(np.zeros(2), t_i, v, p, vk, R, DT, LO, HI)
    assert np.all(u_k >= LO) and np.all(u_k <= HI)
    got, _ = backup_kernels.car_bound(np.zeros(2), t_i, v, p, vk, R, DT, LO, HI,
                                      *backup.constants())  # fmt: skip
    assert got == pytest.approx(u_k.min())
    a = np.array([r[0] for r in rows])
    c = np.array([r[1] for r in rows])
    lbx, ubx = cbf_kernels.command_box(True, v, LO, HI, BOX_BELOW, BOX_ABOVE)
    x, override, _, _ = backup.decide(None, 2.0, -2.0 * nominal, a, c, lbx, ubx, LO, got)
    assert LO <= x <= got + 1e-12
    if not override:
        assert np.all(a * x - c >= -1e-6 * (1 + np.abs(c)))
    xs, ov, _ = backup_kernels.closed_forms(
        np.ones((1, a.size), dtype=bool), a[None].copy(), c[None].copy(), np.array([v]), LO, HI,
        np.array([nominal]), 1e-6, BOX_BELOW, BOX_ABOVE, np.array([got]),
    )  # fmt: skip
    assert xs[0] == pytest.approx(x, abs=1e-9) and bool(ov[0]) == override


@settings(max_examples=300, deadline=None)
@given(speed, st.floats(0.0, 30.0), st.floats(0.05, 1.0), coord, coord, speed, angle)
def test_the_bound_inverts_the_travel(v, u, cos, px, py, vk, yaw):
    """U is the largest command whose modelled travel keeps h_c ≥ 0: T(U) fits the
    budget and (below hi) a command 1 cm/s faster does not."""
    t_i = np.array([cos, math.sqrt(1 - cos * cos)])
    p_k, v_k = np.array([px, py]), np.array([vk * math.cos(yaw), vk * math.sin(yaw)])
    u_max, value = bound(np.zeros(2), t_i, v, p_k, v_k)
    d = float(np.linalg.norm(p_k))
    e = p_k / d if d > 1e-9 else t_i  # coincident centres: the line of centres is i's heading
    ci = float(t_i @ e)
    if ci <= 1e-9 or value < 0.0:
        return
    a_b, rho, along = backup.BRAKE_DECEL, DT + backup.BRAKE_LAG, float(v_k @ e)
    free = d - R - backup.CERT_BUFFER
    credit = vk / (2 * backup.LEADER_DECEL) if along >= 0 else vk / (2 * a_b) + rho
    q = (free + along * credit) / ci
    assert backup.travel(u_max, v, DT) <= q + 1e-6
    if u_max < HI and u_max > v - a_b * DT + 1e-6:
        assert backup.travel(u_max + 0.01, v, DT) > q - 1e-6
    assert backup.travel(min(u, u_max), v, DT) <= backup.travel(u_max, v, DT) + 1e-12


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.0, 25.0), st.floats(0.0, 25.0), st.floats(7.0, 80.0),
    st.lists(st.floats(-1.0, 1.0), min_size=200, max_size=200),
)  # fmt: skip
def test_the_certificate_is_forward_invariant_in_one_dimension(v_f, v_l, gap, pushes):
    """A follower behind a leader on a line, the follower commanding min(25, U) every
    tick and its speed reaching clip(command, v − a_b Δt, v + a_acc Δt) one tick later
    (the model), the leader doing anything between braking at a_L and accelerating:
    once the certificate holds it holds on every later tick (the brake command always
    passes it) and the gap never drops below min(its value then, R).  Closed form."""
    a_b, a_l, a_acc = backup.BRAKE_DECEL, backup.LEADER_DECEL, backup.BRAKE_ACCEL
    x_f, x_l = 0.0, gap
    t_i = np.array([1.0, 0.0])
    held = None  # the gap when the certificate first held
    for push in pushes:
        u, value = bound(np.array([x_f, 0.0]), t_i, v_f, np.array([x_l, 0.0]),
                         np.array([v_l, 0.0]))  # fmt: skip
        if held is not None:
            assert value >= -1e-9
            assert x_l - x_f >= min(held, R) - 1e-9
        elif x_l - x_f <= 0.0:  # ran through the leader before it ever held: nothing to check
            return
        elif value >= 0.0:
            held = x_l - x_f
        cmd = min(HI, u)
        w = min(max(cmd, v_f - a_b * DT), v_f + a_acc * DT)
        w = max(w, 0.0)
        x_f += DT * 0.5 * (v_f + w)
        v_f = w
        acc = push * (a_l if push < 0 else a_acc)
        w_l = max(v_l + acc * DT, 0.0)
        x_l += DT * 0.5 * (v_l + w_l)
        v_l = w_l


def brake_scenario(name: str) -> scenario.Scenario:
    """The shipped scenario, noise-free, every car in the ``brake`` form."""
    return scenario.with_barrier(scenario.without_noise(scenario.load(name)), backup.BRAKE)


@pytest.mark.parametrize(("name", "duration"), [("ramp_merge", 8.0), ("roundabout", 12.0)])
def test_a_noise_free_run_of_the_brake_form_is_never_infeasible_and_safe(name, duration):
    """0 infeasible ticks, no emergency brake, no collision and h ≥ 0 on every pair and
    tick; the form's counters are in the summary; no kernel compiles inside the run
    (beyond the warm-up a Simulation does when it is made)."""
    warm_kernels()
    dispatchers = [getattr(backup_kernels, n) for n in dir(backup_kernels)]
    dispatchers = [d for d in dispatchers if hasattr(d, "signatures")]
    before = {d.__name__: len(d.signatures) for d in dispatchers}
    with Simulation(brake_scenario(name), seed=1, duration=duration) as sim:
        sim.run(keep=False)
        s = sim.summary()
    assert {d.__name__: len(d.signatures) for d in dispatchers} == before
    assert sum(s["infeasible_steps"].values()) == 0
    assert sum(s["emergency_brakes"].values()) == 0
    assert not s["collisions"]
    assert s["min_h"] >= 0.0, (s["min_h"], s["min_h_pair"], s["min_h_t"])
    assert set(s["override_steps"]) == set(s["certificate_violations"]) == set(sim.agents)
    assert sum(s["unreachable_commands"].values()) == 0  # a command below the box is the brake


def test_the_tick_kernel_agrees_with_one_car_at_a_time():
    """tick_bounds over a tick's arrays equals car_bound car by car (cars behind dropped)."""
    rng = np.random.default_rng(3)
    n = 6
    pos = rng.uniform(-40, 40, (n, 2))
    vel = rng.uniform(-15, 15, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    tan = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    spd = rng.uniform(0, 20, n)
    live = ~np.eye(n, dtype=bool)
    pos3, vel3 = np.broadcast_to(pos, (n, n, 2)).copy(), np.broadcast_to(vel, (n, n, 2)).copy()
    cars = np.arange(n, dtype=np.int64)
    got, _ = backup_kernels.tick_bounds(cars, live, pos3, vel3, pos, tan, spd, np.full(n, R), DT,
                                        LO, HI, BEHIND_COS, *backup.constants())  # fmt: skip
    for i in range(n):
        keep = [k for k in range(n) if k != i
                and not cbf_kernels._behind(*pos[i], *tan[i], *pos[k], BEHIND_COS)]  # fmt: skip
        want, _ = backup_kernels.car_bound(pos[i], tan[i], spd[i], pos[keep].copy(),
                                           vel[keep].copy(), R, DT, LO, HI,
                                           *backup.constants())  # fmt: skip
        assert got[i] == want
