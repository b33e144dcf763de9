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
        u = min(max(s, 0.0), self.length) / self.ds
        i = min(int(u), len(self.s) - 2)
        return i, u - i

    def sample(self, s: float) -> PathSample:
        """Interpolated point at arc length s (clamped to [0, length])."""
        i, f = self._index(s)
        x, y, z, h = (c[i] + f * (c[i + 1] - c[i]) for c in self._cols)
        return PathSample(x, y, z, h, self._kappa[i], self._grade[i])

    def position(self, s: float) -> tuple[float, float, float]:
        i, f = self._index(s)
        x, y, z = (c[i] + f * (c[i + 1] - c[i]) for c in self._cols[:3])
        return x, y, z

    def locate(
        self, xy: ArrayLike, s_hint: float, window: float = LOCATE_WINDOW
    ) -> tuple[float, float]:
        """Arc length and signed lateral offset (left positive) [m] of the nearest point.

        Walks from ``s_hint`` to the nearest sample (at most ``window`` m: cars move
        < 2 m per control tick), then projects onto the better adjacent segment.
        Plain Python floats: this runs for every car every tick.
        """
        x, y = float(xy[0]), float(xy[1])
        X, Y = self._cols[0], self._cols[1]
        n = len(X)
        i = min(max(int(s_hint / self.ds + 0.5), 0), n - 1)
        dx, dy = X[i] - x, Y[i] - y
        best = dx * dx + dy * dy  # products, not ** 2 (libm's pow): as the kernel does
        steps = int(window / self.ds)
        for step in (1, -1):
            k, moved = i, False
            while 0 <= k + step < n and abs(k + step - i) <= steps:
                dx, dy = X[k + step] - x, Y[k + step] - y
                d = dx * dx + dy * dy
                if d >= best:
                    break
                best, k, moved = d, k + step, True
            if moved:
                i = k
                break
        s_best, lat_best, d_best = self.s[i], 0.0, math.inf
        for j0 in (i - 1, i):
            if j0 < 0 or j0 + 1 >= n:
                continue
            ax, ay = X[j0], Y[j0]
            bx, by = X[j0 + 1] - ax, Y[j0 + 1] - ay
            t = ((x - ax) * bx + (y - ay) * by) / max(bx * bx + by * by, 1e-12)
            t = min(max(t, 0.0), 1.0)
            fx, fy = ax + t * bx, ay + t * by
            d = (x - fx) * (x - fx) + (y - fy) * (y - fy)
            if d < d_best:
                norm = math.sqrt(bx * bx + by * by) or 1.0
                lat = ((y - fy) * bx - (x - fx) * by) / norm
                s_best, lat_best, d_best = (j0 + t) * self.ds, lat, d
        return float(s_best), float(lat_best)

    def lateral_offsets(self, xy: ArrayLike) -> NDArray:
        """Unsigned distance [m] from each point of ``xy`` (m, 2) to the path (global search)."""
        xy = np.asarray(xy, dtype=float)
        d2 = np.sum((xy[:, None, :] - self.xy[None, ::4, :]) ** 2, axis=2)
        return np.sqrt(np.min(d2, axis=1))
