"""The flat observation vector of the environments: layout, bounds and encoding.

Built from the ego's :class:`~bullet_cbf.observation.Observation` only (its odometry
and its trackers' estimates of the others, never ground truth).  With K neighbour
slots (``neighbours``, default 7) the float32 vector of length 9 + 8K is

=========================  ======  ===================================================
block (``layout`` key)     size    content
=========================  ======  ===================================================
``ego``                    5       speed [m/s]; route distance to the merge point [m],
                                   clipped to ±``merge_clip`` (+``merge_clip`` if the
                                   route has none, negative once past); route progress
                                   s/L [-]; curvature speed limit [m/s]; nominal speed
                                   (capped by the limit) [m/s]
``neighbours``             6K      per slot, nearest first: x, y [m] and vx, vy [m/s]
                                   of the estimate *relative to the ego, in the ego
                                   frame* (x forward along the ego's yaw, y left);
                                   trace of the estimate's 4×4 covariance [mixed
                                   units, m² + m²/s²]; 1 if it is the learner's target
``mask``                   K       1 where the slot holds an estimate, 0 = padding
``learned``                4       the target's ᾱ₁, ᾱ₂ [1/s] (the prior while
                                   ``has_samples`` = 0); ``has_samples``; CMS index
                                   of the pair (target, ego) [-]
``cms``                    K       CMS index of the pair (target, slot's car) [-]
=========================  ======  ===================================================

Padding slots and every learning value are 0 when absent (no estimate in the slot;
no ``[learning]`` target in the scenario; the slot's car is the target itself).
More estimates than K: the K nearest are kept.  Estimates come from the trackers'
latest update, one control tick before the ego's own state, so they are predicted
forward at constant velocity by that lag (``lag``).  Before the first tick the ego
has no estimates yet (every mask entry 0).

Bounds are finite and honest: every value lies inside them by construction
(proportions, indices, flags) or physically (speeds below ``SPEED_BOUND``,
estimates within sensing range plus a coasting margin); a value outside is clipped
onto them, so the vector is always in the space.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bullet_cbf.observation import Observation

EGO_FEATURES = ("speed", "distance_to_merge", "progress", "speed_limit", "nominal_speed")
NEIGHBOUR_FEATURES = ("x", "y", "vx", "vy", "cov_trace", "is_target")
LEARNED_FEATURES = ("alpha_1", "alpha_2", "has_samples", "cms_ego")

SPEED_BOUND = 50.0
"""Bound on any car's speed [m/s] (scenarios allow ≤ 40 m/s); relative speeds ≤ 2×."""
COAST_MARGIN = 100.0
"""Distance past sensing range an estimate may coast before its track drops [m]
(≥ 2·SPEED_BOUND × the default 1 s track timeout)."""
COV_TRACE_BOUND = 1.0e4
"""Bound on an estimate's covariance trace [m² + m²/s²] (clipped)."""
ALPHA_BOUND = 100.0
"""Bound on a learned α component [1/s] (clipped)."""


class ObservationEncoder:
    """Turns the ego's :class:`Observation` into the flat vector described above."""

    def __init__(
        self,
        neighbours: int,
        sensing_range: float,
        merge_clip: float,
        target: str | None,
    ) -> None:
        k = int(neighbours)
        self.neighbours = k
        self.merge_clip = float(merge_clip)
        self.target = target
        nf = len(NEIGHBOUR_FEATURES)
        sizes = {"ego": 5, "neighbours": nf * k, "mask": k, "learned": 4, "cms": k}
        self.layout: dict[str, slice] = {}
        start = 0
        for name, size in sizes.items():
            self.layout[name] = slice(start, start + size)
            start += size
        self.size = start
        pos = sensing_range + COAST_MARGIN
        ego_lo = [-SPEED_BOUND, -self.merge_clip, 0.0, 0.0, 0.0]
        ego_hi = [SPEED_BOUND, self.merge_clip, 1.0, SPEED_BOUND, SPEED_BOUND]
        nb_lo = [-pos, -pos, -2 * SPEED_BOUND, -2 * SPEED_BOUND, 0.0, 0.0]
        nb_hi = [pos, pos, 2 * SPEED_BOUND, 2 * SPEED_BOUND, COV_TRACE_BOUND, 1.0]
        low = np.concatenate(
            [ego_lo, np.tile(nb_lo, k), np.zeros(k), np.zeros(4), np.zeros(k)]
        ).astype(np.float32)
        high = np.concatenate(
            [ego_hi, np.tile(nb_hi, k), np.ones(k), [ALPHA_BOUND, ALPHA_BOUND, 1, 1], np.ones(k)]
        ).astype(np.float32)
        self.low, self.high = low, high

    def space(self) -> spaces.Box:
        return spaces.Box(self.low.copy(), self.high.copy(), dtype=np.float32)

    def encode(self, obs: Observation, lag: float = 0.0) -> NDArray[np.float32]:
        """The observation vector; ``lag`` [s] = age of the estimates (predicted forward)."""
        me = obs.me
        out = np.zeros(self.size)
        merge = me.distance_to_merge
        merge = self.merge_clip if not math.isfinite(merge) else merge
        progress = me.route_s / me.route_length if me.route_length > 0 else 0.0
        out[self.layout["ego"]] = [me.speed, merge, progress, me.speed_limit, obs.nominal_speed]

        # Neighbours: constant-velocity prediction by `lag`, nearest first (ties by id).
        cy, sy = math.cos(me.heading), math.sin(me.heading)
        rows = []
        for vid, est in obs.others.items():
            d = est.position + est.velocity * lag - me.position
            dv = est.velocity - me.velocity
            rows.append((float(np.hypot(*d)), vid, d, dv, float(np.trace(est.covariance))))
        rows.sort(key=lambda r: (r[0], r[1]))
        nf = len(NEIGHBOUR_FEATURES)
        nb = out[self.layout["neighbours"]].reshape(self.neighbours, nf)
        mask = out[self.layout["mask"]]
        cms = out[self.layout["cms"]]
        target = self.target
        for i, (_, vid, d, dv, cov) in enumerate(rows[: self.neighbours]):
            nb[i] = [
                cy * d[0] + sy * d[1],
                -sy * d[0] + cy * d[1],
                cy * dv[0] + sy * dv[1],
                -sy * dv[0] + cy * dv[1],
                cov,
                float(vid == target),
            ]
            mask[i] = 1.0
            if target is not None and vid != target:
                cms[i] = obs.causality.get((target, vid), 0.0)

        if target is not None and target in obs.learned:
            la = obs.learned[target]
            alpha = np.zeros(2)
            n = min(2, la.alpha.size)
            alpha[:n] = la.alpha[:n]
            ego_cms = obs.causality.get((target, obs.vehicle), 0.0)
            out[self.layout["learned"]] = [alpha[0], alpha[1], float(la.samples > 0), ego_cms]
        # A CMS index or ᾱ not yet defined (NaN) reads as 0, "no evidence"; ±inf clips.
        vec = np.where(np.isnan(out), 0.0, out).astype(np.float32)
        return np.clip(vec, self.low, self.high)
