"""Lane centrelines: resampled 3-D polylines with arc length, heading, curvature, elevation.

Everything here is pure numpy (no pybullet), so scenario validation can ask a track
for its routes without starting a physics client.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

SAMPLE_SPACING = 0.25
"""Spacing of centreline samples [m]."""


def line(p0: ArrayLike, heading: float, length: float) -> NDArray:
    """Points of a straight segment from p0 along ``heading`` [rad], ``length`` [m]."""
    n = max(2, math.ceil(length / SAMPLE_SPACING) + 1)
    u = np.linspace(0.0, length, n)
    p0 = np.asarray(p0, dtype=float)
    return p0 + u[:, None] * np.array([math.cos(heading), math.sin(heading)])


def arc(centre: ArrayLike, radius: float, theta0: float, theta1: float) -> NDArray:
    """Points of a circular arc from angle theta0 to theta1 [rad] (ccw if theta1 > theta0)."""
    n = max(2, math.ceil(abs(theta1 - theta0) * radius / SAMPLE_SPACING) + 1)
    th = np.linspace(theta0, theta1, n)
    return np.asarray(centre, dtype=float) + radius * np.column_stack([np.cos(th), np.sin(th)])


def hermite(p0: ArrayLike, h0: float, p1: ArrayLike, h1: float, scale: float = 1.0) -> NDArray:
    """A cubic Hermite curve from pose (p0, h0) to pose (p1, h1).

    The tangent magnitude is ``scale`` × the chord length, which gives curvature
    close to that of a circular arc for turns up to about 90°.
    """
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    chord = float(np.linalg.norm(p1 - p0))
    m0 = scale * chord * np.array([math.cos(h0), math.sin(h0)])
    m1 = scale * chord * np.array([math.cos(h1), math.sin(h1)])
    n = max(8, math.ceil(1.6 * chord / SAMPLE_SPACING))
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (
        (2 * t**3 - 3 * t**2 + 1) * p0
        + (t**3 - 2 * t**2 + t) * m0
        + (-2 * t**3 + 3 * t**2) * p1
        + (t**3 - t**2) * m1
    )


def join(*pieces: NDArray) -> NDArray:
    """Concatenate point sequences, dropping the duplicated joint points."""
    out = [pieces[0]]
    for piece in pieces[1:]:
        start = 1 if np.allclose(out[-1][-1], piece[0], atol=1e-6) else 0
        out.append(piece[start:])
    return np.vstack(out)


LOCATE_WINDOW = 6.0
"""How far :meth:`Path.locate` walks from its hint [m] (cars move < 2 m a control tick)."""


@dataclass(frozen=True)
class PathSample:
    """A point of a path: position [m], heading [rad], curvature [1/m], grade [-]."""

    x: float
    y: float
    z: float
    heading: float
    curvature: float
    grade: float


class Path:
    """A centreline resampled at :data:`SAMPLE_SPACING`, indexed by arc length s [m]."""

    def __init__(self, xy: ArrayLike, z: ArrayLike | None = None) -> None:
        xy = np.asarray(xy, dtype=float)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        xy = xy[keep]
        s_raw = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        z_raw = np.zeros(len(xy)) if z is None else np.asarray(z, dtype=float)[keep]
        self.length = float(s_raw[-1])
        n = max(2, round(self.length / SAMPLE_SPACING) + 1)
        self.s = np.linspace(0.0, self.length, n)
        self.ds = self.length / (n - 1)
        self.xy = np.column_stack(
            [np.interp(self.s, s_raw, xy[:, 0]), np.interp(self.s, s_raw, xy[:, 1])]
        )
        self.z = np.interp(self.s, s_raw, z_raw)
        d = np.gradient(self.xy, self.ds, axis=0, edge_order=2)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.curvature = np.gradient(self.heading, self.ds, edge_order=2)
        self.grade = np.gradient(self.z, self.ds)
        # Python lists make the scalar look-ups of the per-tick hot path cheap.
        self._cols = [c.tolist() for c in (self.xy[:, 0], self.xy[:, 1], self.z, self.heading)]
        self.columns = tuple(
            np.ascontiguousarray(c, dtype=float)
            for c in (self.xy[:, 0], self.xy[:, 1], self.z, self.heading, self.curvature,
                      self.grade, self.s)
        )  # fmt: skip
        """(x, y, z, heading, curvature, grade, s) per sample as C arrays: what the tick's
        kernel :func:`bullet_cbf.world.kernels.follow` reads."""
        self._kappa = self.curvature.tolist()
        self._grade = self.grade.tolist()

    def with_elevation(self, z_of_s: NDArray) -> Path:
        """The same plan-view path with elevation z(s) [m] (one value per sample)."""
        return Path(self.xy, z_of_s)

    def _index(self, s: float) -> tuple[int, float]:
        return sample_index(s, self.length, self.ds, len(self.s))

    def sample(self, s: float) -> PathSample:
        """Interpolated point at arc length s (clamped to [0, length])."""
        i, f = self._index(s)
        xs, ys, zs, hs = self._cols
        return PathSample(
            lerp(xs, i, f), lerp(ys, i, f), lerp(zs, i, f), lerp(hs, i, f), self._kappa[i],
            self._grade[i],
        )  # fmt: skip

    def position(self, s: float) -> tuple[float, float, float]:
        i, f = self._index(s)
        xs, ys, zs, _ = self._cols
        return lerp(xs, i, f), lerp(ys, i, f), lerp(zs, i, f)

    def locate(
        self, xy: ArrayLike, s_hint: float, window: float = LOCATE_WINDOW
    ) -> tuple[float, float]:
        """Arc length and signed lateral offset (left positive) [m] of the nearest point
        (:func:`nearest_on_path`).  The tick does the same in numba
        (:meth:`~bullet_cbf.world.lowlevel.LowLevel.follow`)."""
        s, lat = nearest_on_path(
            self._cols[0], self._cols[1], self.s, self.ds, float(xy[0]), float(xy[1]),
            s_hint, int(window / self.ds),
        )  # fmt: skip
        return float(s), float(lat)

    def lateral_offsets(self, xy: ArrayLike) -> NDArray:
        """Unsigned distance [m] from each point of ``xy`` (m, 2) to the path (global search)."""
        xy = np.asarray(xy, dtype=float)
        d2 = np.sum((xy[:, None, :] - self.xy[None, ::4, :]) ** 2, axis=2)
        return np.sqrt(np.min(d2, axis=1))


# Plain functions that numba also compiles (bullet_cbf.world.kernels): one source for
# the Python methods above and the tick's kernel.  Only what both run the same way:
# loops, ternaries for the float max/min (Python's: the first argument wins a tie),
# math.sqrt.


def sample_index(s: float, length: float, ds: float, n: int) -> tuple[int, float]:
    """The sample i before arc length s (clamped to [0, length]) and the fraction
    f ∈ [0, 1] of the way to sample i + 1, on n samples spaced ds [m]."""
    s = 0.0 if 0.0 > s else s
    u = (length if length < s else s) / ds
    i = min(int(u), n - 2)
    return i, u - i


def lerp(c, i: int, f: float) -> float:
    """The value a fraction f of the way from sample i to sample i + 1 of column c."""
    return c[i] + f * (c[i + 1] - c[i])


def floor_index(s: float, ds: float, n: int) -> int:
    """The sample at or before arc length s of n samples spaced ds [m] (clamped)."""
    return min(max(int(s / ds), 0), n - 1)


def nearest_on_path(xs, ys, ss, ds, x, y, s_hint, steps):
    """(s, lateral) of the point of the path nearest to (x, y) [m]: walks from the
    sample at ``s_hint`` to the nearest sample (at most ``steps`` samples: cars move
    < 2 m per control tick), then projects onto the better adjacent segment.
    ``xs``, ``ys``: the samples' coordinates; ``ss``: their arc lengths."""
    n = len(xs)
    i = min(max(int(s_hint / ds + 0.5), 0), n - 1)
    dx, dy = xs[i] - x, ys[i] - y
    best = dx * dx + dy * dy  # products, not ** 2: libm's pow differs from x*x at times
    for step in (1, -1):
        k, moved = i, False
        while 0 <= k + step < n and abs(k + step - i) <= steps:
            dx, dy = xs[k + step] - x, ys[k + step] - y
            d = dx * dx + dy * dy
            if d >= best:
                break
            best, k, moved = d, k + step, True
        if moved:
            i = k
            break
    s_best, lat_best, d_best = ss[i], 0.0, math.inf
    for j0 in (i - 1, i):
        if j0 < 0 or j0 + 1 >= n:
            continue
        ax, ay = xs[j0], ys[j0]
        bx, by = xs[j0 + 1] - ax, ys[j0 + 1] - ay
        b2 = bx * bx + by * by
        t = ((x - ax) * bx + (y - ay) * by) / (1e-12 if 1e-12 > b2 else b2)
        t = 0.0 if 0.0 > t else t
        t = 1.0 if 1.0 < t else t
        fx, fy = ax + t * bx, ay + t * by
        d = (x - fx) * (x - fx) + (y - fy) * (y - fy)
        if d < d_best:
            norm = math.sqrt(b2)
            norm = 1.0 if norm == 0.0 else norm
            lat = ((y - fy) * bx - (x - fx) * by) / norm
            s_best, lat_best, d_best = (j0 + t) * ds, lat, d
    return s_best, lat_best
