"""What a controller receives each control tick: its own state and estimates of others.

Ground truth never appears here: ``others`` holds the observer's tracker outputs
(:mod:`bullet_cbf.perception.estimation`), and ``learned`` / ``causality`` hold what the ego's
learner publishes.  A controller is handed read-only views (mappings that cannot be
changed, arrays that cannot be written), so that nothing it does to its observation
reaches the log, the learner or another car; ``dict(obs.others)`` or ``np.array(a)`` is a
copy of its own.  Angles in rad, positions in m (world frame, x east, y north),
speeds in m/s.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bullet_cbf.cbf import DEFAULT_ALPHA

_ZERO2 = np.zeros(2)
_ZERO2.flags.writeable = False


@dataclass(frozen=True)
class SelfState:
    """The observing car's own state (from its odometry: exact by assumption)."""

    position: NDArray
    """(x, y) of the chassis centre [m]."""
    velocity: NDArray
    """(vx, vy) [m/s]."""
    speed: float
    """Signed speed along the heading [m/s]."""
    heading: float
    """Yaw [rad]."""
    route_s: float
    """Distance travelled along the route's centreline [m]."""
    route_length: float
    """Length of the route [m]."""
    tangent: NDArray
    """Unit tangent of the route at ``route_s`` (the direction of v = s·t)."""
    distance_to_merge: float
    """Route distance to the route's merge point [m] (negative once past, inf if none)."""
    speed_limit: float
    """Curvature speed limit min over the preview horizon, √(a_lat,max/κ) [m/s]."""
    curvature: float = 0.0
    """Signed curvature of the route at ``route_s`` [1/m] (positive: turning left)."""


@dataclass(frozen=True)
class Estimate:
    """An observer's estimate of another car (never ground truth)."""

    vehicle: str
    position: NDArray
    """(x, y) [m]."""
    velocity: NDArray
    """(vx, vy) [m/s]."""
    covariance: NDArray
    """4×4 covariance of (x, y, vx, vy) [m², m²/s, m²/s²]."""
    acceleration: NDArray = field(default_factory=lambda: _ZERO2)
    """(ax, ay) [m/s²]: the tracker's model acceleration (CTRV: the turn ω × v; the
    constant-velocity filter: zero).  Speed changes are not estimated."""

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.velocity))

    @property
    def heading(self) -> float:
        return float(np.arctan2(self.velocity[1], self.velocity[0]))


@dataclass(frozen=True)
class LearnedAlpha:
    """The learner's current estimate of a target's α [1/s] and its confidence."""

    alpha: NDArray
    samples: int
    """Number of accepted estimates in D_jk (0 ⇒ ``alpha`` is the prior)."""
    std: NDArray | None = None


def _default_prior() -> NDArray:
    prior = np.asarray(DEFAULT_ALPHA, dtype=float)
    prior.flags.writeable = False
    return prior


@dataclass(frozen=True)
class Observation:
    """Everything a controller may use at one control tick."""

    t: float
    """Simulation time [s]."""
    dt: float
    """Control period [s]."""
    vehicle: str
    me: SelfState
    others: Mapping[str, Estimate]
    """Estimated states of the cars in sensing range, by id (read-only)."""
    nominal_speed: float
    """Cruise speed of this car, already capped by the curvature limit [m/s]."""
    alpha: NDArray
    """This car's own safety behaviour vector α [1/s]."""
    safety_radius: float
    """R_safe [m]."""
    speed_range: tuple[float, float]
    """Admissible speeds (min, max) along the route [m/s]."""
    barrier: str = "brake"
    """How this car enforces its CBF rows: ``"hocbf"``, ``"paper"`` or ``"brake"``
    (:mod:`bullet_cbf.cbf`)."""
    learned: Mapping[str, LearnedAlpha] = field(default_factory=dict)
    """Learned α of other cars (ego only; read-only)."""
    causality: Mapping[tuple[str, str], float] = field(default_factory=dict)
    """CMS index per (target, neighbour) pair (ego only; read-only)."""
    prior_alpha: NDArray = field(default_factory=_default_prior)
    """The scenario's prior α of the other drivers [1/s] (``[defaults] alpha``: the α
    of a car that states none, and where the ego's learner starts); an observation made
    without one (a test's, a benchmark's; ``None``, as the earlier protocol allowed)
    carries ``[defaults] alpha``'s default, :data:`bullet_cbf.cbf.DEFAULT_ALPHA`."""

    def __post_init__(self) -> None:
        if self.prior_alpha is None:
            object.__setattr__(self, "prior_alpha", _default_prior())


@dataclass(frozen=True)
class TickArrays:
    """One control tick as arrays over every car (row k is car ``ids[k]``): what
    :meth:`~bullet_cbf.control.Controller.act_batch` reads to decide for many cars in
    one call.  The same numbers as each car's :class:`Observation` (its own odometry
    and its own trackers' estimates; never ground truth of the others)."""

    t: float
    """Simulation time [s]."""
    dt: float
    """Control period [s]."""
    ids: tuple[str, ...]
    position: NDArray
    """(n, 2) each car's own position [m]."""
    velocity: NDArray
    """(n, 2) [m/s]."""
    speed: NDArray
    """(n,) signed speed along the heading [m/s]."""
    tangent: NDArray
    """(n, 2) unit route tangent at each car (the direction of v = s·t)."""
    curvature: NDArray
    """(n,) signed route curvature [1/m]."""
    nominal_speed: NDArray
    """(n,) cruise speed capped by the curvature limit [m/s]."""
    alpha: tuple[NDArray, ...]
    """Each car's own α [1/s] (lengths may differ)."""
    safety_radius: NDArray
    """(n,) R_safe [m]."""
    barrier: tuple[str, ...]
    """Each car's barrier form (``hocbf`` / ``paper``)."""
    speed_range: tuple[float, float]
    """Admissible speeds (min, max) along the route [m/s], every car."""
    estimates: Any
    """:class:`~bullet_cbf.perception.estimation.Estimates`: ``estimates[i][k]`` and
    ``estimates.dense()`` → (live, position, velocity, acceleration), each (n, n[, 2])."""
