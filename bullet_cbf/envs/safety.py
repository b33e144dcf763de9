"""CbfSafetyFilter: every action goes through the ego's CBF-QP before it is applied.

For the agent's desired speed a [m/s] the filter solves

    s* = argmin_s (s − a)²
         s.t.  row_k(s) ≥ 0   for every neighbour k the ego estimates (not behind)
               s in the command bounds

— the problem of the ``cbf_qp`` driver (:class:`~bullet_cbf.controllers.CbfQp`) with a in place
of its nominal speed, solved by that very controller (built once, re-solved each
tick; CasADi DAQP).  The rows are the ego's barrier form (``barrier``, default the
ego's own from the scenario, ``brake`` on the shipped ones since issue 26, ``hocbf``
before: ψ̇ + βψ + γψ³ ≥ 0 with ψ = ḣ + α·H(h), :mod:`bullet_cbf.cbf`); α [1/s] and
R_safe [m] are the ego's own unless ``alpha`` / ``safety_radius`` are given.  For
``hocbf`` the command bounds include the box of commands the speed-loop model can
follow, [u − 3.5, u + 1.5] m/s around the ego's speed u
(:func:`bullet_cbf.qp.command_bounds`).

**What is applied, and what "modified" means.**  The filter changes an action only
when a CBF row demands it:

* ``reason = None`` — the request, projected onto the command box, satisfies every
  row: the request itself is applied, unchanged (``modified`` False, ``delta`` 0).
  A request beyond the box is *not* cut to it: to the low level the two are the
  same command (its speed reference moves by ≤ 0.15 m/s up / 0.4 m/s down per tick
  and stays within [u − 2.4, u + 1.5] m/s, so a command past an end of the box and
  that end give the same wheel commands; ``tests/envs/test_safety.py`` checks it),
  and passing it keeps a filtered car identical to an unfiltered one wherever the
  filter does not intervene (the motion noise included).
* ``"clipped"`` — the QP is feasible and a CBF row binds: s* is applied, the
  nearest command that satisfies every row (``active`` names the binding
  neighbours).
* ``"infeasible_brake"`` — no command satisfies every row and the conflict is with
  cars ahead: emergency brake (command 0: the low level's anti-lock brake at
  ``decel_max``), as the ``cbf_qp`` driver and the paper do.
* ``"infeasible_least_violation"`` — no command satisfies every row and braking
  would make it worse (the unmet rows bound s from below): the least-violating
  command (:func:`bullet_cbf.qp.fallback`).
* ``"override"`` — ``barrier="brake"`` only (:mod:`bullet_cbf.backup`): the behaviour
  rows (hocbf's) cannot be met inside the braking-distance certificate's set, and the
  certificate overrides them: the behaviour's least-violating command clipped onto
  [0, certificate bound].  (A brake-form tick on which the behaviour rows fit but the
  certificate's bound binds is ``"clipped"``.)  The brake form is never infeasible, so
  it never reports the two ``infeasible_*`` reasons nor an emergency brake.

With ``barrier="brake"`` the command box is the behaviour's (hocbf's): a request
beyond its top is passed as it is where the certificate does not bind (its bound is
then the top of the speed range: the certificate saturates at v + 0.15 m/s, below the
box's top), and a request below the box brakes harder than the certificate needs.

``modified`` is True exactly when the applied command differs from the request
(|s − a| > ``tol``); ``reason`` is None then.  An infeasible tick on which the agent
already asked for 0 is not a modification, but ``infeasible`` and
``emergency_brake`` say what happened.

Where it runs: inside the control tick, on the
:class:`~bullet_cbf.observation.Observation` the simulation hands the ego's
controller — the ego's odometry and its trackers' estimates of the others at this
tick, never ground truth.  (The env's observation vector is not used: its
neighbour estimates are a tick older than the decision.)

``info["safety_filter"]`` on every step: ``modified``, ``reason``, ``delta`` = s − a
[m/s], ``infeasible``, ``emergency_brake``, ``requested`` = a and ``speed`` = s
[m/s], ``n_constraints`` and ``active`` (the ';'-joined ids of the binding
neighbours); ``override`` (the brake form overrode the behaviour rows this tick, whether
or not that changed the request), ``certificate_bound`` [m/s] (the brake form's upper
bound on the command; None in the other forms) and ``certificate_violations`` (rows
whose certificate even the brake fails: the car brakes).  On a tick where a scripted
event's ``set_controller`` has taken the ego's seat the filter does not run
(``requested`` and ``speed`` are None).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike

from bullet_cbf import control
from bullet_cbf.cbf import BARRIERS, DEFAULT_Q
from bullet_cbf.controllers.cbf_qp import CbfQp
from bullet_cbf.observation import Observation
from bullet_cbf.qp import command_bounds

REASONS = ("clipped", "infeasible_brake", "infeasible_least_violation", "override")
"""Why the filter changed an action (``info["safety_filter"]["reason"]``)."""

IDLE_REPORT: dict[str, Any] = {
    "modified": False,
    "reason": None,
    "delta": 0.0,
    "infeasible": False,
    "emergency_brake": False,
    "requested": None,
    "speed": None,
    "n_constraints": 0,
    "active": "",
    "override": False,
    "certificate_bound": None,
    "certificate_violations": 0,
}
"""The report of a tick on which the filter did not run (a scripted driver had the seat)."""


class CbfCertifier:
    """The filter itself: ``certify_action(obs, speed) -> (speed applied, report)``.

    A pure function of one car's observation and its desired speed [m/s]; used by
    :class:`CbfSafetyFilter` and by the multi-agent env's ``safety_filter``.
    """

    def __init__(
        self,
        *,
        alpha: ArrayLike | None = None,
        safety_radius: float | None = None,
        barrier: str | None = None,
        q: int = DEFAULT_Q,
        solver: str = "daqp",
        tol: float = 1e-6,
    ) -> None:
        self.alpha = None if alpha is None else np.asarray(alpha, dtype=float)
        """α used in the rows [1/s] (None: the car's own from the scenario)."""
        if self.alpha is not None and (self.alpha.ndim != 1 or np.any(self.alpha < 0)):
            raise ValueError("alpha: must be a list of values >= 0 [1/s]")
        if safety_radius is not None and not safety_radius > 0:
            raise ValueError("safety_radius: must be > 0 [m]")
        if barrier is not None and barrier not in BARRIERS:
            raise ValueError(f"barrier: {barrier!r} is not one of {', '.join(BARRIERS)}")
        self.safety_radius = safety_radius
        self.barrier = barrier
        """Barrier form of the rows (None: the car's own, ``obs.barrier``)."""
        self.tol = float(tol)
        """Smallest |s − a| reported as a modification [m/s]."""
        self.qp = CbfQp(q=q, solver=solver)

    def certify_action(self, obs: Observation, speed: float) -> tuple[float, dict[str, Any]]:
        """(command applied [m/s], report) for a desired ``speed`` given the car's ``obs``."""
        speed = float(speed)
        changes: dict[str, Any] = {"nominal_speed": speed}
        if self.alpha is not None:
            changes["alpha"] = self.alpha
        if self.safety_radius is not None:
            changes["safety_radius"] = float(self.safety_radius)
        if self.barrier is not None:
            changes["barrier"] = self.barrier
        posed = dataclasses.replace(obs, **changes)
        decision = self.qp.act(posed)
        infeasible = bool(decision.infeasible)
        brake = infeasible and decision.emergency_brake is not False
        override = bool(decision.override)
        if infeasible:
            applied = 0.0 if brake else float(decision.speed)
            reason = "infeasible_brake" if brake else "infeasible_least_violation"
        else:
            lo, hi = command_bounds(posed)
            boxed = min(max(speed, lo), hi)
            passes = abs(float(decision.speed) - boxed) <= self.tol
            applied = speed if passes else float(decision.speed)
            reason = None if passes else ("override" if override else "clipped")
        delta = applied - speed
        modified = abs(delta) > self.tol
        if not modified:  # the QP's round-off must not leak into an untouched action
            applied, delta, reason = speed, 0.0, None
        return applied, {
            "modified": modified,
            "reason": reason,
            "delta": delta,
            "infeasible": infeasible,
            "emergency_brake": brake,
            "requested": speed,
            "speed": applied,
            "n_constraints": int(decision.info.get("n_constraints", 0)),
            "active": ";".join(decision.active),
            "override": override,
            "certificate_bound": decision.info.get("certificate_bound"),
            "certificate_violations": int(decision.info.get("certificate_violations", 0)),
        }


def report_decision(report: dict[str, Any]) -> control.Decision:
    """The :class:`~bullet_cbf.control.Decision` a certifier's report stands for (the brake
    form's counters reach the simulation's ``override_steps`` and ``certificate_violations``
    as the ``cbf_qp`` driver's would)."""
    return control.Decision(
        report["speed"],
        infeasible=report["infeasible"],
        emergency_brake=report["emergency_brake"],
        active=report["active"],
        nominal_speed=report["requested"],
        override=bool(report["override"]),
        certificate_violation=bool(report["certificate_violations"]),
    )


class CbfSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter a policy's actions on a bullet_cbf env through the ego's CBF-QP.

    ``certify_action(obs, speed)`` is the filter itself (:class:`CbfCertifier`); the
    wrapper installs it in the env's ego seat so that it runs inside the tick, and
    reports each step in ``info["safety_filter"]``.
    """

    def __init__(self, env: gym.Env, **options: Any) -> None:
        """``options``: those of :class:`CbfCertifier` (``alpha``, ``safety_radius``,
        ``barrier``, ``q``, ``solver``, ``tol``)."""
        self.certifier = CbfCertifier(**options)
        # Recorded so that env.spec can rebuild the wrapped env (gymnasium.make(spec)).
        if options.get("alpha") is not None:
            options["alpha"] = [float(x) for x in np.ravel(options["alpha"])]
        gym.utils.RecordConstructorArgs.__init__(self, **options)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        # a ScenarioEnv, known by its ego seat (this module may not import the env's,
        # which imports it through the seats)
        if not hasattr(getattr(base, "seat", None), "speed_filter"):
            raise TypeError(f"CbfSafetyFilter needs a bullet_cbf env, got {type(base).__name__}")
        if base.seat.speed_filter is not None:
            raise ValueError("this env already has a safety filter")
        self.tol = self.certifier.tol
        self._base = base
        base.seat.speed_filter = self._filter

    def certify_action(self, obs: Observation, speed: float) -> tuple[float, dict[str, Any]]:
        """(command applied [m/s], report) for a desired ``speed`` given the ego's ``obs``."""
        return self.certifier.certify_action(obs, speed)

    def _filter(self, obs: Observation, speed: float) -> tuple[float, dict[str, Any]]:
        return self.certify_action(obs, speed)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        if self._base.seat.speed_filter is None:  # re-armed after close()
            self._base.seat.speed_filter = self._filter
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["safety_filter"] = dict(self._base.seat.filter_report or IDLE_REPORT)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self._base.seat.speed_filter == self._filter:
            self._base.seat.speed_filter = None
        super().close()
