"""Shared QP building blocks of the safety controllers: the 1-D speed QP.

Every CBF controller in bullet_cbf decides one number, its speed s [m/s] along its
route tangent, so each tick solves

    min_s  ½ h s² + g s
    s.t.   lbx ≤ s ≤ ubx                    (speed range [m/s])
           a_k s ≥ c_k,  k = 1..n           (CBF rows, [1/s]; see
                                             :func:`bullet_cbf.cbf.row`)

with h > 0.  :class:`SpeedQp` builds a CasADi conic solver for this problem ONCE and
re-solves it each tick with new numbers; :func:`solve_closed_form` solves the same problem
exactly — the feasible set of a 1-D problem is an interval, so the answer is the
unconstrained minimiser −g/h projected onto it.  The closed form is the reference of the
tests and the documentation of what the solver must return; the conic plugin is DAQP by
default (README, "Benchmarks", :mod:`bullet_cbf.bench.qp`).  Many cars' rows and intervals
at once are numba kernels (:mod:`bullet_cbf.cbf_kernels`).

Feasibility is decided twice: the solver's own return status must be a success
AND the returned s must satisfy every row and bound within ``tol`` (scaled by
1 + |c_k|, [1/s]).  The second check catches solvers that report success on a problem
they have only approximately solved.
"""

from __future__ import annotations

import contextlib
import io
import time
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from bullet_cbf import cbf_kernels
from bullet_cbf.cbf import (
    BOX_ABOVE,
    BOX_BELOW,
    DEFAULT_Q,
    HOCBF_BETA,
    HOCBF_GAMMA,
    SPEED_LOOP_GAIN,
)
from bullet_cbf.control import ControllerError
from bullet_cbf.observation import Observation, TickArrays

PAD_ROW_BOUND = -1e9
"""Lower bound of a padding row 0·s ≥ −1e9 (trivially satisfied) [1/s]."""

SOLVER_OPTIONS: dict[str, dict] = {
    # error_on_fail False everywhere: an infeasible tick is an answer, not an error.
    "daqp": {"error_on_fail": False},
    # Dense, no Schur complement: the problem has one variable, so every sparse
    # or Schur machinery is pure overhead.  printLevel none keeps logs clean.
    "qpoases": {"printLevel": "none", "sparse": False, "schur": False, "error_on_fail": False},
    "osqp": {
        "error_on_fail": False,
        # polish=False: OSQP's polisher prints to stdout even when not verbose.
        "osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": False},
    },
    "qrqp": {
        "error_on_fail": False,
        "print_iter": False,
        "print_header": False,
        "print_info": False,
    },
}
"""CasADi conic plugins measured by :mod:`bullet_cbf.bench.qp` and their options."""

Solver = Literal["daqp", "qpoases", "osqp", "qrqp"]
"""A conic plugin of :data:`SOLVER_OPTIONS`: the type of a controller's ``solver`` parameter."""

DEFAULT_SOLVER: Solver = "daqp"

_DAQP_EXIT = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
              -4: "iteration limit", -5: "nonconvex", -6: "overdetermined"}  # fmt: skip


@dataclass(frozen=True)
class QpResult:
    """Outcome of one speed-QP solve."""

    x: float
    """Solution s [m/s], clipped onto [lbx, ubx] when feasible; otherwise the
    solver's last iterate (NaN from the closed form or a solver error)."""
    feasible: bool
    """Solver reported success AND the constraints hold at ``x`` within tolerance."""
    status: str
    """Solver return status (or ``closed form`` / ``empty interval``)."""
    solve_time_us: float
    """Wall time of the solve including packing/unpacking the numbers [µs]."""
    margin: NDArray
    """a_k x − c_k per row [1/s] (the CBF constraint values at the solution)."""
    c: NDArray
    """Row bounds c_k [1/s] (the scale of the relative tolerances)."""

    def active(self, tol: float = 1e-6) -> NDArray:
        """Indices of the rows binding at the solution: margin ≤ tol·(1 + |c_k|)."""
        return np.flatnonzero(self.margin <= tol * (1.0 + np.abs(self.c)))


def feasible_intervals(
    a: ArrayLike, c: ArrayLike, lbx: float, ubx: float, zero: float = 1e-12
) -> tuple[NDArray, NDArray]:
    """{s ∈ [lbx, ubx] : a_k s ≥ c_k ∀k} as (lo, hi) per problem; lo > hi ⇒ empty.

    Rows run along the last axis, problems along the leading ones.  A row with
    |a_k| ≤ ``zero`` [1/m] does not depend on s: satisfied (c_k ≤ 0; c_k = −inf
    is a disabled row) or the set is empty, returned as (inf, −inf).
    """

    return cbf_kernels.feasible_intervals(a, c, lbx, ubx, zero)


def feasible_interval(a: ArrayLike, c: ArrayLike, lbx: float, ubx: float) -> tuple[float, float]:
    """The feasible interval (lo, hi) of one problem; see :func:`feasible_intervals`."""
    lo, hi = feasible_intervals(a, c, lbx, ubx)
    return float(lo), float(hi)


def least_violation(a: ArrayLike, c: ArrayLike, lbx: float, ubx: float) -> float:
    """The s ∈ [lbx, ubx] that minimises the largest violation of a_k s ≥ c_k, in m/s.

    Each row with a_k ≠ 0 is a bound on s (lower for a_k > 0, upper for a_k < 0);
    when the largest lower bound L exceeds the smallest upper bound U the best
    compromise is their midpoint, and a bound beyond the box pins s to the box's
    end on that side.  Rows with a_k ≈ 0 cannot be helped by s and are ignored.
    The fallback of an infeasible CBF-QP (:func:`fallback`).
    """
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    live = np.abs(a) > 1e-12
    bound = np.divide(c, a, out=np.zeros_like(c), where=live)
    low = np.max(bound[live & (a > 0)], initial=-np.inf)
    high = np.min(bound[live & (a < 0)], initial=np.inf)
    if np.isinf(low) and np.isinf(high):
        return float(lbx)
    s = high if np.isinf(low) else low if np.isinf(high) else 0.5 * (low + high)
    return float(min(max(s, lbx), ubx))


def fallback(a: ArrayLike, c: ArrayLike, lbx: float, ubx: float) -> tuple[float, bool]:
    """What a car does when its CBF-QP is infeasible: (command [m/s], emergency brake?).

    The paper's fallback is the emergency brake.  It is right when the conflict is
    with cars ahead (their rows bound s from above): then the least violation
    (:func:`least_violation`) is the bottom of the box, and the car brakes with
    full torque.  When braking would make it worse — the rows that cannot be met
    bound s from below, e.g. against a car closing from behind — the car takes
    the least-violating command instead (still flagged infeasible).
    """
    s = least_violation(a, c, lbx, ubx)
    if s <= lbx + 1e-9:
        return 0.0, True
    return s, False


def violated(a: ArrayLike, c: ArrayLike, s: float, tol: float = 1e-6) -> NDArray:
    """Indices of the rows a_k s ≥ c_k that ``s`` violates (by more than tol·(1 + |c_k|))."""
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    return np.flatnonzero(a * s - c < -tol * (1.0 + np.abs(c)))


def solve_closed_form(
    h: float, g: float, a: ArrayLike, c: ArrayLike, lbx: float, ubx: float
) -> QpResult:
    """Exact solution of min ½h s² + g s s.t. lbx ≤ s ≤ ubx, a_k s ≥ c_k (h > 0).

    The objective is a parabola with vertex −g/h and the feasible set an interval,
    so the minimiser is the vertex clipped onto the interval.
    """
    t0 = time.perf_counter()
    lo, hi = feasible_interval(a, c, lbx, ubx)
    if lo > hi:
        x, ok, status = np.nan, False, "empty interval"
    else:
        x, ok, status = min(max(-g / h, lo), hi), True, "closed form"
    a, c = np.asarray(a, dtype=float), np.asarray(c, dtype=float)
    margin = a * x - c if np.isfinite(x) else np.full_like(c, np.nan)
    return QpResult(x, ok, status, (time.perf_counter() - t0) * 1e6, margin, c)


class SpeedQp:
    """The 1-D speed QP as a CasADi conic solver, built once and re-solved each tick.

    The solver has room for ``max_rows`` constraint rows; unused rows are padded
    with 0·s ≥ −1e9.  More rows than that rebuild the solver once with twice the
    room (rare: neighbours are limited to sensing range).  The conic is wrapped in a
    CasADi Function of ONE packed parameter vector [h, g, a (n), c (n), lbx, ubx],
    evaluated through a FunctionBuffer bound to that numpy vector and a result array:
    no conversion to and from DM per call (≈ 10 µs against ≈ 70 µs for
    ``Function.__call__``; the same numbers and stats, test_qp.py)."""

    def __init__(self, max_rows: int = 16, solver: str = DEFAULT_SOLVER, tol: float = 1e-6) -> None:
        if solver not in SOLVER_OPTIONS:
            raise ValueError(f"unknown QP solver '{solver}' (known: {', '.join(SOLVER_OPTIONS)})")
        self.solver = solver
        self.tol = tol
        """Feasibility tolerance on rows and bounds, relative to 1 + |c_k| [1/s]."""
        self.last_problem: tuple | None = None
        """(h, g, a, c, lbx, ubx) of the last solve, for replay (bench, debugging)."""
        self._build(max_rows)

    def _build(self, rows: int) -> None:
        self.max_rows = rows
        # CasADi routes its plugins' printing (qpOASES' licence banner, printed
        # whatever printLevel) through Python's sys.stdout: swallow it here.
        with contextlib.redirect_stdout(io.StringIO()):
            conic = ca.conic(
                "speed_qp",
                self.solver,
                {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity.dense(rows, 1)},
                SOLVER_OPTIONS[self.solver],
            )
            p = ca.MX.sym("p", 2 * rows + 4)
            sol = conic(
                h=p[0],
                g=p[1],
                a=p[2 : 2 + rows],
                lba=p[2 + rows : 2 + 2 * rows],
                uba=ca.DM.inf(rows),
                lbx=p[2 + 2 * rows],
                ubx=p[3 + 2 * rows],
            )
            self._fn = ca.Function("speed_qp_packed", [p], [sol["x"]])
            self._buf, self._out = np.zeros(2 * rows + 4), np.zeros(1)
            self._fbuf, self._eval = self._fn.buffer()
            self._fbuf.set_arg(0, memoryview(self._buf))
            self._fbuf.set_res(0, memoryview(self._out))
            # qpOASES allocates (and prints its banner) on the first evaluation:
            # do it here, silenced, so that no tick pays the one-off cost.
            self.solve(2.0, 0.0, np.zeros(0), np.zeros(0), 0.0, 1.0)

    def _pack(
        self, h: float, g: float, a: ArrayLike, c: ArrayLike, lbx: float, ubx: float
    ) -> tuple[NDArray, NDArray]:
        """Write one problem into the parameter vector (more rows than room: rebuild)."""
        a = np.asarray(a, dtype=float).ravel()
        c = np.asarray(c, dtype=float).ravel()
        n = a.size
        if n > self.max_rows:
            self._build(max(n, 2 * self.max_rows))
        self.last_problem = (h, g, a, c, lbx, ubx)
        rows, buf = self.max_rows, self._buf
        buf[0], buf[1] = h, g
        buf[2 : 2 + n] = a
        buf[2 + n : 2 + rows] = 0.0
        buf[2 + rows : 2 + rows + n] = c
        buf[2 + rows + n : 2 + 2 * rows] = PAD_ROW_BOUND
        buf[2 + 2 * rows], buf[3 + 2 * rows] = lbx, ubx
        return a, c

    def solve(
        self, h: float, g: float, a: ArrayLike, c: ArrayLike, lbx: float, ubx: float
    ) -> QpResult:
        """Solve min ½h s² + g s s.t. lbx ≤ s ≤ ubx, a_k s ≥ c_k; see :class:`QpResult`."""

        t0 = time.perf_counter()
        a, c = self._pack(h, g, a, c, lbx, ubx)
        # qpOASES' failure flag fails the wrapping Function on an infeasible QP (error_on_fail
        # covers direct calls only; its stats are still filled in); so does a plugin's error
        try:
            self._eval()
            failed = self._fbuf.ret() != 0
        except RuntimeError:
            failed = True
        x = np.nan if failed else float(self._out[0])
        stats = self._fbuf.stats()
        t_us = (time.perf_counter() - t0) * 1e6
        margin = np.empty(a.size)  # verify: the solver's word is necessary, not sufficient
        x, feasible = cbf_kernels.qp_verdict(
            bool(stats.get("success", False)), cbf_kernels.c_array(a), cbf_kernels.c_array(c), x,
            float(lbx), float(ubx), float(self.tol), margin,
        )  # fmt: skip
        status = stats.get("return_status", "")
        status = _DAQP_EXIT.get(status, str(status)) if isinstance(status, int) else str(status)
        return QpResult(x, feasible, status, t_us, margin, c)


def padded_alpha(alpha: ArrayLike, q: int = DEFAULT_Q) -> NDArray:
    """α [1/s] as a q-vector: shorter α get zero high-order terms (α = [γ] is κ = γh).

    Longer α are a user error (:class:`ControllerError`): dropping terms would
    silently change the driver.
    """
    alpha = np.atleast_1d(np.asarray(alpha, dtype=float))
    if alpha.size > q:
        raise ControllerError(f"alpha has {alpha.size} terms but the basis H has q = {q}")
    # np.pad costs ~30 µs; this runs for every target on every tick.
    return alpha if alpha.size == q else np.concatenate((alpha, np.zeros(q - alpha.size)))


def observation_rows(
    obs: Observation,
    alpha: ArrayLike,
    ids: list[str] | None = None,
    responsible: bool = True,
    barrier: str | None = None,
) -> tuple[list[str], NDArray, NDArray]:
    """CBF rows of the observing car against its neighbours: (ids, a, c), a_k s ≥ c_k.

    ``barrier`` (default: the car's own, ``obs.barrier``) says which form
    (:mod:`bullet_cbf.cbf`): ``"paper"`` — row k is ḣ_ik(s) + α·H(h_ik) ≥ 0 for
    v_i = s·t_i (paper Def. 2), a [1/m] and c [1/s]; ``"hocbf"`` — row k is
    ψ̇_ik(s) + βψ_ik + γψ_ik³ ≥ 0 through the speed-loop model (:func:`~bullet_cbf.cbf.row`),
    a [1/(m s)] and c [1/s²].  Neighbour k enters with its estimated position,
    velocity (and, for ``hocbf``, acceleration).  ``ids`` defaults to every car in
    ``obs.others`` (already limited to sensing range), in sorted order so that equal
    observations give equal problems.  With ``responsible`` (default) the cars behind
    are dropped (:func:`behind`).
    """
    ids = sorted(obs.others) if ids is None else ids
    if not ids:
        return [], np.zeros(0), np.zeros(0)
    p = np.array([obs.others[k].position for k in ids], dtype=float)
    if responsible:
        keep = ahead(obs, p)
        ids, p = [k for k, f in zip(ids, keep, strict=True) if f], p[keep]
    if not ids:
        return [], np.zeros(0), np.zeros(0)

    v = np.array([obs.others[k].velocity for k in ids], dtype=float)
    me, form = obs.me, obs.barrier if barrier is None else barrier
    hocbf = form != "paper"
    acc = np.array([obs.others[k].acceleration for k in ids], dtype=float) if hocbf else v
    a, c = cbf_kernels.car_rows(
        hocbf, cbf_kernels.c_array(me.position), cbf_kernels.c_array(me.tangent), float(me.speed),
        float(me.curvature), p, v, acc, cbf_kernels.c_array(alpha), float(obs.safety_radius) ** 2,
        HOCBF_BETA, HOCBF_GAMMA, SPEED_LOOP_GAIN,
    )  # fmt: skip
    return ids, a, c


def tick_rows(
    view: TickArrays, cars: ArrayLike, alpha: ArrayLike, barrier: str, responsible: bool = True
) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`observation_rows` of cars ``view.ids[cars[g]]`` (α ``alpha[g]``) at once:
    (rows, a, c), (G, n) each; no row of g for k (itself, untracked, behind) is False, 0, −inf.
    One pass of the numba kernel :func:`bullet_cbf.cbf_kernels.tick_rows` (same arithmetic)."""

    live, *dense = view.estimates.dense()
    arrays = (cbf_kernels.c_array(x) for x in (*dense, view.position, view.tangent, view.speed,
              view.curvature, view.safety_radius, alpha))  # fmt: skip
    return cbf_kernels.tick_rows(
        barrier != "paper", responsible, cbf_kernels.c_array(cars, np.int64),
        cbf_kernels.c_array(live, np.bool_), *arrays, BEHIND_COS, HOCBF_BETA, HOCBF_GAMMA,
        SPEED_LOOP_GAIN,
    )  # fmt: skip


def command_bounds(obs: Observation, barrier: str | None = None) -> tuple[float, float]:
    """Bounds of the car's command [m/s]: its speed range, and for ``hocbf`` the box of
    commands the speed-loop model can follow (:func:`bullet_cbf.cbf.command_box`)."""

    form = obs.barrier if barrier is None else barrier
    lo, hi = obs.speed_range
    return cbf_kernels.command_box(
        form != "paper", float(obs.me.speed), float(lo), float(hi),
        BOX_BELOW, BOX_ABOVE,
    )  # fmt: skip


BEHIND_ANGLE = np.radians(110.0)
"""Neighbours whose bearing from a car's heading exceeds this are *behind* it [rad]."""
BEHIND_COS = float(np.cos(BEHIND_ANGLE))


def behind(p_i: ArrayLike, t_i: ArrayLike, p_k: ArrayLike) -> NDArray:
    """True for neighbours k behind car i (bearing from t_i beyond :data:`BEHIND_ANGLE`).

    Responsibility rule: a driver keeps its CBF constraint against every car ahead
    of or beside it, and leaves a car behind to that car's own constraint.  With
    both cars of a pair constrained (the pairwise CBF taken literally), a car
    with one car closing from behind and another ahead gets a lower and an upper
    speed bound at once: on the roundabout that made the CBF-QP infeasible on
    ~300 ticks per car and trial and the emergency brakes caused pile-ups; the
    paper describes infeasibility as a rare, noise-driven event.  A car beside
    (a merge) stays constrained both ways.
    """
    d = np.asarray(p_k, dtype=float) - np.asarray(p_i, dtype=float)
    dist = np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
    return np.sum(d * np.asarray(t_i, dtype=float), axis=-1) / dist < BEHIND_COS


def ahead(obs: Observation, p: ArrayLike) -> NDArray:
    """The neighbours at positions ``p`` that the observing car keeps rows against."""
    return ~behind(obs.me.position, obs.me.tangent, p)
