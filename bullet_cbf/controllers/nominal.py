"""Nominal driver: cruise at the set speed, slowing for curves (no safety constraint)."""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np

from bullet_cbf.control import Controller
from bullet_cbf.observation import Observation, TickArrays


class Nominal(Controller):
    """Desired speed = the car's nominal speed capped by the curvature limit [m/s]."""

    def act(self, obs: Observation) -> float:
        return obs.nominal_speed

    def batch_key(self) -> Hashable | None:
        """Every nominal driver decides in one call a tick (:meth:`act_batch`); a
        subclass with its own ``act`` decides alone, through it."""
        return () if type(self).act is Nominal.act else None

    @classmethod
    def act_batch(
        cls, controllers: Sequence[Nominal], view: TickArrays, cars: np.ndarray
    ) -> list[float]:
        """:meth:`act` of every car in ``cars``: its nominal speed (no observation built)."""
        return view.nominal_speed[cars].tolist()
