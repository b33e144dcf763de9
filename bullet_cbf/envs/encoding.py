"""The flat observation vector of the environments: features, their ranges, the encoding.

Built from one car's :class:`~bullet_cbf.observation.Observation` only (its odometry
and its own trackers' estimates of the others, never ground truth).  Blocks, in this
order (``layout`` maps each name to its slice; ``names`` lists every entry):

=============  =====================================================================
block          content
=============  =====================================================================
``ego``        the car's own state (features below)
``neighbours`` K slots, nearest estimate first, each with the neighbour features
``mask``       K entries: 1 where the slot holds an estimate, 0 = padding
``learned``    the learner's ᾱ of its target (the ego only, with a ``[learning]`` target)
``cms``        K entries: CMS index of the pair (target, slot's car) (as ``learned``)
=============  =====================================================================

Features; "scale" is what a value is divided by when ``normalize=True`` (the
default), after which every entry lies in the stated range (values beyond it are
clipped); ``normalize=False`` gives the raw units, clipped to loose physical bounds.

====================  ==============================================  =============  =========
feature               raw meaning [unit]                              scale          normalised
====================  ==============================================  =============  =========
``speed``             speed along the heading [m/s]                   speed_max      [−1, 1]
``distance_to_merge`` route distance to the merge point [m], negative  merge_clip     [−1, 1]
                      once past (only on a route with a merge point)
``progress``          route progress s/L [-]                          1              [0, 1]
``speed_limit``       curvature speed limit, capped at speed_max       speed_max      [0, 1]
                      [m/s] (only where it varies along the route)
``nominal_speed``     cruise speed capped by the limit [m/s] (only     speed_max      [0, 1]
                      where it varies along the route)
``x``, ``y``          the estimate relative to the car, in its frame  sensing range  [−1, 1]
                      (x forward along its yaw, y left) [m]
``vx``, ``vy``        relative velocity, same frame [m/s]             speed_max      [−1, 1]
``cov_trace``         trace of the estimate's 4×4 covariance           COV_TRACE_SCALE [0, 1]
                      [m² + m²/s²]
``is_target``         1 if the slot's car is the learner's target      1              [0, 1]
                      (only with a target and another car besides it)
``alpha_1/2``         the target's ᾱ₁, ᾱ₂ [1/s] (the prior while       ALPHA_SCALE    [0, 1]
                      ``has_samples`` = 0)
``has_samples``       1 once Algorithm 2 accepted an estimate          1              [0, 1]
``cms_ego``           CMS index of the pair (target, this car) [-]    1              [0, 1]
``cms``               CMS index of (target, slot's car) [-] (only     1              [0, 1]
                      with a car besides the target)
====================  ==============================================  =============  =========

No entry is constant by construction: the default K is the number of other cars in
the scenario (no padding slot that is never filled), and a feature that cannot
change in the scenario (noted "only ..." above; see :func:`encoder_for`) is left
out.  Padding slots and learning values are 0 when absent (no estimate in the slot;
a CMS index or ᾱ not yet defined).  More estimates than K: the K nearest are kept.
Estimates come from the trackers' latest update, one control tick before the car's
own state, so they are predicted forward at constant velocity by that lag (``lag``).
Before the first tick a car has no estimates yet (every mask entry 0).
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bullet_cbf.observation import Observation
from bullet_cbf.scenario import Scenario
from bullet_cbf.world.lowlevel import LowLevelParams, speed_profile

EGO_FEATURES = ("speed", "distance_to_merge", "progress", "speed_limit", "nominal_speed")
NEIGHBOUR_FEATURES = ("x", "y", "vx", "vy", "cov_trace", "is_target")
LEARNED_FEATURES = ("alpha_1", "alpha_2", "has_samples", "cms_ego")

SPEED_BOUND = 50.0
"""Raw bound on any car's speed [m/s] (scenarios allow ≤ 40 m/s); relative speeds ≤ 2×."""
COAST_MARGIN = 100.0
"""Distance past sensing range an estimate may coast before its track drops [m]
(≥ 2·SPEED_BOUND × the default 1 s track timeout): the raw position bound."""
COV_TRACE_BOUND = 1.0e4
"""Raw bound on an estimate's covariance trace [m² + m²/s²] (clipped)."""
ALPHA_BOUND = 100.0
"""Raw bound on a learned α component [1/s] (clipped)."""
COV_TRACE_SCALE = 1.0
"""Normalising scale of the covariance trace [m² + m²/s²]: a settled track has
0.06–0.45 on the shipped scenarios (measured), a new one up to ≈ 5 (clipped to 1)."""
ALPHA_SCALE = (4.0, 0.2)
"""Normalising scales of ᾱ₁ and ᾱ₂ [1/s]: the shipped scenarios' α are ≤ 3 and ≤ 0.1."""


CONSTANT_SPEED_TOL = 0.01
"""A speed profile that varies by less than this along a route is constant [m/s] (the
ring's curvature limit varies by 8e-5 m/s, the discretisation of its path)."""


def _constant(values: NDArray) -> bool:
    return bool(np.ptp(values) < CONSTANT_SPEED_TOL)


def encoder_for(
    sc: Scenario,
    vehicle: str,
    neighbours: int | None = None,
    *,
    normalize: bool = True,
    merge_clip: float = 100.0,
    learning: bool | None = None,
) -> ObservationEncoder:
    """The encoder of ``vehicle``'s observation in scenario ``sc``.

    ``neighbours`` (K) defaults to the number of other cars.  ``learning`` (default:
    ``vehicle`` is the scenario's observer and there is a ``[learning]`` target)
    includes the ``learned`` and ``cms`` blocks.  Features that cannot vary are left
    out: ``distance_to_merge`` on a route without a merge point; ``speed_limit`` /
    ``nominal_speed`` where the route's curvature limit (capped at speed_max / at
    the car's nominal speed) is the same everywhere; ``is_target`` and ``cms`` when
    the target is the only other car.
    """
    spec = sc.spec
    others = [v for v in sc.vehicle_ids if v != vehicle]
    k = len(others) if neighbours is None else int(neighbours)
    target = spec.learning.target
    observer = spec.learning.observer or sc.vehicle_ids[0]
    if learning is None:
        learning = target is not None and vehicle == observer
    learning = bool(learning) and target is not None and target != vehicle
    v = sc.vehicle(vehicle)
    route = sc.track.route(v.route)
    speed_max = float(spec.defaults.speed_max)
    profile = speed_profile(route.path, LowLevelParams())
    nominal = float(sc.resolve(v, "nominal_speed"))
    ego = ["speed"]
    if route.merge_s is not None:
        ego.append("distance_to_merge")
    ego.append("progress")
    if not _constant(np.minimum(profile, speed_max)):
        ego.append("speed_limit")
    if not _constant(np.minimum(profile, nominal)):
        ego.append("nominal_speed")
    besides_target = [o for o in others if o != target]
    nb = ["x", "y", "vx", "vy", "cov_trace"]
    if learning and besides_target:
        nb.append("is_target")
    return ObservationEncoder(
        k,
        sensing_range=sc.noise.range,
        speed_max=speed_max,
        merge_clip=merge_clip,
        target=target if learning else None,
        normalize=normalize,
        ego_features=tuple(ego),
        neighbour_features=tuple(nb),
        cms=learning and bool(besides_target),
    )


class ObservationEncoder:
    """Turns one car's :class:`Observation` into the flat vector described above."""

    def __init__(
        self,
        neighbours: int,
        *,
        sensing_range: float,
        speed_max: float,
        merge_clip: float,
        target: str | None,
        normalize: bool = True,
        ego_features: tuple[str, ...] = EGO_FEATURES,
        neighbour_features: tuple[str, ...] = NEIGHBOUR_FEATURES,
        cms: bool | None = None,
    ) -> None:
        k = int(neighbours)
        if k < 0:
            raise ValueError("neighbours: must be >= 0")
        for name, given, known in (
            ("ego_features", ego_features, EGO_FEATURES),
            ("neighbour_features", neighbour_features, NEIGHBOUR_FEATURES),
        ):
            if not set(given) <= set(known) or len(set(given)) != len(given):
                raise ValueError(f"{name}: a subset of {known}, got {given}")
        self.neighbours = k
        self.merge_clip = float(merge_clip)
        self.speed_max = float(speed_max)
        self.target = target
        """The learner's target whose ᾱ is encoded (None: no learning blocks)."""
        self.normalize = normalize
        self.ego_features = tuple(f for f in EGO_FEATURES if f in ego_features)
        self.neighbour_features = tuple(f for f in NEIGHBOUR_FEATURES if f in neighbour_features)
        learned = target is not None
        with_cms = learned if cms is None else bool(cms) and learned
        sizes = {
            "ego": len(self.ego_features),
            "neighbours": len(self.neighbour_features) * k,
            "mask": k,
            "learned": len(LEARNED_FEATURES) if learned else 0,
            "cms": k if with_cms else 0,
        }
        self.layout: dict[str, slice] = {}
        start = 0
        for name, size in sizes.items():
            if size:
                self.layout[name] = slice(start, start + size)
                start += size
        self.size = start
        self.names: list[str] = [*self.ego_features]
        self.names += [f"{f}[{i}]" for i in range(k) for f in self.neighbour_features]
        self.names += [f"mask[{i}]" for i in range(k)]
        self.names += list(LEARNED_FEATURES) if learned else []
        self.names += [f"cms[{i}]" for i in range(sizes["cms"])]
        """Name of every entry, in order (``x[2]``: the x of the third-nearest slot)."""

        # raw bounds and normalising scales, per entry
        pos = sensing_range + COAST_MARGIN
        v, s = SPEED_BOUND, self.speed_max
        ego_raw = {
            "speed": (-v, v, s, -1.0),
            "distance_to_merge": (-self.merge_clip, self.merge_clip, self.merge_clip, -1.0),
            "progress": (0.0, 1.0, 1.0, 0.0),
            "speed_limit": (0.0, v, s, 0.0),
            "nominal_speed": (0.0, v, s, 0.0),
        }
        nb_raw = {
            "x": (-pos, pos, sensing_range, -1.0),
            "y": (-pos, pos, sensing_range, -1.0),
            "vx": (-2 * v, 2 * v, s, -1.0),
            "vy": (-2 * v, 2 * v, s, -1.0),
            "cov_trace": (0.0, COV_TRACE_BOUND, COV_TRACE_SCALE, 0.0),
            "is_target": (0.0, 1.0, 1.0, 0.0),
        }
        flag = (0.0, 1.0, 1.0, 0.0)
        learned_raw = [
            (0.0, ALPHA_BOUND, ALPHA_SCALE[0], 0.0),
            (0.0, ALPHA_BOUND, ALPHA_SCALE[1], 0.0),
            flag,
            flag,
        ]
        rows = [ego_raw[f] for f in self.ego_features]
        rows += [nb_raw[f] for _ in range(k) for f in self.neighbour_features]
        rows += [flag] * k
        rows += learned_raw if learned else []
        rows += [flag] * sizes["cms"]
        table = np.array(rows, dtype=float).reshape(-1, 4)
        raw_lo, raw_hi, self._scale, norm_lo = table.T
        if normalize:
            self.low = norm_lo.astype(np.float32)
            self.high = np.ones(self.size, dtype=np.float32)
        else:
            self.low, self.high = raw_lo.astype(np.float32), raw_hi.astype(np.float32)
        self._scale = self._scale if normalize else np.ones(self.size)

    def same_as(self, other: ObservationEncoder) -> bool:
        """The same entries, bounds and scales (the same space, read the same way)."""
        return (
            self.names == other.names
            and np.array_equal(self.low, other.low)
            and np.array_equal(self.high, other.high)
            and np.array_equal(self._scale, other._scale)
        )

    def space(self) -> spaces.Box:
        return spaces.Box(self.low.copy(), self.high.copy(), dtype=np.float32)

    def encode(self, obs: Observation, lag: float = 0.0) -> NDArray[np.float32]:
        """The observation vector; ``lag`` [s] = age of the estimates (predicted forward)."""
        me = obs.me
        merge = me.distance_to_merge
        merge = self.merge_clip if not math.isfinite(merge) else merge
        progress = me.route_s / me.route_length if me.route_length > 0 else 0.0
        limit = min(me.speed_limit, self.speed_max)
        ego = {
            "speed": me.speed,
            "distance_to_merge": merge,
            "progress": progress,
            "speed_limit": limit,
            "nominal_speed": min(obs.nominal_speed, self.speed_max),
        }
        values = [ego[f] for f in self.ego_features]

        # Neighbours: constant-velocity prediction by `lag`, nearest first (ties by id).
        cy, sy = math.cos(me.heading), math.sin(me.heading)
        rows = []
        for vid, est in obs.others.items():
            d = est.position + est.velocity * lag - me.position
            dv = est.velocity - me.velocity
            rows.append((float(np.hypot(*d)), vid, d, dv, float(np.trace(est.covariance))))
        rows.sort(key=lambda r: (r[0], r[1]))
        rows = rows[: self.neighbours]
        target = self.target
        pad = [0.0] * len(self.neighbour_features)
        mask, cms = [], []
        for i in range(self.neighbours):
            if i >= len(rows):
                values += pad
                mask.append(0.0)
                cms.append(0.0)
                continue
            _, vid, d, dv, cov = rows[i]
            feature = {
                "x": cy * d[0] + sy * d[1],
                "y": -sy * d[0] + cy * d[1],
                "vx": cy * dv[0] + sy * dv[1],
                "vy": -sy * dv[0] + cy * dv[1],
                "cov_trace": cov,
                "is_target": float(vid == target),
            }
            values += [feature[f] for f in self.neighbour_features]
            mask.append(1.0)
            cms.append(obs.causality.get((target, vid), 0.0) if vid != target else 0.0)
        values += mask
        if "learned" in self.layout:
            learned = [0.0, 0.0, 0.0, 0.0]
            if target in obs.learned:
                la = obs.learned[target]
                alpha = np.zeros(2)
                n = min(2, la.alpha.size)
                alpha[:n] = la.alpha[:n]
                ego_cms = obs.causality.get((target, obs.vehicle), 0.0)
                learned = [alpha[0], alpha[1], float(la.samples > 0), ego_cms]
            values += learned
        if "cms" in self.layout:
            values += cms
        out = np.asarray(values, dtype=float) / self._scale
        # A CMS index or ᾱ not yet defined (NaN) reads as 0, "no evidence"; ±inf clips.
        vec = np.where(np.isnan(out), 0.0, out).astype(np.float32)
        return np.clip(vec, self.low, self.high)
