"""Nominal driver: cruise at the set speed, slowing for curves (no safety constraint)."""

from __future__ import annotations

from bullet_cbf.control import Controller
from bullet_cbf.observation import Observation


class Nominal(Controller):
    """Desired speed = the car's nominal speed capped by the curvature limit [m/s]."""

    def act(self, obs: Observation) -> float:
        return obs.nominal_speed
