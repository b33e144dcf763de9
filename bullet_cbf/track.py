"""Tracks: the roundabout and the highway with an on-ramp, as lanes, routes and collision bodies.

Geometry is pure numpy (:mod:`bullet_cbf.geometry`); :meth:`Track.build` turns it
into static pybullet bodies in one client.

Why the road is shaped this way.  A rigid wheel crossing the seam between two
collision shapes gets a kick: Bullet makes contacts with the box edges inside the
contact margin, and at 20 m/s a car driven over 2 m road slabs bounced by 0.6 m
(coplanar tops, 0.5 m overlap) and by 1.2 m edge to edge; a triangle-mesh road and
a convex-hull embankment were as bad (impulse spikes of 50× the wheel load).  So
every flat road is the one infinite ground plane (z = 0, no seams at all), and a
change of height is made of single boxes whose seams are only where the geometry
really has a kink: a sag is one pitched box sunk into the plane (plane and box top
intersect in a line; no edge is touched) and a crest is the convex edge of a deck
that overhangs the next box by a few centimetres (see :class:`RampHighway`).  Lanes are
drawn as visual-only slabs; leaving the paved strips is detected geometrically
(:meth:`Track.off_road`).  The roundabout's central island is a raised cylinder
with a :data:`CURB_HEIGHT` curb.

Right-hand traffic; the roundabout circulates counter-clockwise.  Arms are named by
compass direction (x east, y north).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from bullet_cbf import import_pybullet
from bullet_cbf.geometry import Path, arc, hermite, join, line

p = import_pybullet()

CURB_HEIGHT = 0.25
"""Height of the island's curb above the road [m]."""
SLAB_MAX_TURN = math.radians(3.0)
"""Largest heading change inside one visual lane slab [rad]."""
SLAB_MAX_LENGTH = 25.0
"""Longest visual lane slab on curves [m]."""
COMPOUND_LIMIT = 16
"""pybullet keeps at most 16 children of a shape array (more are dropped silently)."""
ROUTE_END_MARGIN = 25.0
"""A car this close to the end of its route [m] brakes to a stop and stays there."""
ROAD_FRICTION = 1.0
"""Friction coefficient of the road surface (pybullet multiplies it with the tyre's)."""

ROAD_RGBA = (0.33, 0.33, 0.35, 1.0)
GRASS_RGBA = (0.42, 0.62, 0.35, 1.0)
ISLAND_RGBA = (0.25, 0.5, 0.25, 1.0)

ARMS = {"east": 0.0, "north": 90.0, "west": 180.0, "south": 270.0}
"""Roundabout arm directions [deg]."""


@dataclass(frozen=True)
class Route:
    """A named path a car follows, with its merge point (arc length, or None)."""

    name: str
    path: Path
    merge_s: float | None = None
    """Arc length of the point where this route joins the conflicting traffic [m]."""

    @property
    def length(self) -> float:
        return self.path.length


@dataclass(frozen=True)
class Strip:
    """A piece of paved surface: a centreline and its width [m] (drawn, and used for off-road)."""

    path: Path
    width: float


@dataclass(frozen=True)
class Slope:
    """A straight change of height: one box whose top runs from ``start`` to ``end``.

    ``start``/``end`` are (x, y, z) of the centreline [m]; ``width`` [m].  The box is
    extended ``sink`` m past any end at ground level so that it meets the ground
    plane in a line (a seamless sag).
    """

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    width: float
    sink: float = 4.0


@dataclass
class TrackBodies:
    """pybullet body ids of one built track."""

    ground: int
    road: list[int] = field(default_factory=list)
    """Collision bodies of raised road (slopes, decks)."""
    island: int | None = None
    lanes: list[int] = field(default_factory=list)
    """Visual-only lane slabs."""


class Track:
    """Base: lanes as strips, named routes, and the builder of collision geometry."""

    kind = "track"

    def __init__(self) -> None:
        self.routes: dict[str, Route] = {}
        self.strips: list[Strip] = []
        self.slopes: list[Slope] = []
        self.island_radius: float | None = None
        self.centre = (0.0, 0.0)

    def route(self, name: str) -> Route:
        return self.routes[name]

    @functools.cached_property
    def _narrowest_half_width(self) -> float:
        return min(st.width for st in self.strips) / 2

    def off_road(self, x: float, y: float, lateral: float) -> bool:
        """True when (x, y) is outside every paved strip.

        ``lateral`` is the offset from the car's own route [m]; within half the
        narrowest lane the answer is known without searching the other strips.
        """
        if abs(lateral) <= self._narrowest_half_width:
            return False
        pt = np.array([[x, y]])
        return all(st.path.lateral_offsets(pt)[0] > st.width / 2 for st in self.strips)

    # -- pybullet -----------------------------------------------------------------
    def build(self, client: int) -> TrackBodies:
        """Create the static bodies in ``client`` and return their ids."""
        ground_col = p.createCollisionShape(
            p.GEOM_PLANE, planeNormal=[0, 0, 1], physicsClientId=client
        )
        ground_vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=[600, 600, 0.01],
            visualFramePosition=[0, 0, -0.011],
            rgbaColor=GRASS_RGBA,
            physicsClientId=client,
        )
        ground = p.createMultiBody(0, ground_col, ground_vis, physicsClientId=client)
        p.changeDynamics(ground, -1, lateralFriction=ROAD_FRICTION, physicsClientId=client)
        bodies = TrackBodies(ground=ground)
        boxes = [b for strip in self.strips for b in _slabs(strip)]
        bodies.lanes = [
            _visual_compound(client, boxes[i : i + COMPOUND_LIMIT], ROAD_RGBA)
            for i in range(0, len(boxes), COMPOUND_LIMIT)
        ]
        bodies.road = [_slope_body(client, sl) for sl in self.slopes]
        if self.island_radius is not None:
            height = 2 * CURB_HEIGHT
            col = p.createCollisionShape(
                p.GEOM_CYLINDER, radius=self.island_radius, height=height, physicsClientId=client
            )
            vis = p.createVisualShape(
                p.GEOM_CYLINDER,
                radius=self.island_radius,
                length=height,
                rgbaColor=ISLAND_RGBA,
                physicsClientId=client,
            )
            bodies.island = p.createMultiBody(
                0, col, vis, basePosition=[*self.centre, 0.0], physicsClientId=client
            )
            p.changeDynamics(bodies.island, -1, lateralFriction=0.8, physicsClientId=client)
        return bodies


def _slope_body(client: int, sl: Slope) -> int:
    """One pitched box whose top face is the sloped road (see :class:`Slope`)."""
    a, b = np.array(sl.start, dtype=float), np.array(sl.end, dtype=float)
    u = (b - a) / np.linalg.norm(b - a)
    if a[2] < 1e-9:
        a = a - u * sl.sink
    if b[2] < 1e-9:
        b = b + u * sl.sink
    chord = b - a
    length = float(np.linalg.norm(chord))
    yaw = math.atan2(chord[1], chord[0])
    pitch = -math.atan2(chord[2], math.hypot(chord[0], chord[1]))
    thickness = max(a[2], b[2]) + sl.sink
    quat = p.getQuaternionFromEuler([0.0, pitch, yaw])
    rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    centre = (a + b) / 2 - rot[:, 2] * thickness / 2
    half = [length / 2, sl.width / 2, thickness / 2]
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=half, rgbaColor=list(ROAD_RGBA), physicsClientId=client
    )
    body = p.createMultiBody(
        0, col, vis, basePosition=centre.tolist(), baseOrientation=quat, physicsClientId=client
    )
    p.changeDynamics(body, -1, lateralFriction=ROAD_FRICTION, physicsClientId=client)
    return body


def _slabs(strip: Strip) -> list[tuple[list[float], list[float], list[float]]]:
    """Thin boxes (half extents, centre, quaternion) that draw ``strip`` on the ground."""
    path = strip.path
    out = []
    i0 = 0
    n = len(path.s)
    while i0 < n - 1:
        i1 = i0 + 1
        while (
            i1 < n - 1
            and abs(path.heading[i1 + 1] - path.heading[i0]) < SLAB_MAX_TURN
            and (path.s[i1 + 1] - path.s[i0] < SLAB_MAX_LENGTH or abs(path.curvature[i1]) < 1e-6)
        ):
            i1 += 1
        a, b = path.xy[i0], path.xy[i1]
        chord = b - a
        length = float(np.linalg.norm(chord))
        yaw = math.atan2(chord[1], chord[0])
        centre = [*((a + b) / 2).tolist(), 0.002]
        half = [length / 2 + 0.5, strip.width / 2, 0.004]
        out.append((half, centre, list(p.getQuaternionFromEuler([0.0, 0.0, yaw]))))
        i0 = i1
    return out


def _visual_compound(client: int, boxes: list, rgba: tuple) -> int:
    """A body with no collision shape that draws up to 16 slabs."""
    vis = p.createVisualShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(boxes),
        halfExtents=[b[0] for b in boxes],
        visualFramePositions=[b[1] for b in boxes],
        visualFrameOrientations=[b[2] for b in boxes],
        physicsClientId=client,
    )
    body = p.createMultiBody(0, -1, vis, physicsClientId=client)
    p.changeVisualShape(body, -1, rgbaColor=list(rgba), physicsClientId=client)
    return body


class Roundabout(Track):
    """A single-lane roundabout with four arms, each with an entry and an exit lane.

    Routes: ``<from>_<to>`` for every pair of arms (enter at ``from``, circulate ccw,
    leave at ``to``; merge point = where the entry joins the ring) and ``ring``
    (three laps of the circulating lane, starting at the east point).
    """

    kind = "roundabout"

    def __init__(
        self,
        radius: float = 30.0,
        lane_width: float = 5.0,
        arm_length: float = 150.0,
        entry_angle: float = 35.0,
        exit_angle: float = 30.0,
        flare: float = 30.0,
    ) -> None:
        super().__init__()
        self.radius = radius
        """Centreline radius of the circulating lane [m]."""
        self.lane_width = lane_width
        """Width of every lane [m]."""
        self.island_radius = radius - lane_width / 2 - 0.3
        offset = lane_width / 2 + 0.75  # half lane + half a splitter island
        delta = math.radians(entry_angle)
        delta_x = math.radians(exit_angle)
        r_out = radius + flare
        R = radius
        entries: dict[str, np.ndarray] = {}
        exits: dict[str, np.ndarray] = {}
        self.merge_angle: dict[str, float] = {}
        self.diverge_angle: dict[str, float] = {}
        for name, deg in ARMS.items():
            phi = math.radians(deg)
            u = np.array([math.cos(phi), math.sin(phi)])
            n_in = np.array([-math.sin(phi), math.cos(phi)])  # right of the inbound heading
            n_out = -n_in
            far_in = (R + arm_length) * u + offset * n_in
            near_in = r_out * u + offset * n_in
            th_m = phi + delta
            merge = R * np.array([math.cos(th_m), math.sin(th_m)])
            entries[name] = join(
                line(far_in, phi + math.pi, arm_length - flare),
                hermite(near_in, phi + math.pi, merge, th_m + math.pi / 2, 1.2),
            )
            th_x = phi - delta_x
            diverge = R * np.array([math.cos(th_x), math.sin(th_x)])
            near_out = r_out * u + offset * n_out
            exits[name] = join(
                hermite(diverge, th_x + math.pi / 2, near_out, phi, 1.2),
                line(near_out, phi, arm_length - flare),
            )
            self.merge_angle[name] = th_m
            self.diverge_angle[name] = th_x
            self.strips.append(Strip(Path(entries[name]), lane_width))
            self.strips.append(Strip(Path(exits[name]), lane_width))
        ring = arc((0, 0), R, 0.0, 2 * math.pi)
        self.strips.append(Strip(Path(ring), lane_width + 0.6))
        self.routes["ring"] = Route("ring", Path(arc((0, 0), R, 0.0, 6 * math.pi)))
        for a in ARMS:
            entry_len = Path(entries[a]).length
            for b in ARMS:
                th0 = self.merge_angle[a]
                th1 = self.diverge_angle[b]
                sweep = (th1 - th0) % (2 * math.pi)
                pts = join(entries[a], arc((0, 0), R, th0, th0 + sweep), exits[b])
                name = f"{a}_{b}"
                self.routes[name] = Route(name, Path(pts), merge_s=entry_len)


class RampHighway(Track):
    """A straight main lane and an on-ramp that comes down from an overpass, curves, and merges.

    Routes: ``main`` (the main lane, from x = −upstream; merge point where the ramp's
    centreline meets it) and ``ramp``: a flat deck ``height`` m up, a straight
    descent at ``grade``, a curve on the ground, a straight approach at
    ``merge_angle`` and a blend (the taper) into the main lane, then along it.
    ``ramp_reverse`` is the ramp driven backwards (it climbs), for tests of gravity.
    """

    kind = "ramp_merge"

    def __init__(
        self,
        lane_width: float = 4.0,
        upstream: float = 260.0,
        downstream: float = 400.0,
        height: float = 3.0,
        grade: float = 0.03,
        merge_angle: float = 25.0,
        approach: float = 70.0,
        deck: float = 40.0,
        blend_radius: float = 50.0,
    ) -> None:
        super().__init__()
        self.lane_width = lane_width
        self.height = height
        """Height of the overpass deck above the main lane [m]."""
        main = Path(line((-upstream, 0.0), 0.0, upstream + downstream))
        th = math.radians(merge_angle)
        d = np.array([math.cos(th), math.sin(th)])
        # The taper: a circular arc of ``blend_radius`` tangent to the main lane at the
        # merge point (x = 0).  A kinked merge cannot be driven at 20 m/s; the 50 m arc
        # allows √(a_lat·50) ≈ 14 m/s and keeps the two cars 11.7–15.7 m apart when
        # both are 38–46 m before the merge point (the paper's start range).  With a
        # 20° approach and an 80 m arc they started 8.4 m apart, converging: the
        # CBF-QPs were infeasible at spawn in several seeds (both cars braked level,
        # 1 collision in 20 seeds); 25°/50 m gave none in 20 seeds.
        rb = blend_radius
        q1 = np.array([-rb * math.sin(th), -rb * (1.0 - math.cos(th))])  # start of the arc
        q0 = q1 - approach * d  # start of the straight approach
        h_desc = math.radians(50.0)
        e = np.array([math.cos(h_desc), math.sin(h_desc)])
        bottom = q0 + np.array([-95.0, -60.0])  # foot of the descent
        descent = height / grade
        top = bottom - descent * e
        deck_start = top - deck * e
        pieces = [
            line(deck_start, h_desc, deck),
            line(top, h_desc, descent),
            hermite(bottom, h_desc, q0, th, 1.0),
            line(q0, th, approach),
            arc((0.0, -rb), rb, math.pi / 2 + th, math.pi / 2),
            line((0.0, 0.0), 0.0, downstream),
        ]
        plan = Path(join(*pieces))
        z = np.interp(plan.s, [0.0, deck, deck + descent], [height, height, 0.0])
        ramp = plan.with_elevation(z)
        merge_s, _ = ramp.locate((0.0, 0.0), float(ramp.length - downstream))
        self.routes["main"] = Route("main", main, merge_s=upstream)
        self.routes["ramp"] = Route("ramp", ramp, merge_s=merge_s)
        back = Path(ramp.xy[::-1], ramp.z[::-1])
        self.routes["ramp_reverse"] = Route("ramp_reverse", back)
        self.strips.append(Strip(main, lane_width + 1.0))
        self.strips.append(Strip(plan, lane_width + 1.0))
        w = lane_width + 1.0
        # The crest.  A box edge lying ahead of a wheel at road level is an obstacle to
        # Bullet's speculative contacts (within ~2·v·dt of it the wheel is pushed up and
        # back): deck and descent edge to edge threw the car 0.27 m at 20 m/s.  So the
        # descent box starts ``lip`` m past the crest, its start edge hidden 18 mm under
        # the deck, which reaches ``lip + 0.1`` m past the crest: a wheel rolls off the
        # deck's convex edge (moving away from it) and lands 2 cm lower on the descent's
        # face, as a rigid car leaving a 3 % crest at 20 m/s would fly anyway.
        lip = 0.6
        self.slopes.append(
            Slope((*deck_start, height), (*(top + (lip + 0.1) * e), height), w, sink=height)
        )
        self.slopes.append(Slope((*(top + lip * e), height - lip * grade), (*bottom, 0.0), w))


TRACKS = {"roundabout": Roundabout, "ramp_merge": RampHighway}
