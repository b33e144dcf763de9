"""CBF-QP driver: follow the nominal speed unless a parametric CBF says otherwise.

The surrounding drivers of the paper (Sec. II-A, Def. 2; Sec. IV-B) decide, each
control tick, their commanded speed s [m/s] along their route tangent t_i:

    min_s  (s − s̄)²
    s.t.   row_k(s) ≥ 0                for every car k in sensing range (not behind)
           s in the command bounds     (``obs.speed_range``; ``hocbf``: and the box
                                        the speed loop can follow)

with the car's own safety behaviour vector α [1/s] (``obs.alpha``) and h scaled by
R² (:mod:`bullet_cbf.cbf`).  The row is the car's barrier form (``obs.barrier``):
``paper`` — ḣ_ik(s) + α·H(h_ik) ≥ 0 with v_i = s·t_i; ``hocbf`` (default) — the
same ψ_ik = ḣ_ik + α·H(h_ik) enforced at acceleration level,
ψ̇_ik(s) + βψ_ik + γψ_ik³ ≥ 0 (:func:`bullet_cbf.cbf.row`).  Neighbours are the
*estimates* in ``obs.others``.

Where the acceleration limits live: NOT in this QP.  Per-tick bounds
s ∈ s_prev ± a_max·dt made the QP infeasible on most ticks near a merge in the
kinematic prototype that preceded this simulator (thousands of emergency-brake
ticks, deadlock),
whereas the paper treats infeasibility as a rare, noise-driven event.  The low
level already limits what the car can do (≈3 m/s² drive, ≈6–8 m/s² braking), so
the QP states only what is safe to *want*; the speed range is its only bound, and
every infeasible tick reported is a genuine conflict of the CBF rows.

Infeasible ⇒ ``Decision(speed=0.0, infeasible=True)``: the low level treats it as
an emergency brake (the paper's fallback).  In the ``brake`` form (:mod:`bullet_cbf.backup`)
no tick is infeasible: the braking-distance certificates are hard upper bounds that always
admit the brake command, the hocbf rows are the behaviour, and a tick at which they cannot
be met inside the certificate's set is an *override* (``Decision.override``).

How it is solved (``solver``): the QP has one variable, so its feasible set is an
interval and the answer is s̄ clipped onto it.  The default ``"interval"`` computes
exactly that, and the simulation hands every such driver of a tick to one
:meth:`CbfQp.act_batch` call (rows for all drivers as (G, n) arrays,
:func:`bullet_cbf.qp.tick_rows`); ``tests/test_tick_arrays.py`` checks it against each
car's own ``act`` and against CasADi's DAQP (within 1e-6 m/s) on every tick of two
runs.  A CasADi conic plugin (``"daqp"``, ``"qpoases"``, ...) solves car by car.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import Field

from bullet_cbf import backup, backup_kernels, cbf_kernels
from bullet_cbf.cbf import BOX_ABOVE, BOX_BELOW, DEFAULT_Q
from bullet_cbf.control import Controller, Decision, Params
from bullet_cbf.decisions import active_ids, brake_decision, qp_decision
from bullet_cbf.observation import Observation, TickArrays
from bullet_cbf.qp import (
    Solver,
    SpeedQp,
    command_bounds,
    fallback,
    observation_rows,
    padded_alpha,
    solve_closed_form,
    tick_rows,
    violated,
)


class CbfQpParams(Params):
    """Parameters of :class:`CbfQp`."""

    q: int = Field(DEFAULT_Q, ge=1, le=6, description="Terms of the basis H = [h, h³, …] [-]")
    solver: Literal["interval"] | Solver = Field(
        "interval",
        description="'interval': the exact closed form (the feasible set of the 1-D QP is "
        "an interval), every such driver of the tick in one vectorised call; or a CasADi "
        "conic plugin, one solve per car (see bullet_cbf.qp)",
    )
    active_tol: float = Field(
        1e-6,
        gt=0.0,
        description="A CBF row is active when its margin ≤ active_tol·(1 + |c_k|) [1/s]",
    )


class CbfQp(Controller):
    """Minimum-deviation parametric CBF-QP over the speed along the route.

    ``info`` per tick: ``nominal_speed`` and ``speed`` [m/s], ``n_constraints``,
    ``n_active`` and ``active`` (';'-joined ids of the neighbours whose CBF row binds
    at the solution: the ground-truth activity label scored by the causality
    tests), ``infeasible``, ``status`` (solver) and ``solve_time_us`` [µs].
    """

    Params = CbfQpParams

    def __init__(self, **params) -> None:
        super().__init__(**params)
        interval = self.params.solver == "interval"
        self.qp = None if interval else SpeedQp(solver=self.params.solver)

    def act(self, obs: Observation) -> Decision:
        if obs.barrier == backup.BRAKE:
            return self._act_brake(obs)
        lo, hi = command_bounds(obs)
        nominal = float(obs.nominal_speed)
        # Own α padded to q terms (α = [γ] is the linear κ = γh).
        ids, a, c = observation_rows(obs, padded_alpha(obs.alpha, self.params.q))
        # (s − s̄)² = s² − 2 s̄ s + const ⇒ ½h s² + g s with h = 2, g = −2 s̄.
        if self.qp is None:
            res = solve_closed_form(2.0, -2.0 * nominal, a, c, lo, hi)
        else:
            res = self.qp.solve(2.0, -2.0 * nominal, a, c, lo, hi)
        row = (nominal, len(ids), res.status, res.solve_time_us)
        if not res.feasible:
            speed, brake = fallback(a, c, lo, hi)
            # the rows it cannot meet are what drives the car now (the activity label)
            return qp_decision(speed, False, *row, active_ids(ids, violated(a, c, speed)), brake)
        return qp_decision(res.x, True, *row, active_ids(ids, res.active(self.params.active_tol)))

    def _act_brake(self, obs: Observation) -> Decision:
        """:meth:`act` in the ``brake`` form: certificate hard, behaviour rows when they fit."""
        t0 = time.perf_counter()
        lbx, ubx = command_bounds(obs)  # the behaviour's box (hocbf's)
        nominal = float(obs.nominal_speed)
        ids, a, c = observation_rows(obs, padded_alpha(obs.alpha, self.params.q))

        bound, bad = backup_kernels.observation_bound(obs)
        x, override, label, status = backup.decide(
            self.qp, 2.0, -2.0 * nominal, a, c, lbx, ubx, float(obs.speed_range[0]), bound,
            self.params.active_tol,
        )  # fmt: skip
        return brake_decision(nominal, len(ids), status, (time.perf_counter() - t0) * 1e6,
                                     x, override, bound, bad, active_ids(ids, label))  # fmt: skip

    def batch_key(self) -> tuple | None:
        """Interval drivers with the same q and tolerance decide together (one call a tick).

        A subclass that overrides :meth:`act` but not :meth:`act_batch` decides alone,
        through its own ``act`` (the batch would not know of its change)."""
        if self.params.solver != "interval":
            return None
        cls = type(self)
        if cls.act is not CbfQp.act and cls.act_batch.__func__ is CbfQp.act_batch.__func__:
            return None
        return (self.params.q, self.params.active_tol)

    @classmethod
    def act_batch(
        cls, controllers: Sequence[CbfQp], view: TickArrays, cars: np.ndarray
    ) -> list[Decision]:
        """:meth:`act` of every car in ``cars`` at once: their rows as (G, n) arrays
        (:func:`bullet_cbf.qp.tick_rows`) and their QPs in one numba kernel
        (:func:`bullet_cbf.cbf_kernels.closed_forms`) — the same answers as the closed form
        car by car."""

        t0 = time.perf_counter()
        par = controllers[0].params
        form = view.barrier[cars[0]]
        alpha = np.array([padded_alpha(view.alpha[i], par.q) for i in cars])
        rows, a, c = tick_rows(view, cars, alpha, form)
        nominal = view.nominal_speed[cars]
        if form == backup.BRAKE:
            return _brake_batch(view, cars, rows, a, c, nominal, par.active_tol, t0)
        # cbf.command_box, the feasible intervals, the clipped nominal speed, the binding rows
        lo, hi = (float(v) for v in view.speed_range)  # floats: the one compiled signature
        lbx, ubx, _, _, x, ok, active = cbf_kernels.closed_forms(
            form != "paper", rows, a, c, cbf_kernels.c_array(view.speed[cars]), lo, hi,
            cbf_kernels.c_array(nominal), float(par.active_tol), BOX_BELOW, BOX_ABOVE,
        )  # fmt: skip
        t_us = (time.perf_counter() - t0) * 1e6 / len(cars)
        ids = view.ids
        by_name = sorted(range(len(ids)), key=ids.__getitem__)

        def label(mask) -> tuple[str, ...]:  # the ids, in act()'s (sorted) order
            return tuple(ids[k] for k in by_name if mask[k])

        out = []
        # plain Python lists from here: per-element numpy indexing costs more than the maths
        for g, (act, good, xg, nom, count) in enumerate(
            zip(active.tolist(), ok.tolist(), x.tolist(), nominal.tolist(),
                rows.sum(axis=1).tolist(), strict=True)
        ):  # fmt: skip
            row = (nom, count, "closed form" if good else "empty interval", t_us)
            if not good:
                m = rows[g]
                speed, brake = fallback(a[g, m], c[g, m], float(lbx[g]), float(ubx[g]))
                unmet = np.zeros(len(ids), dtype=bool)
                unmet[np.flatnonzero(m)[violated(a[g, m], c[g, m], speed)]] = True
                out.append(qp_decision(speed, False, *row, label(unmet), brake))
                continue
            out.append(qp_decision(xg, True, *row, label(act)))
        return out


def _brake_batch(view, cars, rows, a, c, nominal, tol, t0) -> list[Decision]:
    """:meth:`CbfQp.act_batch` in the ``brake`` form: the certificate bounds of every car
    (:func:`bullet_cbf.backup_kernels.tick_bounds`) and the lexicographic closed forms."""
    from bullet_cbf.qp import BEHIND_COS

    lo, hi = (float(v) for v in view.speed_range)
    live, pos, vel, _ = view.estimates.dense()
    arrays = (cbf_kernels.c_array(x) for x in (pos, vel, view.position, view.tangent, view.speed,
                                           view.safety_radius))  # fmt: skip
    bound, bad = backup_kernels.tick_bounds(
        cbf_kernels.c_array(cars, np.int64), cbf_kernels.c_array(live, np.bool_), *arrays,
        float(view.dt), lo, hi, BEHIND_COS, *backup.constants(),
    )  # fmt: skip
    x, override, label = backup_kernels.closed_forms(
        rows, a, c, cbf_kernels.c_array(view.speed[cars]), lo, hi, cbf_kernels.c_array(nominal),
        float(tol), BOX_BELOW, BOX_ABOVE, bound,
    )  # fmt: skip
    t_us = (time.perf_counter() - t0) * 1e6 / len(cars)
    ids = view.ids
    by_name = sorted(range(len(ids)), key=ids.__getitem__)
    out = []
    for g, count in enumerate(rows.sum(axis=1).tolist()):
        names = tuple(ids[k] for k in by_name if label[g, k])
        status = "override" if override[g] else "closed form"
        out.append(brake_decision(
            float(nominal[g]), count, status, t_us, x[g], override[g], bound[g], bad[g], names,
        ))  # fmt: skip
    return out
