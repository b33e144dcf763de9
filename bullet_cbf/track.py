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
import itertools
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
    """A straight piece of raised road: one box whose top face runs from ``start`` to ``end``.

    ``start``/``end`` are (x, y, z) of the top face's centreline ends [m] (already
    extended past the kinks, see :func:`slope_pieces`); ``width`` [m]; the box
    reaches ``depth`` m below its lower end (into the ground).
    """

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    width: float
    depth: float = 4.0


def descent_profile(
    height: float, grade: float, max_step: float = 0.025, step_length: float = 6.0
) -> list[tuple[float, float]]:
    """Kinks (distance along the descent [m], z [m]) of a descent from ``height`` to 0.

    The grade changes in steps of at most ``max_step`` [-] every ``step_length`` m
    at both ends (a vertical curve made of straight pieces), so that no kink is
    sharper than ``max_step``: a rigid car leaving a crest kink of θ at v flies
    (vθ)²/2g, 1.3 cm for 2.5 % at 20 m/s, against 11 cm for a sharp 7.5 % crest.
    """
    n = max(1, math.ceil(grade / max_step - 1e-9))
    ramp = [grade * i / n for i in range(1, n)]  # the transition grades
    drop = 2.0 * step_length * sum(ramp)
    main = (height - drop) / grade
    if main <= 0.0:
        raise ValueError(f"height {height} m is too low for a {grade:.1%} descent")
    pts = [(0.0, height)]
    for g, length in [*((g, step_length) for g in ramp), (grade, main)] + [
        (g, step_length) for g in reversed(ramp)
    ]:
        x, z = pts[-1]
        pts.append((x + length, z - g * length))
    pts[-1] = (pts[-1][0], 0.0)
    return pts


CREST_LIP = 0.6
"""How far past a crest kink the next, steeper piece starts [m] (see :func:`slope_pieces`)."""
SAG_OVERLAP = 1.0
"""How far past a sag kink the steeper piece continues under the next one [m]."""


def slope_pieces(
    origin: np.ndarray, direction: np.ndarray, kinks: list[tuple[float, float]], width: float
) -> list[Slope]:
    """The boxes of a straight road with a piecewise-linear profile (no seam a wheel hits).

    ``kinks`` are (distance from ``origin`` along ``direction`` [m], z [m]), going
    downhill.  A wheel must never run into a box edge:

    * **sag** (the grade eases): both pieces continue :data:`SAG_OVERLAP` m past the
      kink, each under the other's top face (a steeper plane is below a shallower one
      past their line), so the road is the upper envelope with a seamless kink line;
      the last piece continues under the ground plane by its depth.
    * **crest** (the grade steepens): a box edge lying ahead of a wheel at road level
      is an obstacle to Bullet's speculative contacts (deck and descent edge to edge
      threw the car 0.27 m at 20 m/s).  So the steeper piece starts :data:`CREST_LIP`
      m past the kink, its start edge hidden under the previous piece, which reaches
      ``CREST_LIP + 0.1`` m past the kink: a wheel rolls off a convex edge (moving away
      from it) and lands ≤ 2 cm lower, as a rigid car over that crest flies anyway.
    """
    kinks = list(kinks)
    grades = [(z0 - z1) / (x1 - x0) for (x0, z0), (x1, z1) in itertools.pairwise(kinks)]
    out = []
    for i, g in enumerate(grades):
        (x0, z0), (x1, _) = kinks[i], kinks[i + 1]
        lo, hi = x0, x1
        if i > 0:
            lo = x0 + CREST_LIP if g > grades[i - 1] else x0 - SAG_OVERLAP
        if i + 1 < len(grades):
            hi = x1 + (CREST_LIP + 0.1 if grades[i + 1] > g else SAG_OVERLAP)
        else:
            hi = x1 + 4.0  # under the ground plane
        za, zb = z0 - g * (lo - x0), z0 - g * (hi - x0)
        a, b = origin + lo * direction, origin + hi * direction
        out.append(Slope((*a, za), (*b, zb), width, depth=max(z0, 0.0) + 2.0))
    return out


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
    chord = b - a
    length = float(np.linalg.norm(chord))
    yaw = math.atan2(chord[1], chord[0])
    pitch = -math.atan2(chord[2], math.hypot(chord[0], chord[1]))
    thickness = abs(a[2] - b[2]) + sl.depth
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
    """A straight main lane and an on-ramp that comes down from an overpass and merges.

    Routes: ``main`` (the main lane, from x = −upstream; merge point where the ramp's
    centreline meets it) and ``ramp``: a straight at ``merge_angle`` to the main lane
    that starts on a flat deck ``height`` m up, comes down at ``grade`` (with
    vertical curves at both ends, :func:`descent_profile`), reaches the ground
    ``approach`` m before the taper, and blends into the main lane on a circular arc
    of ``blend_radius`` tangent to it at the merge point, then runs along it.
    ``ramp_reverse`` is the ramp driven backwards (it climbs), for tests of gravity.

    Why the descent lies on the last straight before the taper.  Cars start a few
    tens of metres before the merge point; a descent further up the ramp would be
    behind them, and gravity would play no part in any result.  With the defaults
    (3.5 m at 7.5 %, the ground reached at the start of the taper) a car 58 m
    before the merge point is 2.27 m up and one 38 m before it 0.77 m up.  The
    descent cannot come closer to the merge: along the taper the ramp lane already
    overlaps the main lane's strip, where a raised box would block the main lane.
    """

    kind = "ramp_merge"

    def __init__(
        self,
        lane_width: float = 4.0,
        upstream: float = 260.0,
        downstream: float = 400.0,
        height: float = 3.5,
        grade: float = 0.075,
        merge_angle: float = 25.0,
        approach: float = 0.0,
        deck: float = 30.0,
        blend_radius: float = 50.0,
    ) -> None:
        super().__init__()
        self.lane_width = lane_width
        self.height = height
        """Height of the overpass deck above the main lane [m]."""
        self.grade = grade
        """Grade of the descent's straight part [-]."""
        main = Path(line((-upstream, 0.0), 0.0, upstream + downstream))
        th = math.radians(merge_angle)
        d = np.array([math.cos(th), math.sin(th)])
        # The taper: a circular arc of ``blend_radius`` tangent to the main lane at the
        # merge point (x = 0).  A kinked merge cannot be driven at 20 m/s; the 50 m arc
        # allows √(a_lat·50) ≈ 14 m/s, and with a 25° approach the two lanes only meet
        # on the arc (a 20° approach and an 80 m arc had the cars start converging
        # side by side: infeasible CBF-QPs at spawn).
        rb = blend_radius
        q1 = np.array([-rb * math.sin(th), -rb * (1.0 - math.cos(th))])  # start of the arc
        profile = descent_profile(height, grade)
        descent = profile[-1][0]
        q0 = q1 - approach * d  # where the descent reaches the ground
        top = q0 - descent * d  # the crest's first kink
        deck_start = top - deck * d
        straight = deck + descent + approach
        pieces = [
            line(deck_start, th, straight),
            arc((0.0, -rb), rb, math.pi / 2 + th, math.pi / 2),
            line((0.0, 0.0), 0.0, downstream),
        ]
        plan = Path(join(*pieces))
        kinks = [(0.0, height)] + [(deck + x, z) for x, z in profile]
        s0 = 0.0  # the straight starts the route
        z = np.interp(plan.s, [x for x, _ in kinks], [z for _, z in kinks])
        ramp = plan.with_elevation(z)
        merge_s, _ = ramp.locate((0.0, 0.0), float(ramp.length - downstream))
        self.routes["main"] = Route("main", main, merge_s=upstream)
        self.routes["ramp"] = Route("ramp", ramp, merge_s=merge_s)
        back = Path(ramp.xy[::-1], ramp.z[::-1])
        self.routes["ramp_reverse"] = Route("ramp_reverse", back)
        self.strips.append(Strip(main, lane_width + 1.0))
        self.strips.append(Strip(plan, lane_width + 1.0))
        self.slopes = slope_pieces(deck_start, d, kinks, lane_width + 1.0)
        self.descent_kinks = [(s0 + x, z) for x, z in kinks]
        """(arc length along ``ramp`` [m], z [m]) of every kink of the descent's profile:
        the deck's start, the crest's vertical curve, the straight grade, the sag's."""


TRACKS = {"roundabout": Roundabout, "ramp_merge": RampHighway}
