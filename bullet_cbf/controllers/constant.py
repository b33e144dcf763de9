"""Open-loop drivers: a constant speed, or a speed schedule over time."""

from __future__ import annotations

from pydantic import Field

from bullet_cbf.control import Controller, Params
from bullet_cbf.observation import Observation


class Constant(Controller):
    """Hold one desired speed [m/s] (curvature limit still applies unless disabled)."""

    class Params(Params):
        speed: float = Field(10.0, ge=0, le=40, description="Desired speed [m/s].")
        respect_curves: bool = Field(True, description="Cap by the curvature speed limit.")

    def act(self, obs: Observation) -> float:
        v = self.params.speed
        return min(v, obs.me.speed_limit) if self.params.respect_curves else v


class Scripted(Controller):
    """Piecewise-constant speed schedule: ``times`` [s] and ``speeds`` [m/s] (step at each time)."""

    class Params(Params):
        times: list[float] = Field(default_factory=lambda: [0.0])
        speeds: list[float] = Field(default_factory=lambda: [10.0])

    def act(self, obs: Observation) -> float:
        v = self.params.speeds[0]
        for t, s in zip(self.params.times, self.params.speeds, strict=False):
            if obs.t >= t:
                v = s
        return min(v, obs.me.speed_limit)
