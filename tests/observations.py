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
    barrier="paper",
    curvature=0.0,
) -> Observation:
    """An Observation built by hand; ``others`` maps id → (position, velocity) [m, m/s]
    or (position, velocity, acceleration) [m, m/s, m/s²].

    ``radius``: the safety radius R [m]; ``alpha`` [1/s]; ``barrier`` the car's form
    (``paper`` by default: most hand-built cases state the paper's row);
    ``curvature`` of its route [1/m].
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
        curvature=curvature,
    )
    est = {}
    for k, (p, v, *acc) in (others or {}).items():
        a = np.asarray(acc[0] if acc else (0.0, 0.0), dtype=float)
        est[k] = Estimate(k, np.asarray(p, dtype=float), np.asarray(v, dtype=float), np.eye(4), a)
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
        barrier=barrier,
        learned=learned or {},
    )
