"""The numba kernels (:mod:`bullet_cbf.cbf_kernels`) compute what their numpy references do.

The references are the vectorised numpy functions of :mod:`bullet_cbf.cbf` and
:mod:`bullet_cbf.qp` (and, for the intervals, the numpy code the kernel replaced,
kept here).  Agreement is to rounding (1e-12 relative): the kernels' odd powers are
products where numpy calls ``pow``.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from cbf_reference import barrier_rate, hocbf_rows, speed_box, speed_constraint_rows

from bullet_cbf import cbf_kernels
from bullet_cbf.cbf import (
    HOCBF_BETA,
    HOCBF_GAMMA,
    SPEED_LOOP_GAIN,
)
from bullet_cbf.qp import BEHIND_COS, behind, feasible_intervals

CONSTANTS = (HOCBF_BETA, HOCBF_GAMMA, SPEED_LOOP_GAIN)


def close(x, y) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    both_inf = np.isinf(x) & np.isinf(y) & (np.sign(x) == np.sign(y))
    x, y = np.where(both_inf, 0.0, x), np.where(both_inf, 0.0, y)  # inf − inf is no error
    return bool(np.all(both_inf | (np.abs(x - y) <= 1e-12 * (1.0 + np.abs(y)))))


def random_car(rng: np.random.Generator, n: int, q: int = 2):
    heading = rng.uniform(-np.pi, np.pi)
    return dict(
        p_i=rng.normal(0, 20, 2),
        t_i=np.array([np.cos(heading), np.sin(heading)]),
        u=rng.uniform(0, 15),
        kap=rng.normal(0, 0.05),
        p=rng.normal(0, 20, (n, 2)),
        v=rng.normal(0, 8, (n, 2)),
        acc=rng.normal(0, 2, (n, 2)),
        alpha=rng.uniform(0.01, 2.0, q),
        radius=rng.uniform(3, 8),
    )


@pytest.mark.parametrize("q", [1, 2, 3])
def test_one_cars_rows_are_the_numpy_rows_in_both_forms(q):
    rng = np.random.default_rng(q)
    for _ in range(50):
        x = random_car(rng, 7, q)
        args = (x["p_i"], x["t_i"], x["u"], x["kap"], x["p"], x["v"], x["acc"], x["alpha"])
        a, c, _ = hocbf_rows(*args, x["radius"])
        ka, kc = cbf_kernels.car_rows(True, *args, x["radius"] ** 2, *CONSTANTS)
        assert close(ka, a) and close(kc, c)
        a, c = speed_constraint_rows(x["p_i"], x["t_i"], x["p"], x["v"], x["alpha"], x["radius"])
        ka, kc = cbf_kernels.car_rows(False, *args, x["radius"] ** 2, *CONSTANTS)
        assert close(ka, a) and close(kc, c)


def test_the_lookaheads_target_rows_are_the_numpy_rows_without_self_and_behind():
    rng = np.random.default_rng(7)
    for hocbf in (True, False):
        for _ in range(30):
            nodes, targets = 8, 3
            pos, vel, acc = (rng.normal(0, s, (nodes, 2)) for s in (20, 8, 2))
            col = rng.choice(np.arange(1, nodes), targets, replace=False)
            p_j, v_j = pos[col], vel[col]
            speed = np.hypot(v_j[:, 0], v_j[:, 1])
            t_j = v_j / speed[:, None]
            curv = rng.normal(0, 0.05, targets)
            alphas = rng.uniform(0.01, 2.0, (targets, 2))
            radius = 5.0
            if hocbf:
                a, c, _ = hocbf_rows(
                    p_j[:, None], t_j[:, None], speed[:, None], curv[:, None], pos[None],
                    vel[None], acc[None], alphas[:, None, :], radius,
                )  # fmt: skip
            else:
                a, c = speed_constraint_rows(
                    p_j[:, None], t_j[:, None], pos[None], vel[None], alphas[:, None, :], radius
                )
            a[np.arange(targets), col], c[np.arange(targets), col] = 0.0, -np.inf
            back = behind(p_j[:, None], t_j[:, None], pos[None])
            a[back], c[back] = 0.0, -np.inf
            ka, kc = cbf_kernels.target_rows(
                hocbf, p_j, t_j, speed, curv, col, pos, vel, acc, alphas, radius**2, BEHIND_COS,
                *CONSTANTS,
            )  # fmt: skip
            assert close(ka, a) and close(kc, c)


def numpy_intervals(a, c, lbx, ubx, zero=1e-12):
    """The numpy feasible_intervals that the kernel replaced."""
    a, c = np.asarray(a, dtype=float), np.asarray(c, dtype=float)
    flat = np.abs(a) <= zero
    ratio = np.divide(c, a, out=np.zeros_like(c), where=~flat)
    lo = np.max(np.where(a > zero, ratio, -np.inf), axis=-1, initial=-np.inf)
    hi = np.min(np.where(a < -zero, ratio, np.inf), axis=-1, initial=np.inf)
    empty = np.any(flat & (c > 0.0), axis=-1)
    lo = np.where(empty, np.inf, np.maximum(lo, lbx))
    hi = np.where(empty, -np.inf, np.minimum(hi, ubx))
    return lo, hi


def test_intervals_are_numpys_with_flat_disabled_empty_and_nan_rows():
    rng = np.random.default_rng(3)
    a = rng.normal(0, 1, (4, 5, 6))
    c = rng.normal(0, 5, (4, 5, 6))
    a[0, :, 0] = 0.0  # flat rows: satisfied (c ≤ 0) or the set is empty (c > 0)
    c[0, :3, 0], c[0, 3:, 0] = -1.0, 1.0
    a[1, :, 1], c[1, :, 1] = 0.0, -np.inf  # disabled rows
    c[2, 0, 2] = np.nan  # a nan row poisons its problem, as in numpy
    a[2, 1, 3] = np.nan
    lbx = rng.uniform(-5, 0, (4, 5))
    for box in ((lbx, 20.0), (-1.0, 20.0), (lbx, lbx + 3.0)):
        lo, hi = feasible_intervals(a, c, *box)
        ref_lo, ref_hi = numpy_intervals(a, c, *box)
        assert lo.shape == ref_lo.shape == (4, 5)
        np.testing.assert_array_equal(lo, ref_lo)  # max, min and one division: exact
        np.testing.assert_array_equal(hi, ref_hi)
    # one problem, and problems with no rows at all
    lo, hi = feasible_intervals(a[3, 0], c[3, 0], 0.0, 20.0)
    assert (lo, hi) == tuple(float(x) for x in numpy_intervals(a[3, 0], c[3, 0], 0.0, 20.0))
    lo, hi = feasible_intervals(np.zeros((3, 0)), np.zeros((3, 0)), np.zeros(3), 9.0)
    np.testing.assert_array_equal(lo, np.zeros(3))
    np.testing.assert_array_equal(hi, np.full(3, 9.0))


@pytest.mark.parametrize("form", ["paper", "hocbf"])
def test_the_drivers_closed_forms_are_the_numpy_ones(form):
    """``closed_forms`` (CbfQp.act_batch's boxes, intervals, clipped nominal speeds and
    binding rows) equals the numpy code it replaced, bit for bit (signed zeros too), with
    empty, missing, NaN and exactly binding rows among them."""
    from bullet_cbf.cbf import MODEL_ACCEL, MODEL_DECEL, SPEED_LOOP_GAIN

    rng = np.random.default_rng(11)
    g, n, tol = 40, 8, 1e-6
    keep = rng.random((g, n)) < 0.7
    a = np.where(keep, rng.normal(0.0, 1.0, (g, n)), 0.0)
    c = np.where(keep, rng.normal(0.0, 5.0, (g, n)), -np.inf)
    c[0, 0], a[1, 1], keep[:2, :2] = np.nan, np.nan, True  # NaN rows poison their problem
    speed = np.concatenate([[0.0, -0.0, 3.0], rng.uniform(0.0, 25.0, g - 3)])
    nominal = np.concatenate([[-0.0, 0.0, 0.0], rng.uniform(0.0, 25.0, g - 3)])
    a[5, 0], c[5, 0], keep[5, 0] = 1.0, nominal[5], True  # binding exactly at the nominal
    lbx, ubx = speed_box(form, speed, 0.0, 25.0)
    lo, hi = feasible_intervals(a, c, lbx, ubx)
    x = np.minimum(np.maximum(nominal, lo), hi)
    active = keep & (a * x[:, None] - c <= tol * (1.0 + np.abs(c)))
    got = cbf_kernels.closed_forms(
        form != "paper", keep, a, c, speed, 0.0, 25.0, nominal, tol,
        MODEL_DECEL / SPEED_LOOP_GAIN, MODEL_ACCEL / SPEED_LOOP_GAIN,
    )  # fmt: skip
    for ref, out in zip((lbx, ubx, lo, hi, x, lo <= hi, active), got, strict=True):
        np.testing.assert_array_equal(out, ref)
        if ref.dtype.kind == "f":
            np.testing.assert_array_equal(np.signbit(out), np.signbit(ref))
    assert active.any() and not (lo <= hi).all() and np.isnan(x).any()


def test_the_qp_verdict_and_command_box_are_the_code_they_replaced():
    """``qp_verdict`` (SpeedQp.solve's check of the solver's answer) and ``command_box``
    (command_bounds) give the numbers of the Python/numpy they replaced, NaN rows and
    non-finite answers included."""
    from bullet_cbf.cbf import MODEL_ACCEL, MODEL_DECEL, SPEED_LOOP_GAIN

    def old_verdict(ok, a, c, x, lbx, ubx, tol):
        viol = max(lbx - x, x - ubx, 0.0)
        if a.size:
            viol = max(viol, float(np.max((c - a * x) / (1.0 + np.abs(c)))))
        feasible = ok and np.isfinite(x) and viol <= tol
        if feasible:
            x = min(max(x, lbx), ubx)
        margin = a * x - c if np.isfinite(x) else np.full_like(c, np.nan)
        return x, feasible, margin

    rng = np.random.default_rng(5)
    verdicts = set()
    for trial in range(3000):
        n = int(rng.integers(0, 6))
        a, c = rng.normal(size=n), rng.normal(scale=3.0, size=n)
        if n and trial % 50 == 0:
            c[0] = np.nan
        x = float(rng.choice([rng.uniform(-1.0, 26.0), np.nan, 0.0, 25.0]))
        args = (bool(trial % 7), a, c, x, 0.0, 25.0, 1e-6)
        want_x, want_ok, want_margin = old_verdict(*args)
        margin = np.empty(n)
        got_x, got_ok = cbf_kernels.qp_verdict(*args, margin)
        assert got_ok == want_ok and (got_x == want_x or (np.isnan(got_x) and np.isnan(want_x)))
        np.testing.assert_array_equal(margin, want_margin)
        verdicts.add(got_ok)
    assert verdicts == {True, False}
    down, up = MODEL_DECEL / SPEED_LOOP_GAIN, MODEL_ACCEL / SPEED_LOOP_GAIN
    for form in ("paper", "hocbf"):
        for u in [0.0, -0.0, -3.0, down, 25.0 - up, 30.0, *rng.uniform(0.0, 30.0, 200)]:
            lo, hi = speed_box(form, u, 0.0, 25.0)
            got = cbf_kernels.command_box(form != "paper", float(u), 0.0, 25.0, down, up)
            assert got == (float(lo), float(hi))
            assert np.signbit(got).tolist() == np.signbit([lo, hi]).tolist()


def test_a_run_compiles_no_kernel_beyond_the_warm_up():
    """Every call site passes the warmed-up types (:func:`~bullet_cbf.sim.compiled.warm_kernels`,
    which a Simulation calls when it is made), so nothing compiles inside a controller's
    time budget (a cold cache would run it out on the first tick)."""
    from bullet_cbf import scenario
    from bullet_cbf.sim import Simulation
    from bullet_cbf.sim.compiled import warm_kernels
    from bullet_cbf.world import kernels as world_kernels

    warm_kernels()

    dispatchers = [
        getattr(module, n)
        for module in (cbf_kernels, world_kernels)
        for n in dir(module)
        if not n.startswith("_")
    ]
    dispatchers = [d for d in dispatchers if hasattr(d, "signatures")]
    before = {d.__name__: len(d.signatures) for d in dispatchers}
    for name in ("roundabout", "ramp_merge_paper"):
        with Simulation(scenario.load(name), seed=2, duration=2.0) as sim:
            sim.run(keep=False)
        assert not sim.log.controller_errors
    assert {d.__name__: len(d.signatures) for d in dispatchers} == before
    assert all(before.values())


def numpy_lookahead(hocbf, pos, vel, acc, col, alphas, radius, min_speed, s_max):
    """The numpy ImpactAware.lookahead that the kernel replaced (nodes at t_f given)."""
    from bullet_cbf.cbf import barrier_h, basis

    form = "hocbf" if hocbf else "paper"
    p_j, v_j = pos[col], vel[col]
    h_ij = barrier_h(pos[0], p_j, radius)
    f = barrier_rate(pos[0], p_j, vel[0], v_j, radius)
    m = np.minimum(f + np.einsum("jq,jq->j", basis(h_ij, alphas.shape[1]), alphas), 0.0)
    speed_j = np.hypot(v_j[:, 0], v_j[:, 1])
    known = speed_j >= max(min_speed, 1e-9)
    t_j = v_j / np.where(known, speed_j, 1.0)[:, None]
    a_j = acc[col]
    cross = v_j[:, 0] * a_j[:, 1] - v_j[:, 1] * a_j[:, 0]
    curv = np.where(known, cross / np.maximum(speed_j, 1e-9) ** 3, 0.0)
    a, c = cbf_kernels.target_rows(
        hocbf, p_j, t_j, speed_j, curv, col, pos, vel, acc, alphas, radius**2, BEHIND_COS,
        *CONSTANTS,
    )  # fmt: skip
    lbx, ubx = speed_box(form, speed_j, 0.0, s_max)
    lo, hi = feasible_intervals(a, c, lbx, ubx)
    infeasible = known & (lo > hi)
    lo_r, hi_r = feasible_intervals(a[:, 1:], c[:, 1:], lbx, ubx)
    best = np.clip(np.where(a[:, 0] > 0.0, hi_r, lo_r), lbx, ubx)
    fixable = infeasible & (lo_r <= hi_r)
    deficit = np.where(fixable, np.maximum(c[:, 0] - a[:, 0] * best, 0.0), 0.0)
    return m, infeasible, deficit


def test_the_lookahead_kernel_is_the_numpy_lookahead():
    from bullet_cbf.cbf import MODEL_ACCEL, MODEL_DECEL

    rng = np.random.default_rng(11)
    seen_infeasible = 0
    for hocbf in (True, False):
        for trial in range(200):
            nodes, targets = 8, 4
            pos = rng.normal(0, 12, (nodes, 2))
            vel, acc = rng.normal(0, 8, (nodes, 2)), rng.normal(0, 3, (nodes, 2))
            vel[3] = 0.0  # a target too slow to have a heading
            col = np.sort(rng.choice(np.arange(1, nodes), targets, replace=False))
            alphas = rng.uniform(0.01, 2.0, (targets, 2))
            args = (hocbf, pos, vel, acc, col, alphas, 5.0, 0.5, 20.0)
            ref = numpy_lookahead(*args)
            got = cbf_kernels.lookahead(
                *args[:6], 25.0, 0.5, 20.0, BEHIND_COS, *CONSTANTS,
                MODEL_DECEL / SPEED_LOOP_GAIN, MODEL_ACCEL / SPEED_LOOP_GAIN,
            )  # fmt: skip
            assert close(got[0], ref[0]) and close(got[2], ref[2]), trial
            np.testing.assert_array_equal(got[1], ref[1])
            seen_infeasible += int(ref[1].sum())
    assert seen_infeasible > 20  # the draws reach the infeasible branch, not only free roads


def test_the_kernels_compile_the_definitions_of_cbf():
    """One source per formula: the kernels of the rows and of the command box are the plain
    functions of :mod:`bullet_cbf.cbf`, compiled (as the world's kernel is the geometry's
    path search), and give their bits."""
    from bullet_cbf import backup, backup_kernels, cbf
    from bullet_cbf.world import geometry
    from bullet_cbf.world import kernels as world_kernels

    assert cbf_kernels._row.py_func is cbf.row
    assert cbf_kernels.command_box.py_func is cbf.command_box
    assert backup_kernels._pair.py_func is backup.pair_bound
    assert world_kernels._nearest.py_func is geometry.nearest_on_path
    rng = np.random.default_rng(5)
    for _ in range(300):
        x = rng.normal(scale=[10, 10, 1, 1, 8, 0.05, 10, 10, 8, 8, 2, 2])
        w = np.abs(rng.normal(size=rng.integers(1, 4)))
        consts = (float(rng.uniform(0.5, 16.0)), *CONSTANTS)
        for hocbf in (True, False):
            args = (hocbf, *x.tolist(), w, *consts)
            assert cbf_kernels._row(*args) == tuple(float(v) for v in cbf.row(*args))
        u, lo, hi = float(rng.uniform(-1, 30)), 0.0, float(rng.uniform(5, 25))
        for hocbf in (True, False):
            box = (hocbf, u, lo, hi, 3.5, 1.5)
            assert cbf_kernels.command_box(*box) == cbf.command_box(*box)


def test_importing_a_kernel_module_compiles_nothing():
    """Compiling is one explicit step (``warm_kernels``), not a side effect of an import."""
    code = (
        "from bullet_cbf import backup_kernels, cbf_kernels\n"
        "from bullet_cbf.world import kernels as wk\n"
        "import bullet_cbf.sim\n"
        "ds = [getattr(m, n) for m in (cbf_kernels, backup_kernels, wk) for n in dir(m)]\n"
        "print(sum(len(d.signatures) for d in ds if hasattr(d, 'signatures')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0"
