"""Low-level control: pure-pursuit path tracking, the speed loop, curvature speed limits.

A controller decides a desired speed along the route; this module turns it into
steering-hinge targets and wheel-motor commands for :class:`bullet_cbf.world.vehicle.Car`.

Speed loop.  A reference speed v_ref slews towards the command at no more than
``accel_max`` / ``decel_max``; the wheel target is the feed-forward v_ref/r plus a
PI correction on the measured speed error (wheel slip, rolling losses); the motor
torque limit is the torque that produces ``accel_max`` (or ``decel_max``) plus the
grade and rolling load, so acceleration and braking are torque limited at the
wheels, as on a real car, and the wheels never push harder than commanded.
Pybullet's velocity motor is the inner loop at the physics rate; this loop runs at
the control rate.  Braking never locks a wheel (see ``LowLevelParams.decel_max``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bullet_cbf.world import kernels
from bullet_cbf.world.geometry import LOCATE_WINDOW, Path, PathSample, floor_index
from bullet_cbf.world.vehicle import CarParams, CarState

G = 9.81
"""Gravity [m/s²]."""


ABS_SLIP = 0.1
"""Largest longitudinal wheel slip the emergency brake allows (an anti-lock brake's
target band is 10–20 %); normal braking slips ≈ 3 % here."""


BRAKE_GUARANTEED = 7.2
"""Deceleration the emergency brake achieves on every track, speed, grade and curve
of the shipped worlds [m/s²] (``decel_max`` = 8 on the flat and on the ring; 7.3 on
the ramp's 7.5 % descent, where 8 m/s² along the slope needs 0.96 μ and the unloaded
rear axle, released by the anti-lock floor, gives less).  What a filter may count
on (tests/world/test_physics.py measures it on each track)."""


@dataclass(frozen=True)
class LowLevelParams:
    """Gains and limits of the low level (units in the field docs)."""

    accel_max: float = 3.0
    """Largest commanded acceleration [m/s²]."""
    decel_max: float = 8.0
    """Largest deceleration [m/s²], of the service brake and of the emergency brake alike
    (μg ≈ 9.3).  The emergency brake is this torque-limited brake at once (wheel target
    0, :meth:`LowLevel._brake_torque`), not locked wheels: a locked, sliding wheel in
    Bullet keeps its full cross-wise grip beside μN along the slide (friction along two
    directions, each clamped on its own), which let a car brake at 1.27 μg on the ring
    and yawed it on the ramp's descent.  8 m/s² leaves the friction circle room for
    the curves' 4 m/s² (√(8² + 4²) = 8.9 < μg) and the descent's grade, so it is what
    the car achieves on every track (tests/world/test_physics.py) and what the filters
    may assume.  At 6 m/s² the lag let followers close in on a car stopped ahead."""
    lat_accel_max: float = 4.0
    """Lateral acceleration allowed in curves [m/s²]: v ≤ √(a_lat/κ)."""
    preview_decel: float = 2.0
    """Deceleration assumed when slowing for a curve ahead [m/s²]."""
    lookahead_gain: float = 0.5
    """Pure-pursuit look-ahead per speed [s]."""
    lookahead_min: float = 5.0
    """[m]"""
    lookahead_max: float = 20.0
    """[m]"""
    steer_rate: float = 1.2
    """Steering slew-rate limit [rad/s]."""
    speed_ki: float = 0.5
    """Integral gain of the speed loop [1/s]."""
    speed_kp: float = 0.3
    """Proportional correction added to the wheel target [-]."""


def speed_profile(path: Path, params: LowLevelParams, v_max: float = 40.0) -> np.ndarray:
    """Curvature-limited speed at every sample of ``path`` [m/s], with braking preview.

    v_lim = √(a_lat,max/|κ|), then a backward pass makes every point reachable at
    ``preview_decel``: v(s) ≤ √(v(s')² + 2 a (s' − s)).
    """
    kappa = np.abs(path.curvature)
    # smooth the numeric curvature over ±2 m so that a single kink does not dominate
    w = max(1, int(2.0 / path.ds))
    kernel = np.ones(2 * w + 1) / (2 * w + 1)
    kappa = np.convolve(np.pad(kappa, w, mode="edge"), kernel, mode="valid")
    v = np.minimum(v_max, np.sqrt(params.lat_accel_max / np.maximum(kappa, 1e-9)))
    out = v.copy()
    two_a_ds = 2 * params.preview_decel * path.ds
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(out[i], math.sqrt(out[i + 1] ** 2 + two_a_ds))
    return out


class LowLevel:
    """Path tracking and speed loop of one car (state kept between ticks)."""

    def __init__(
        self, path: Path, car: CarParams, params: LowLevelParams, dt: float, v0: float
    ) -> None:
        self.path = path
        self.car = car
        self.params = params
        self.dt = dt
        profile = speed_profile(path, params)
        self.profile = profile.tolist()
        self._profile = np.ascontiguousarray(profile)
        self._where = np.empty(9)
        self._steps = int(LOCATE_WINDOW / path.ds)  # how far follow() walks, in samples
        self.v_ref = v0
        self.integral = 0.0
        self.steer = 0.0

    def follow(self, x: float, y: float, s_hint: float) -> tuple[float, float, PathSample, float]:
        """(s, lateral, sample at s, speed limit at s) of a car at (x, y) last at
        ``s_hint``: :meth:`Path.locate`, :meth:`Path.sample` and :meth:`speed_limit` in
        one numba kernel (:func:`bullet_cbf.world.kernels.follow`, the same numbers)."""

        path, out = self.path, self._where
        kernels.follow(
            *path.columns, path.ds, path.length, self._profile, float(x), float(y),
            float(s_hint), self._steps, out,
        )  # fmt: skip
        s, lateral, px, py, pz, heading, curvature, grade, limit = out.tolist()
        return s, lateral, PathSample(px, py, pz, heading, curvature, grade), limit

    def speed_limit(self, s: float) -> float:
        """Curvature speed limit at arc length s, including the preview [m/s]."""
        return self.profile[floor_index(s, self.path.ds, len(self.profile))]

    def steering(self, st: CarState, s: float) -> float:
        """Pure pursuit from the rear axle to a point ``L_d`` ahead on the path [rad]."""
        prm, car = self.params, self.car
        ld = min(
            max(prm.lookahead_gain * abs(st.speed) + prm.lookahead_min, 0.0), prm.lookahead_max
        )
        tx, ty, _ = self.path.position(s + ld)
        cy, sy = math.cos(st.yaw), math.sin(st.yaw)
        rx = st.x - cy * car.wheelbase / 2
        ry = st.y - sy * car.wheelbase / 2
        dx, dy = tx - rx, ty - ry
        alpha = math.atan2(-sy * dx + cy * dy, cy * dx + sy * dy)
        dist = math.hypot(dx, dy)
        delta = math.atan2(2 * car.wheelbase * math.sin(alpha), dist)
        delta = min(max(delta, -car.steer_max), car.steer_max)
        step = prm.steer_rate * self.dt
        self.steer += min(max(delta - self.steer, -step), step)
        return self.steer

    def ackermann(self, delta: float) -> tuple[float, float]:
        """Left and right hinge angles for a bicycle-model angle δ [rad]."""
        if abs(delta) < 1e-6:
            return 0.0, 0.0
        wb, half = self.car.wheelbase, self.car.track / 2
        radius = wb / math.tan(delta)
        return math.atan(wb / (radius - half)), math.atan(wb / (radius + half))

    def _brake_torque(self, grade: float) -> float:
        """Mean brake torque per wheel [N·m] that decelerates the car at ``decel_max``
        on ``grade``: the tyre force (m + 4I/r²)·a − m·g·grade (the wheels' spin is
        braked too; no rolling loss acts while the brake holds the wheels), torque
        limited and split by axle load (:meth:`Car.command`), so the wheels roll on."""
        car = self.car
        force = car.rolling_mass * self.params.decel_max - car.mass * G * grade
        return min(max(force, 0.5 * car.mass) * car.wheel_radius / 4, car.brake_torque)

    def wheel_command(
        self, st: CarState, v_cmd: float, grade: float, emergency: bool
    ) -> tuple[float, float, bool]:
        """(wheel target ω [rad/s], per-wheel torque limit [N·m], braking?) for one tick."""
        car, prm, dt = self.car, self.params, self.dt
        if emergency:  # the hardest brake the filters count on, not a wheel lock
            self.v_ref = max(st.speed, 0.0)
            self.integral = 0.0
            # anti-lock: the wheel motor holds no wheel below (1 − slip) of the speed the
            # car has at the end of the tick (a wheel that starts to lock is released)
            floor = (1.0 - ABS_SLIP) * max(st.speed - prm.decel_max * dt, 0.0)
            return floor / car.wheel_radius, self._brake_torque(grade), True
        v_cmd = max(v_cmd, 0.0)
        # reference slews at the acceleration limits
        dv = v_cmd - self.v_ref
        self.v_ref += min(max(dv, -prm.decel_max * dt), prm.accel_max * dt)
        # keep the reference near the real speed (no wind-up after a blocked start)
        self.v_ref = min(max(self.v_ref, st.speed - prm.decel_max * 0.3), st.speed + 1.5)
        err = self.v_ref - st.speed
        self.integral = min(max(self.integral + prm.speed_ki * err * dt, -1.0), 1.0)
        v_wheel = max(self.v_ref + prm.speed_kp * err + self.integral, 0.0)
        omega = v_wheel / car.wheel_radius
        braking = v_wheel < st.speed - 0.05 and self.v_ref < st.speed
        if braking:
            torque = self._brake_torque(grade)
        else:
            load = G * (grade + car.rolling_resistance)
            force = car.mass * (prm.accel_max + max(load, 0.0)) * 1.2
            torque = min(force * car.wheel_radius / 2, car.drive_torque)
        return omega, torque, braking
