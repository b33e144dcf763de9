"""CbfSafetyFilter: every action goes through the ego's CBF-QP before it is applied.

For the agent's desired speed a [m/s] the filter applies

    s* = argmin_s (s − a)²
         s.t.  ḣ_ik(s) + α_i·H(h_ik) ≥ 0   for every neighbour k the ego estimates
               0 ≤ s ≤ speed_max

— the problem of the ``cbf_qp`` driver (``controllers/cbf_qp.py``) with a in place
of its nominal speed, solved by that very controller (built once, re-solved each
tick; CasADi DAQP, :class:`bullet_cbf.qp.SpeedQp`).  α_i [1/s] and R_safe [m] are
the ego's own from the scenario unless ``alpha`` / ``safety_radius`` are given.

Where and on what it runs: inside the control tick, on the
:class:`~bullet_cbf.observation.Observation` the simulation hands the ego's
controller — the ego's odometry and its trackers' estimates of the others at
this tick, never ground truth; the same information, at the same moment, on
which a ``cbf_qp`` ego would decide.  (The env's observation vector is not used:
its neighbour estimates are a tick older than the decision.)

Infeasible QP (no speed satisfies every row): as the ``cbf_qp`` driver and the
paper, the ego emergency-brakes (full brake torque).  Measured on the ramp, this
fallback collided less than applying the least-violating speed.

``info["safety_filter"]`` on every step: ``modified`` (|s* − a| > ``tol`` or
infeasible), ``delta`` = s* − a [m/s] (−a when braking), ``infeasible``,
``requested`` = a and ``speed`` = s* [m/s], ``n_constraints`` and ``active`` (the
';'-joined ids of the binding neighbours).  On a tick where a scripted event's
``set_controller`` has taken the ego's seat the filter does not run (``requested``
and ``speed`` are None).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike

from bullet_cbf import control
from bullet_cbf.cbf import DEFAULT_Q
from bullet_cbf.control import Decision
from bullet_cbf.envs.driving import ScenarioEnv
from bullet_cbf.observation import Observation


class CbfSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter a policy's actions on a bullet_cbf env through the ego's CBF-QP.

    ``certify_action(obs, speed)`` is the filter itself (a pure function of the
    ego's observation and a desired speed); the wrapper installs it in the
    env's ego driver so that it runs inside the tick, and reports each step.
    """

    def __init__(
        self,
        env: gym.Env,
        *,
        alpha: ArrayLike | None = None,
        safety_radius: float | None = None,
        q: int = DEFAULT_Q,
        solver: str = "daqp",
        tol: float = 1e-6,
    ) -> None:
        # Recorded so that env.spec can rebuild the wrapped env (gymnasium.make(spec)).
        gym.utils.RecordConstructorArgs.__init__(
            self,
            alpha=None if alpha is None else [float(x) for x in np.ravel(alpha)],
            safety_radius=safety_radius,
            q=q,
            solver=solver,
            tol=tol,
        )
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, ScenarioEnv):
            raise TypeError(f"CbfSafetyFilter needs a bullet_cbf env, got {type(base).__name__}")
        if base.speed_filter is not None:
            raise ValueError("this env already has a safety filter")
        self.alpha = None if alpha is None else np.asarray(alpha, dtype=float)
        """α used in the ego's rows [1/s] (None: the ego's own from the scenario)."""
        if self.alpha is not None and (self.alpha.ndim != 1 or np.any(self.alpha < 0)):
            raise ValueError("alpha: must be a list of values >= 0 [1/s]")
        if safety_radius is not None and not safety_radius > 0:
            raise ValueError("safety_radius: must be > 0 [m]")
        self.safety_radius = safety_radius
        self.tol = float(tol)
        """Smallest |s* − a| reported as a modification [m/s]."""
        self.qp = control.create("cbf_qp", {"q": q, "solver": solver})
        self._base = base
        self._report: dict[str, Any] | None = None
        base.speed_filter = self._filter

    def certify_action(self, obs: Observation, speed: float) -> tuple[float, dict[str, Any]]:
        """(safe speed s* [m/s], report) for a desired ``speed`` given the ego's ``obs``."""
        changes: dict[str, Any] = {"nominal_speed": float(speed)}
        if self.alpha is not None:
            changes["alpha"] = self.alpha
        if self.safety_radius is not None:
            changes["safety_radius"] = float(self.safety_radius)
        decision = self.qp.act(dataclasses.replace(obs, **changes))
        infeasible = bool(decision.infeasible)
        safe = 0.0 if infeasible else float(decision.speed)
        delta = safe - float(speed)
        modified = infeasible or abs(delta) > self.tol
        if not modified:  # the QP's round-off must not leak into an untouched action
            safe, delta = float(speed), 0.0
        return safe, {
            "modified": modified,
            "delta": delta,
            "infeasible": infeasible,
            "requested": float(speed),
            "speed": safe,
            "n_constraints": int(decision.info.get("n_constraints", 0)),
            "active": str(decision.info.get("active", "")),
        }

    def _filter(self, obs: Observation, speed: float) -> Decision:
        safe, report = self.certify_action(obs, speed)
        self._report = report
        info = {"nominal_speed": float(speed), "active": report["active"]}
        return Decision(safe, infeasible=report["infeasible"], info=info)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        if self._base.speed_filter is None:  # re-armed after close()
            self._base.speed_filter = self._filter
        self._report = None
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self._report = None
        obs, reward, terminated, truncated, info = self.env.step(action)
        report = self._report
        if report is None:  # a scripted event replaced the ego's driver this tick
            report = {
                "modified": False,
                "delta": 0.0,
                "infeasible": False,
                "requested": None,
                "speed": None,
                "n_constraints": 0,
                "active": "",
            }
        info["safety_filter"] = dict(report)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self._base.speed_filter == self._filter:
            self._base.speed_filter = None
        super().close()
