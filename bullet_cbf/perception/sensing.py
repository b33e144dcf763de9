"""Noise model and sensors: what each car measures of the others.

Every observer car i measures every other car j within ``range`` once per sensor
sample.  A measurement is

    z_ij = [x, y, speed, heading] + N(0, diag(σ_p², σ_p², σ_v², σ_ψ²))

in the world frame (x east, y north) [m, m, m/s, rad], heading wrapped to
[−π, π].  A missing measurement is a row of NaN, and ``Measurements.status``
says why it is missing (dropout, out of range, between sensor samples, self).

The whole N×N×4 noise block and the N×N dropout uniforms are drawn on every
sensor sample whatever the range and dropout, in that order, so the stream of
random numbers (and hence every byte downstream) depends only on the seed, the
number of cars and the number of samples; changing ``dropout`` or ``range``
does not reshuffle the noise of the measurements that remain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

FilterKind = Literal["ekf", "ukf", "kf"]
"""Tracker models (see :mod:`bullet_cbf.perception.estimation`): ``ekf`` / ``ukf`` = CTRV extended /
unscented filter on [x, y, v, ψ, ω]; ``kf`` = constant-velocity filter on [x, y, vx, vy]."""

OK, DROPPED, OUT_OF_RANGE, NOT_SAMPLED, SELF = 0, 1, 2, 3, 4
"""Values of :attr:`Measurements.status` (only ``OK`` rows hold numbers)."""


class NoiseParams(BaseModel):
    """The scenario's ``[noise]`` section: sensor noise, motion noise and tracker tuning."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    position_std: float = Field(0.3, ge=0, description="Std of measured x and y [m].")
    speed_std: float = Field(0.3, ge=0, description="Std of measured speed [m/s].")
    heading_std: float = Field(0.02, ge=0, description="Std of measured heading [rad].")
    rate: float = Field(
        20.0,
        gt=0,
        description="Sensor sample rate [Hz]; must divide the control rate (checked by "
        "the simulator). Between samples every measurement is missing.",
    )
    dropout: float = Field(
        0.0, ge=0, le=1, description="Probability that one measurement is lost [-]."
    )
    range: float = Field(60.0, gt=0, description="Sensing range, centre to centre [m].")
    motion_std: float = Field(
        0.0,
        ge=0,
        description="Std of the N(0, σ_m) perturbation added to every driver's commanded "
        "speed each control tick [m/s] (the paper's motion uncertainty; applied by the "
        "simulator through motion_perturbation).",
    )
    filter: FilterKind = Field(
        "ekf", description="Tracker model: 'ekf' or 'ukf' (CTRV), 'kf' (constant velocity)."
    )
    accel_std: float = Field(
        5.0,
        ge=0,
        description="Process noise: std of the white longitudinal acceleration [m/s²] "
        "(for 'kf': of each Cartesian acceleration component). 5 keeps a 10 m/s² brake "
        "inside the gate at 20 Hz; raise it when sensing is sparser than the control rate.",
    )
    yaw_accel_std: float = Field(
        0.45,
        ge=0,
        description="Process noise (CTRV only): std of the white yaw acceleration [rad/s²]; "
        "with accel_std it gives NEES ≈ 4 on a 25 m-ring drive.",
    )
    track_timeout: float = Field(
        1.0,
        gt=0,
        description="A track with no accepted measurement for longer than this is dropped [s] "
        "(the target left range, or every measurement was lost or rejected).",
    )
    max_gated: int = Field(
        5,
        ge=1,
        description="Consecutive gated (rejected) measurements after which the track is "
        "re-initialised from the latest one [-].",
    )

    @property
    def measurement_std(self) -> NDArray:
        """Std of [x, y, speed, heading] [m, m, m/s, rad], shape (4,)."""
        p = self.position_std
        return np.array([p, p, self.speed_std, self.heading_std])

    def motion_perturbation(self, rng: np.random.Generator, n: int) -> NDArray:
        """Speed perturbations N(0, motion_std) [m/s] for n drivers, shape (n,).

        Draws n standard normals even when ``motion_std`` is 0, so the random stream
        does not depend on the value.
        """
        return rng.standard_normal(n) * self.motion_std


def perturbed_speed(cmd: float, draw: float) -> float:
    """The command a driver's car receives [m/s]: ``cmd`` plus the motion perturbation
    ``draw`` truncated symmetrically to [−cmd, cmd].

    The truncation keeps the perturbation zero-mean at every commanded speed (the paper's
    ε ~ N(0, σ) is zero-mean) and keeps the command ≥ 0, and a car commanded to stand
    stands.  Rectifying instead (``max(cmd + draw, 0)``, before issue 26's trace) gave a
    car commanded to 0 m/s a forward command of E[max(N(0, 1), 0)] ≈ 0.40 m/s on average,
    a creep no filter can answer (it cannot command reverse): in a standoff at the
    roundabout entry two waiting cars crept into each other's disc for as long as they
    waited.  The two rules differ only for draws above cmd: at cmd ≥ 3σ, fewer than 2
    draws in 1000.
    """
    return cmd + min(max(draw, -cmd), cmd)


@dataclass(frozen=True)
class Measurements:
    """One tick of measurements: ``z[i, j]`` is observer i's measurement of car j."""

    t: float
    """Time of the tick [s]."""
    z: NDArray
    """(n_observers, n_targets, 4) of [x, y, speed, heading] [m, m, m/s, rad]; NaN rows
    where ``status != OK``."""
    status: NDArray
    """(n_observers, n_targets) int8: OK, DROPPED, OUT_OF_RANGE, NOT_SAMPLED or SELF."""

    def select(self, observers: ArrayLike, targets: ArrayLike) -> Measurements:
        """The sub-block of rows ``observers`` and columns ``targets`` (integer indices)."""
        rows = np.asarray(observers, dtype=int)[:, None]
        cols = np.asarray(targets, dtype=int)[None, :]
        return Measurements(self.t, self.z[rows, cols], self.status[rows, cols])


def wrap_angle(a: ArrayLike) -> NDArray:
    """Angle(s) wrapped to [−π, π] [rad] (rint is ~4× faster than a float modulo)."""
    a = np.asarray(a, dtype=float)
    return a - (2.0 * np.pi) * np.rint(a * (0.5 / np.pi))


class Sensor:
    """Noisy, lossy, range-limited measurements of every car by every car.

    ``true_states`` is an (N, 4+) array whose first four columns are
    [x, y, speed, heading] [m, m, m/s, rad] of the N cars (extra columns are
    ignored).  ``heading`` should be the direction of the chassis-centre velocity;
    on a 25 m ring the body yaw differs from it by about l_r/R ≈ 0.05 rad.
    """

    def __init__(self, params: NoiseParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self._std = params.measurement_std
        self._last_sample: int | None = None

    def set_params(self, params: NoiseParams) -> None:
        """Measure with ``params`` from now on (a scripted noise burst).  The random stream
        draws the same numbers whatever the values, so the rest of the trial's draws do
        not shift."""
        self.params = params
        self._std = params.measurement_std

    def _is_sample_tick(self, t: float) -> bool:
        # The sample index floor(t·rate) changes exactly on the sensor's grid; the
        # 1e-6 absorbs float error in t = k·dt.
        k = math.floor(t * self.params.rate + 1e-6)
        if k == self._last_sample:
            return False
        self._last_sample = k
        return True

    def measure(self, t: float, true_states: ArrayLike) -> Measurements:
        """Measurements of all N×N (observer, target) pairs at time t [s]."""
        s = np.asarray(true_states, dtype=float)[:, :4]
        n = s.shape[0]
        z = np.full((n, n, 4), np.nan)
        status = np.full((n, n), NOT_SAMPLED, dtype=np.int8)
        if not self._is_sample_tick(t):
            np.fill_diagonal(status, SELF)
            return Measurements(t, z, status)
        # Fixed draw order: noise block, then dropout uniforms, always full size.
        noise = self.rng.standard_normal((n, n, 4)) * self._std
        lost = self.rng.random((n, n)) < self.params.dropout
        gap = s[None, :, :2] - s[:, None, :2]
        far = np.hypot(gap[..., 0], gap[..., 1]) > self.params.range
        status[:] = OK
        status[lost] = DROPPED
        status[far] = OUT_OF_RANGE
        np.fill_diagonal(status, SELF)
        ok = status == OK
        meas = s[None, :, :] + noise
        meas[..., 3] = wrap_angle(meas[..., 3])
        z[ok] = meas[ok]
        return Measurements(t, z, status)
