"""Tracks: the roundabout and the highway with an on-ramp, as lanes, routes and collision bodies.

Geometry is pure numpy (:mod:`bullet_cbf.world.geometry`); :meth:`Track.build` turns it
into static pybullet bodies in one client (:mod:`bullet_cbf.world.road`).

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
with a :data:`~bullet_cbf.world.road.CURB_HEIGHT` curb.

Right-hand traffic; the roundabout circulates counter-clockwise.  Arms are named by
compass direction (x east, y north).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from bullet_cbf.world import road
from bullet_cbf.world.geometry import Path, arc, hermite, join, line
from bullet_cbf.world.road import TrackBodies

ROUTE_END_MARGIN = 25.0
"""A car this close to the end of its route [m] brakes to a stop and stays there."""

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

    def build(self, client: int) -> TrackBodies:
        """Create the static bodies in ``client`` and return their ids
        (:func:`bullet_cbf.world.road.build`)."""
        return road.build(self, client)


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
