"""Intelligent Driver Model (Treiber, Hennecke & Helbing 2000): a car-following baseline.

Registered as ``idm``.  The shipped ``controllers/idm.py`` is the example to copy of a
controller built on this one (a subclass, loaded by its file path);
``controllers/template.py`` is one written from scratch.

IDM acceleration towards the desired speed v0 with a leader at gap g:

    a_idm = a [1 − (v/v0)^δ − (g*/g)²],   g* = s0 + max(0, v T + v Δv / (2√(a b)))

where Δv = v − v_leader is the closing speed.  Without a leader the last term is 0.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from bullet_cbf.control import Controller, Decision, Params
from bullet_cbf.observation import Observation


class IdmParams(Params):
    v0: float | None = Field(None, gt=0.0, description="Desired speed [m/s]; None = nominal")
    T: float = Field(1.5, gt=0.0, description="Desired time headway [s]")
    s0: float = Field(2.0, ge=0.0, description="Jam distance, bumper to bumper [m]")
    a: float = Field(1.5, gt=0.0, description="Maximum acceleration [m/s²]")
    b: float = Field(2.0, gt=0.0, description="Comfortable deceleration [m/s²]")
    delta: float = Field(4.0, gt=0.0, description="Acceleration exponent [-]")
    length: float = Field(4.5, gt=0.0, description="Car length, centre gap minus this [m]")
    cone_deg: float = Field(
        15.0, gt=0.0, lt=90.0, description="Half-angle of the look-ahead cone [deg]"
    )


class Idm(Controller):
    """Follow the nearest car ahead (within a cone along the own tangent) with IDM."""

    Params = IdmParams

    def leader(self, obs: Observation) -> tuple[float, float] | None:
        """(centre distance ahead [m], leader speed along our tangent [m/s]) or None."""
        t = np.asarray(obs.me.tangent, dtype=float)
        cos_cone = np.cos(np.radians(self.params.cone_deg))
        best = None
        for est in obs.others.values():
            d = np.asarray(est.position, dtype=float) - obs.me.position
            dist = float(np.hypot(*d))
            ahead = float(d @ t)  # distance along our direction of travel
            # In the cone: ahead, and the angle between d and t below cone_deg.
            if ahead > 0.0 and ahead >= cos_cone * dist and (best is None or ahead < best[0]):
                # Only the leader's motion along our tangent closes or opens the gap.
                best = (ahead, float(np.asarray(est.velocity) @ t))
        return best

    def act(self, obs: Observation) -> Decision:
        p = self.params
        v0 = obs.nominal_speed if p.v0 is None else p.v0
        v = max(float(obs.me.speed), 0.0)
        free = 1.0 - (v / v0) ** p.delta  # free-road term: accelerate towards v0
        interaction = 0.0
        lead = self.leader(obs)
        if lead is not None:
            ahead, v_lead = lead
            gap = max(ahead - p.length, 0.1)  # bumper-to-bumper; 0.1 m avoids division by 0
            closing = v - v_lead
            desired_gap = p.s0 + max(0.0, v * p.T + v * closing / (2.0 * np.sqrt(p.a * p.b)))
            interaction = (desired_gap / gap) ** 2
        accel = p.a * (free - interaction)  # [m/s²]
        lo, hi = obs.speed_range
        # One control period of IDM acceleration; the low level tracks this speed.
        speed = float(np.clip(v + accel * obs.dt, lo, hi))
        info = {"accel": accel, "leader_gap": None if lead is None else lead[0] - p.length}
        return Decision(speed=speed, info=info)
