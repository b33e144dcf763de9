"""Hand-built observations for the unit tests of the controllers and the safety filter.

Imported by the test modules as ``observations`` (pytest puts ``tests/`` on the path).
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.observation import Estimate, Observation, SelfState

R = 5.0
"""Safety radius of the hand-built observations [m]."""
ALPHA = np.array([1.0, 0.05])
"""Their α [1/s]."""


def make_obs(
    position=(0.0, 0.0),
    tangent=(1.0, 0.0),
    speed=20.0,
    others=None,
    alpha=ALPHA,
    nominal=20.0,
    speed_range=(0.0, 25.0),
    learned=None,
    radius=R,
) -> Observation:
    """An Observation built by hand; ``others`` maps id → (position, velocity) [m, m/s].

    ``radius``: the safety radius R [m]; ``alpha`` [1/s].
    """
    t = np.asarray(tangent, dtype=float) / np.hypot(*tangent)
    me = SelfState(
        position=np.asarray(position, dtype=float),
        velocity=speed * t,
        speed=speed,
        heading=float(np.arctan2(t[1], t[0])),
        route_s=0.0,
        route_length=200.0,
        tangent=t,
        distance_to_merge=np.inf,
        speed_limit=30.0,
    )
    est = {
        k: Estimate(k, np.asarray(p, dtype=float), np.asarray(v, dtype=float), np.eye(4))
        for k, (p, v) in (others or {}).items()
    }
    return Observation(
        t=0.0,
        dt=0.05,
        vehicle="ego",
        me=me,
        others=est,
        nominal_speed=nominal,
        alpha=np.asarray(alpha, dtype=float),
        safety_radius=radius,
        speed_range=speed_range,
        learned=learned or {},
    )
