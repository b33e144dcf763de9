"""Trial metrics from the true states: barrier margins, deadlocks, deviations, SSM.

A :class:`TrialMetrics` is fed once per control tick by the simulation (true poses,
velocities, commands) and computes the trial's metrics on demand
(:meth:`TrialMetrics.summary`).  Definitions (also in ``docs/outputs.md``):

* **min h** — the smallest h_jk = (d² − R²)/R² over every pair and tick (centre
  distance d [m], R the smaller of the two cars' safety radii), with its pair and
  time; h < 0 means a car was inside another's safety disc.
* **deadlock** — while the task is unfinished, every unfinished task car has had a
  *commanded* speed ≤ :data:`DEADLOCK_SPEED` or an infeasible QP for
  :data:`DEADLOCK_TIME` in a row.  On commanded speeds, so that the paper's motion
  noise (added to the command afterwards) cannot hide a standoff.
* **command deviation** |u − ū| [m/s]: mean over the task window of |commanded −
  nominal speed| per car; **speed deviation** ∫|v − ū| dt [m] over the same window.
  The task window is [0, task completion time], or the whole run if the task did
  not complete.
* **TTC** (time-to-collision, as SUMO's SSM device defines it: the time until two
  vehicles collide if they keep their current velocities): per pair and tick, the
  earliest t ∈ [0, :data:`TTC_HORIZON`] at which the two cars' footprints
  (rectangles, translated at constant velocity without turning) overlap; reported
  as its minimum over the trial per pair (None: never on a collision course within
  the horizon).  Pairs on curved paths can read a conflict that the road never
  brings: TTC is a surrogate, as in SUMO.
* **PET** (post-encroachment time, SUMO's SSM): the time between one car's
  footprint leaving a spot of the road and the other's reaching it.  Footprints
  are rasterised on a :data:`PET_CELL` grid each tick; per pair, the smallest time
  between the two cars' occupancies of one cell (0 when they share it at the same
  tick).  Resolution: one tick and one cell.  Reported for every pair (a car
  following another gets its time gap).
* **DRAC** (deceleration rate to avoid a crash, SUMO's SSM): per pair and tick on a
  collision course, |Δv|²/(2 gap) with gap = |Δv|·TTC, i.e. |Δv|/(2 TTC) [m/s²]: the
  constant relative deceleration that stops the closing before the footprints touch;
  its maximum per pair.
* **hard brakes** — per car, the onsets of ticks whose command asks for more than
  :data:`HARD_BRAKE` of deceleration ((v − u)/Δt, the speed loop's slew) or that are
  emergency brakes; **infeasible share** — the share of car-ticks with an infeasible
  filter (emergency brake), beside the onsets counted by the simulation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bullet_cbf import cbf_kernels
from bullet_cbf.cbf import pair_h

DEADLOCK_SPEED = 0.5
"""A commanded speed at or below this counts as stopping [m/s]."""
DEADLOCK_TIME = 3.0
"""A standoff this long is a deadlock [s] (no merge or yield here takes that long)."""
TTC_HORIZON = 10.0
"""Longest time-to-collision looked for [s]."""
PET_CELL = 0.5
"""Grid cell of the PET rasterisation [m]."""
HARD_BRAKE = 4.0
"""A commanded deceleration above this is a hard brake [m/s²]."""
SSM_CHUNK = 256
"""Ticks folded into the TTC and PET minima per step (bounds the memory of a long run)."""


def footprint_corners(x: NDArray, y: NDArray, yaw: NDArray, length: float, width: float) -> NDArray:
    """Corners (..., 4, 2) of car rectangles centred at (x, y) with heading ``yaw``."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([1.0, 1.0, -1.0, -1.0]) * length / 2
    ly = np.array([1.0, -1.0, -1.0, 1.0]) * width / 2
    px = np.asarray(x)[..., None] + c * lx - s * ly
    py = np.asarray(y)[..., None] + s * lx + c * ly
    return np.stack([px, py], axis=-1)


def time_to_collision(
    corners_a: NDArray, corners_b: NDArray, v_a: NDArray, v_b: NDArray, horizon: float
) -> NDArray:
    """Earliest t ∈ [0, horizon] at which translating rectangles a, b overlap (inf: never).

    Separating-axis test on the relative motion: on each of the four edge normals
    the projections overlap during an interval of t; the rectangles overlap where
    all four intervals do.  Shapes: corners (..., 4, 2), velocities (..., 2).
    """
    axes = []
    for poly in (corners_a, corners_b):
        e1 = poly[..., 1, :] - poly[..., 0, :]
        e2 = poly[..., 3, :] - poly[..., 0, :]
        axes += [e1, e2]
    w_rel = np.asarray(v_b) - np.asarray(v_a)
    t0 = np.zeros(corners_a.shape[:-2])
    t1 = np.full(corners_a.shape[:-2], horizon)
    for n in axes:
        pa = np.einsum("...kd,...d->...k", corners_a, n)
        pb = np.einsum("...kd,...d->...k", corners_b, n)
        a_lo, a_hi = pa.min(-1), pa.max(-1)
        b_lo, b_hi = pb.min(-1), pb.max(-1)
        w = np.einsum("...d,...d->...", w_rel, n)
        moving = np.abs(w) > 1e-12
        ws = np.where(moving, w, 1.0)
        # overlap while b_lo + t w ≤ a_hi and b_hi + t w ≥ a_lo
        enter = np.where(w > 0, (a_lo - b_hi) / ws, (a_hi - b_lo) / ws)
        leave = np.where(w > 0, (a_hi - b_lo) / ws, (a_lo - b_hi) / ws)
        static_overlap = (b_lo <= a_hi) & (b_hi >= a_lo)
        enter = np.where(moving, enter, np.where(static_overlap, -np.inf, np.inf))
        leave = np.where(moving, leave, np.where(static_overlap, np.inf, -np.inf))
        t0, t1 = np.maximum(t0, enter), np.minimum(t1, leave)
    return np.where(t0 <= t1, t0, np.inf)


def footprint_cells(corners: NDArray, length: float, width: float, cell: float) -> NDArray:
    """Grid cells (..., points, 2) (int64) of samples of car rectangles at ≤ cell/2 spacing.

    ``corners`` (..., 4, 2); a cell is covered when a sample falls in it.
    """
    nu = max(2, math.ceil(2 * length / cell) + 1)
    nv = max(2, math.ceil(2 * width / cell) + 1)
    lead = corners.shape[:-2]
    u = np.linspace(0.0, 1.0, nu).reshape((1,) * len(lead) + (nu, 1, 1))
    v = np.linspace(0.0, 1.0, nv).reshape((1,) * len(lead) + (1, nv, 1))
    o = corners[..., None, None, 0, :]
    eu = (corners[..., 1, :] - corners[..., 0, :])[..., None, None, :]
    ev = (corners[..., 3, :] - corners[..., 0, :])[..., None, None, :]
    pts = (o + u * eu + v * ev).reshape((*lead, nu * nv, 2))
    return np.floor(pts / cell).astype(np.int64)


class TrialMetrics:
    """Per-tick accumulation of a trial's true states and commands; metrics at the end."""

    def __init__(
        self,
        ids: list[str],
        task: list[bool],
        radii: list[float],
        dt: float,
        length: float,
        width: float,
        command_gain: list[float] | None = None,
    ) -> None:
        self.ids = ids
        self.task = np.asarray(task, dtype=bool)
        self.dt = dt
        self.length, self.width = length, width
        n = len(ids)
        iu = np.triu_indices(n, 1)
        self.pairs = iu
        r = np.asarray(radii, dtype=float)
        self.pair_r2 = np.minimum(r[iu[0]], r[iu[1]]) ** 2
        self._rows: list[NDArray] = []
        """Per tick: (cars, 9) x, y, yaw, vx, vy, speed, cmd, nominal, infeasible."""
        self._t: list[float] = []
        self.min_h = math.inf
        self.min_h_pair: tuple[str, str] | None = None
        self.min_h_t: float | None = None
        self.stalled_since: float | None = None
        self.deadlock_t: float | None = None
        self.unreachable = np.zeros(n, dtype=int)
        self._ssm_done = 0
        """Ticks already folded into the running TTC and PET minima."""
        self._ttc = np.full(len(iu[0]), np.inf)
        """Smallest TTC per pair so far [s]."""
        self._pet_gap = np.full((n, n), np.iinfo(np.int64).max, dtype=np.int64)
        """Smallest PET per pair so far [ticks] (upper triangle)."""
        self._pet_rows: Any = None
        self._pet_last = np.full((1024, n), -1, dtype=np.int64)
        self._pet_count = 0
        self._drac = np.zeros(len(iu[0]))
        """Largest DRAC per pair so far [m/s²]."""
        self.command_gain = np.asarray(command_gain or [1.0 / dt] * n, dtype=float)
        """Deceleration per m/s of command below the speed, per car [1/s] (cbf.command_gain)."""
        self.hard_brakes = np.zeros(n, dtype=int)
        self._braking_hard = np.zeros(n, dtype=bool)
        self._infeasible_ticks = 0

    def record(
        self, t: float, state: NDArray, completed: NDArray, unreachable: NDArray | None = None
    ) -> None:
        """One tick: ``state`` (cars, 9) as in ``_rows``; ``completed`` per car (bool)."""
        self._rows.append(state)
        self._t.append(t)
        i, j = self.pairs
        if len(i):
            h = pair_h(state[i, 0] - state[j, 0], state[i, 1] - state[j, 1], self.pair_r2)
            k = int(np.argmin(h))
            if h[k] < self.min_h:
                self.min_h = float(h[k])
                self.min_h_pair = (self.ids[i[k]], self.ids[j[k]])
                self.min_h_t = t
        if unreachable is not None:
            self.unreachable += unreachable
        hard = (self.command_gain * (state[:, 5] - state[:, 6]) > HARD_BRAKE) | (state[:, 8] > 0)
        self.hard_brakes += hard & ~self._braking_hard
        self._braking_hard = hard
        self._infeasible_ticks += int(np.count_nonzero(state[:, 8] > 0))
        waiting = self.task & ~completed
        stalled = waiting.any() and bool(
            np.all((state[waiting, 6] <= DEADLOCK_SPEED) | (state[waiting, 8] > 0))
        )
        if not stalled:
            self.stalled_since = None
        elif self.stalled_since is None:
            self.stalled_since = t
        if (
            self.deadlock_t is None
            and self.stalled_since is not None
            and t - self.stalled_since >= DEADLOCK_TIME - 1e-9
        ):
            self.deadlock_t = self.stalled_since

    def summary(self, task_time: float | None) -> dict[str, Any]:
        """The metrics of the ticks recorded so far (see the module docstring)."""
        out: dict[str, Any] = {
            "min_h": None if math.isinf(self.min_h) else self.min_h,
            "min_h_pair": self.min_h_pair,
            "min_h_t": self.min_h_t,
            "deadlock": self.deadlock_t is not None,
            "deadlock_t": self.deadlock_t,
            "unreachable_commands": dict(zip(self.ids, self.unreachable.tolist(), strict=True)),
        }
        if not self._rows:
            empty = ("cmd_deviation", "speed_deviation_integral", "ttc_min", "pet_min",
                     "drac_max", "hard_brakes")  # fmt: skip
            return out | {k: {} for k in empty} | {"infeasible_share": 0.0}
        s = np.stack(self._rows)  # (ticks, cars, 9)
        t = np.asarray(self._t)
        window = t <= task_time + 1e-9 if task_time is not None else np.ones(len(t), bool)
        if not window.any():
            window[:] = True
        cmd_dev = np.abs(s[window, :, 6] - s[window, :, 7]).mean(axis=0)
        spd_dev = np.abs(s[window, :, 5] - s[window, :, 7]).sum(axis=0) * self.dt
        out["cmd_deviation"] = dict(zip(self.ids, cmd_dev.tolist(), strict=True))
        out["speed_deviation_integral"] = dict(zip(self.ids, spd_dev.tolist(), strict=True))
        self._fold_ssm()
        i, j = self.pairs
        names = [f"{self.ids[a]}-{self.ids[b]}" for a, b in zip(i, j, strict=True)]
        never = np.iinfo(np.int64).max
        pet = [None if self._pet_gap[a, b] == never else float(self._pet_gap[a, b]) * self.dt
               for a, b in zip(i, j, strict=True)]  # fmt: skip
        out["ttc_min"] = dict(zip(names, map(_finite, self._ttc), strict=True))
        out["pet_min"] = dict(zip(names, pet, strict=True))
        out["drac_max"] = {k: float(d) if d > 0 else None
                           for k, d in zip(names, self._drac, strict=True)}  # fmt: skip
        out["hard_brakes"] = dict(zip(self.ids, self.hard_brakes.tolist(), strict=True))
        out["infeasible_share"] = self._infeasible_ticks / (len(self._rows) * len(self.ids))
        return out

    def _fold_ssm(self) -> None:
        """Fold the ticks recorded since the last call into the TTC and PET minima, in
        chunks of :data:`SSM_CHUNK` ticks: the cost is linear in ticks and a summary
        after every tick (a gymnasium episode) costs one tick."""

        if self._pet_rows is None:
            self._pet_rows = cbf_kernels.pet_rows()
        i, j = self.pairs
        while self._ssm_done < len(self._rows):
            k0 = self._ssm_done
            s = np.stack(self._rows[k0 : k0 + SSM_CHUNK])  # (ticks, cars, 9)
            corners = footprint_corners(s[..., 0], s[..., 1], s[..., 2], self.length, self.width)
            if len(i):
                ttc = time_to_collision(
                    corners[:, i], corners[:, j], s[:, i, 3:5], s[:, j, 3:5], TTC_HORIZON
                )
                self._ttc = np.minimum(self._ttc, ttc.min(axis=0))
                dv = np.hypot(*np.moveaxis(s[:, i, 3:5] - s[:, j, 3:5], -1, 0))
                closing = np.isfinite(ttc) & (ttc > 0)
                drac = np.where(closing, dv / (2.0 * np.where(closing, ttc, 1.0)), 0.0)
                self._drac = np.maximum(self._drac, drac.max(axis=0))
            cells = footprint_cells(corners, self.length, self.width, PET_CELL)
            self._pet_last, self._pet_count = cbf_kernels.pet_sweep(
                cells, k0, self._pet_rows, self._pet_last, self._pet_count, self._pet_gap
            )
            self._ssm_done = k0 + len(s)


def _finite(x: float) -> float | None:
    return None if math.isinf(x) else float(x)
