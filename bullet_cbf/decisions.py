"""The :class:`~bullet_cbf.control.Decision` of a CBF driver (``cbf_qp``, ``impact_aware``;
car by car or batched, in every barrier form): one home for what such a decision says —
the typed fields the simulation reads (the activity label, the nominal speed, the brake
form's override and certificate violation) and the ``info`` details for inspection."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from bullet_cbf.control import Decision


def active_ids(ids: list[str], idx: ArrayLike) -> tuple[str, ...]:
    """The ids of the rows ``idx``: the per-tick activity label (:attr:`Decision.active`)."""
    return tuple(ids[k] for k in np.asarray(idx, dtype=int))


def qp_decision(
    speed: float,
    feasible: bool,
    nominal: float,
    n_constraints: int,
    status: str,
    solve_time_us: float,
    active: tuple[str, ...],
    brake: bool | None = None,
    **info,
) -> Decision:
    """The :class:`~bullet_cbf.control.Decision` of a CBF-QP driver (``cbf_qp``,
    ``impact_aware``; car by car or batched): the answer ``speed`` [m/s], or, when the QP
    is infeasible, the fallback speed and ``brake``; ``info`` holds the counts, the
    solver's status and time, and ``info`` extras."""
    details = _details(n_constraints, active, status, solve_time_us, not feasible, speed, info)
    if feasible:
        return Decision(speed, nominal_speed=nominal, active=active, info=details)
    details["emergency_brake"] = brake
    return Decision(
        speed, True, emergency_brake=brake, nominal_speed=nominal, active=active, info=details
    )


def brake_decision(nominal, count, status, t_us, x, override, bound, bad, active, **info):
    """A ``brake``-form driver's :class:`~bullet_cbf.control.Decision`: never infeasible,
    never the emergency brake; ``override`` and ``certificate_violation`` (rows whose
    certificate even the brake fails: ``bad``) typed, ``info`` with the usual counts and
    ``certificate_bound`` [m/s], ``certificate_violations`` and the ``info`` extras."""
    certificate = {"certificate_bound": float(bound), "certificate_violations": int(bad)}
    details = _details(count, active, status, t_us, False, float(x), certificate | info)
    return Decision(
        float(x), emergency_brake=False, active=active, nominal_speed=nominal,
        override=bool(override), certificate_violation=bool(bad), info=details,
    )  # fmt: skip


def _details(count, active, status, t_us, infeasible, speed, extra) -> dict:
    """A CBF driver's ``info``: its row count, binding rows, solver status and time [µs],
    whether the QP was infeasible, the speed [m/s], and the ``extra`` fields."""
    return {
        "n_constraints": count,
        "n_active": len(active),
        "status": status,
        "solve_time_us": t_us,
        "infeasible": infeasible,
        "speed": speed,
        **extra,
    }
