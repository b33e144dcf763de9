"""The physics of the full-size car: speed holding, tracking, braking, grade, collisions.

Every test builds its own :class:`bullet_cbf.world.world.World` (its own pybullet client)
and closes it; the track geometry (pure numpy) is shared per module.  Cars are
driven by the real low level (pure pursuit + speed loop) unless a test needs an
open-loop actuation, which then calls :meth:`Car.command` directly.  Tolerances are
the requirements', not what the code happens to produce.
"""

from __future__ import annotations

import itertools
import math
import struct
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
import pytest

from bullet_cbf import scenario
from bullet_cbf.sim import Simulation
from bullet_cbf.world import road
from bullet_cbf.world.geometry import Path
from bullet_cbf.world.lowlevel import BRAKE_GUARANTEED, G, LowLevel, LowLevelParams
from bullet_cbf.world.track import RampHighway, Roundabout, Route
from bullet_cbf.world.vehicle import WHEELS, Car, CarParams, CarState
from bullet_cbf.world.world import World

PRM = CarParams()
LLP = LowLevelParams()
MU = PRM.tyre_friction * road.ROAD_FRICTION
"""Tyre–road friction coefficient the contact really uses (pybullet multiplies them)."""
FREE_SPIN = 200.0
"""A wheel target [rad/s] (64 m/s) far above any speed here: the motor saturates."""
TWIN_OFFSET = np.array([0.0, 500.0])
"""Shift of a flat copy of a route: far from every slope body, on the ground plane."""


@pytest.fixture(scope="module")
def highway() -> RampHighway:
    return RampHighway()


@pytest.fixture(scope="module")
def roundabout() -> Roundabout:
    return Roundabout()


# -- a small driving harness ------------------------------------------------------------
@dataclass
class Log:
    """Per-tick samples, taken before the tick's command (state at time ``t``)."""

    t: list[float] = field(default_factory=list)
    s: list[float] = field(default_factory=list)
    lateral: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    z: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


class Driver:
    """One car on one path in ``world``: spawn, observe, and low-level commands."""

    def __init__(self, world: World, path: Path, s0: float, v0: float, name: str = "car") -> None:
        self.world, self.path = world, path
        q = path.sample(s0)
        self.car: Car = world.add_car(name)
        self.car.spawn(q.x, q.y, q.z, q.heading, q.grade, v0)
        world.register(name)
        dt = world.substeps * world.physics_dt
        self.low = LowLevel(path, self.car.params, LLP, dt, v0)
        self.s = s0
        self.log = Log()

    def observe(self) -> CarState:
        st = self.car.state()
        self.s, lat = self.path.locate((st.x, st.y), self.s)
        lg = self.log
        lg.t.append(self.world.time)
        lg.s.append(self.s)
        lg.lateral.append(lat)
        lg.speed.append(st.speed)
        lg.x.append(st.x)
        lg.y.append(st.y)
        lg.z.append(st.z)
        lg.yaw.append(st.yaw)
        return st

    def steer(self, st: CarState) -> tuple[float, float]:
        return self.low.ackermann(self.low.steering(st, self.s))

    def drive(self, st: CarState, v_cmd: float, emergency: bool = False) -> None:
        """Pure pursuit and the speed loop, as the simulation does."""
        left, right = self.steer(st)
        grade = self.path.sample(self.s).grade
        omega, torque, braking = self.low.wheel_command(st, v_cmd, grade, emergency)
        self.car.command(left, right, omega, torque, braking)


def flat_twin(route: Route) -> Path:
    """The plan view of ``route`` moved by :data:`TWIN_OFFSET`, at z = 0 (same headings)."""
    return Path(route.path.xy + TWIN_OFFSET)


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


# -- 1. speed holding and lane keeping on the straight -----------------------------------
@pytest.mark.parametrize("v0", [20.0, 0.0])
def test_main_lane_settles_at_commanded_speed_on_centreline(highway, v0):
    """20 m/s commanded on ``main`` from s = 10: settles at 20 ± 0.5 m/s, lateral RMS ≤ 0.3 m."""
    route = highway.route("main")
    # from rest the reference slews at accel_max: ~6.7 s, then settle
    duration = 5.0 if v0 > 0 else 20.0 / LLP.accel_max + 4.0
    with World(highway) as w:
        d = Driver(w, route.path, 10.0, v0)
        for _ in range(round(duration / 0.05)):
            d.drive(d.observe(), 20.0)
            w.step([])
        d.observe()
    a = d.log.arrays()
    settled = a["speed"][a["t"] >= a["t"][-1] - 2.0]
    assert np.all(np.abs(settled - 20.0) <= 0.5), (settled.min(), settled.max())
    assert rms(a["lateral"]) <= 0.3
    assert a["s"][-1] > 10.0 + 0.5 * 20.0 * duration  # it really drove down the lane


# -- 2. a lap of the ring at the curvature limit ----------------------------------------------
def test_ring_lap_at_curvature_speed_limit_stays_on_centreline(roundabout):
    """A full lap (2πR of arc) at LowLevel.speed_limit stays within 0.5 m of the centreline.

    Max |lateral| counts after 1 s of settling; the lap is driven at the limit
    √(a_lat · R) (≈ 9.5 m/s on the 30 m ring), so the mean lap speed must be close to it.
    """
    route = roundabout.route("ring")
    radius = roundabout.radius
    lap = 2 * math.pi * radius
    v_ring = math.sqrt(LLP.lat_accel_max * radius)
    with World(roundabout) as w:
        d = Driver(w, route.path, 0.0, v_ring)
        # 1 s settling + the lap, with 20 % margin for the lap to be called done
        max_ticks = round((1.0 + 1.2 * lap / v_ring) / 0.05)
        s_settled = None
        for _ in range(max_ticks):
            st = d.observe()
            if s_settled is None and w.time >= 1.0 - 1e-9:
                s_settled = d.s
                i_settled = len(d.log.t) - 1
            if s_settled is not None and d.s >= s_settled + lap:
                break
            d.drive(st, d.low.speed_limit(d.s))
            w.step([])
    a = d.log.arrays()
    assert s_settled is not None and a["s"][-1] >= s_settled + lap, "lap not completed in time"
    # the commanded speed over the lap is the curvature limit of the ring
    limits = np.array([d.low.speed_limit(s) for s in a["s"][i_settled:]])
    assert np.allclose(limits, v_ring, rtol=0.01), (limits.min(), limits.max())
    lap_time = a["t"][-1] - a["t"][i_settled]
    assert (a["s"][-1] - s_settled) / lap_time == pytest.approx(v_ring, rel=0.05)
    max_lat = float(np.max(np.abs(a["lateral"][i_settled:])))
    assert max_lat <= 0.5, max_lat
    # the lap closes: back where it was after settling (the ring is a circle)
    gap = math.hypot(a["x"][-1] - a["x"][i_settled], a["y"][-1] - a["y"][i_settled])
    assert gap < 1.0, gap


# -- 3. braking -----------------------------------------------------------------------------
RATES = [60.0, 120.0]
"""Physics rates of the braking tests: World's default, and the rate for contact detail."""


@pytest.mark.parametrize("rate", RATES)
def test_emergency_brake_distance_is_friction_limited(highway, rate):
    """Full braking from 20 m/s stops within [0.99, 1.5] × v²/(2 μ g).

    μ = tyre friction × road friction.  The distance runs from the chassis position
    where the brake is first commanded to where the speed falls below 0.05 m/s.  The
    lower bound has 1 % slack under the friction limit: Bullet's rigid contact stops
    the car slightly shorter than μ g allows (measured 0.992 × at 60 Hz, 0.996 × at
    120 Hz: 0.4–0.8 % more deceleration than μ g), which is not a fault of the car model.
    """
    route = highway.route("main")
    with World(highway, physics_rate=rate) as w:
        d = Driver(w, route.path, 10.0, 20.0)
        brake_at = brake_v = stop_at = None
        for _ in range(round(5.0 / 0.05)):
            st = d.observe()
            emergency = w.time >= 1.0 - 1e-9
            if emergency and brake_at is None:
                brake_at, brake_v = (st.x, st.y), st.speed
            if brake_at is not None and abs(st.speed) < 0.05:
                stop_at = (st.x, st.y)
                break
            d.drive(st, 20.0, emergency)
            w.step([])
    assert brake_at is not None and stop_at is not None, "did not stop within 4 s of braking"
    assert abs(brake_v - 20.0) < 0.5
    distance = math.dist(brake_at, stop_at)
    limit = brake_v**2 / (2 * MU * G)
    ratio = distance / limit
    assert 0.99 <= ratio <= 1.5, (distance, limit, ratio)


BRAKE_CASES = [
    ("highway", "main", 40.0, 5.0), ("highway", "main", 40.0, 12.0),
    ("highway", "main", 40.0, 20.0), ("highway", "main", 40.0, 25.0),
    ("roundabout", "ring", 40.0, 5.0), ("roundabout", "ring", 40.0, 10.0),
    ("highway", "ramp", 40.0, 5.0), ("highway", "ramp", 40.0, 12.0),
    ("highway", "ramp", 40.0, 20.0),
]  # fmt: skip
"""(track, route, arc length where the brake starts [m], speed [m/s]) of the emergency
brake tests: straight, the ring (κ = 1/30 m; 10 m/s is its curve limit √(a_lat/κ) ≈ 11),
and the ramp's 7.5 % descent (s = 30…89 m), each at 5–25 m/s where the car can drive."""


@pytest.mark.parametrize(("track", "route", "s_brake", "v0"), BRAKE_CASES)
def test_emergency_brake_obeys_friction_and_keeps_the_lane(request, track, route, s_brake, v0):
    """The emergency brake decelerates at most 1.05 μg in every tick, stops no shorter
    than 0.95 v²/(2μg), keeps the car within 0.5 m of its lane centre, and gives the
    deceleration the filters may count on (``BRAKE_GUARANTEED`` ≤ mean ≤ 1.05
    ``decel_max``, over the stop)."""
    tr = request.getfixturevalue(track)
    path = tr.route(route).path
    with World(tr) as w:
        d = Driver(w, path, s_brake - v0 * 1.0, v0)
        s_at = v_at = None
        for _ in range(round((1.5 + v0 / LLP.decel_max + 2.0) / 0.05)):
            st = d.observe()
            if s_at is None and d.s >= s_brake:
                s_at, v_at, k0 = d.s, st.speed, len(d.log.t) - 1
            if s_at is not None and st.speed < 0.05:
                break
            d.drive(st, v0, emergency=s_at is not None)
            w.step([])
    a = d.log.arrays()
    assert s_at is not None and a["speed"][-1] < 0.05, "did not stop"
    assert abs(v_at - v0) < 0.6, v_at
    t, v = a["t"][k0:], a["speed"][k0:]
    w = 5  # 0.25 s: a friction force, not the jolt of a wheel on a descent's kink
    decel = -(v[w:] - v[:-w]) / (t[w:] - t[:-w])
    assert decel.max() <= 1.05 * MU * G, (decel.max(), MU * G)
    distance = a["s"][-1] - s_at
    assert distance >= 0.95 * v_at**2 / (2 * MU * G), distance
    mean = v_at**2 / (2 * distance)
    assert BRAKE_GUARANTEED <= mean <= 1.05 * LLP.decel_max, mean
    assert np.abs(a["lateral"][k0:]).max() <= 0.5, np.abs(a["lateral"][k0:]).max()


@pytest.mark.parametrize(
    "rate",
    [
        RATES[0],
        RATES[1],
    ],
)
def test_service_brake_respects_decel_max(highway, rate):
    """A command drop 20 → 0 m/s (no emergency) decelerates at ≤ decel_max + 0.5 m/s².

    The deceleration is the speed change over each control tick (0.05 s).
    """
    route = highway.route("main")
    with World(highway, physics_rate=rate) as w:
        d = Driver(w, route.path, 10.0, 20.0)
        for _ in range(round((1.0 + 20.0 / LLP.decel_max + 3.0) / 0.05)):
            st = d.observe()
            d.drive(st, 20.0 if w.time < 1.0 - 1e-9 else 0.0)
            w.step([])
        d.observe()
    a = d.log.arrays()
    after = a["t"] >= 1.0 - 1e-9
    t, v = a["t"][after], a["speed"][after]
    decel = -np.diff(v) / np.diff(t)
    assert decel.max() <= LLP.decel_max + 0.5, decel.max()
    # and it does brake: to a standstill, at a sensible rate
    assert v[-1] < 0.1
    t_stop = t[np.argmax(v < 0.1)] - t[0]
    assert t_stop < 2.0 * 20.0 / LLP.decel_max, t_stop


# -- 4. gravity ---------------------------------------------------------------------------------
def _constant_torque_run(world: World, path: Path, s0: float, s1: float, v0: float) -> Driver:
    """Drive ``path`` from ``s0`` to ``s1`` at a fixed 400 N·m per rear wheel (steered)."""
    d = Driver(world, path, s0, v0)
    for _ in range(2000):
        st = d.observe()
        if d.s >= s1:
            break
        left, right = d.steer(st)
        d.car.command(left, right, FREE_SPIN, 400.0, False)
        world.step([])
    assert d.s >= s1
    return d


def _speed_after(d: Driver, distance: float) -> float:
    a = d.log.arrays()
    return float(np.interp(a["s"][0] + distance, a["s"], a["speed"]))


def _slope_span(route: Route) -> tuple[float, float]:
    """Arc lengths where the route's elevation starts and stops changing."""
    moving = np.flatnonzero(np.abs(np.diff(route.path.z)) > 1e-9)
    return float(route.path.s[moving[0]]), float(route.path.s[moving[-1] + 1])


@pytest.fixture(scope="module")
def gravity_share(highway) -> float:
    """Fraction of g·Δz that ends up in ½v²: the wheels' spin (Σ I/r²) takes the rest."""
    with World(highway) as w:
        car = w.add_car("car")
        car.spawn(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        spin = sum(
            max(p.getDynamicsInfo(car.body, j, physicsClientId=w.client)[2])
            for j in car.wheel_joints
        )
    return PRM.mass / (PRM.mass + spin / PRM.wheel_radius**2)


def _graded_flat_and_twin(highway, route, s0: float, s1: float, v0: float = 12.0):
    """Constant-torque runs over [s0, s1] of ``route``, the flat main lane and the route's
    flat twin (same headings and curves, z = 0), each in its own world.

    Returns the graded run and the three speeds after s1 − s0 m [m/s].
    """
    dist = s1 - s0
    runs = []
    for path, a, b in (
        (route.path, s0, s1),
        (highway.route("main").path, 10.0, 10.0 + dist),
        (flat_twin(route), s0, s1),
    ):
        with World(highway) as w:
            runs.append(_constant_torque_run(w, path, a, b, v0))
    return runs[0], tuple(_speed_after(r, dist) for r in runs)


def test_climb_loses_speed_and_follows_the_ramp(highway, gravity_share):
    """Constant torque up ``ramp_reverse``: slower than on the flat main lane.

    Also: chassis z = route z + chassis height within 5 cm along the climb, and the
    loss against a flat copy of the same route (same headings and curves) is the
    potential energy g·Δz within 10 %.
    """
    route = highway.route("ramp_reverse")
    foot, _ = _slope_span(route)
    # up to 4 m short of the crest's vertical curve: driven backwards, each crest lip
    # (a piece overhangs the steeper one by 0.1 m, ≤ 2 cm above it; see
    # track.slope_pieces) is a step up
    length = route.path.length
    kinks = highway.descent_kinks
    curve_start, z_curve = next(  # top of the straight grade
        a
        for a, b in itertools.pairwise(kinks)
        if (a[1] - b[1]) / (b[0] - a[0]) == pytest.approx(highway.grade)
    )
    s0, s1 = foot - 10.0, length - curve_start - 4.0
    climb, (v_climb, v_flat, v_twin) = _graded_flat_and_twin(highway, route, s0, s1)
    assert v_climb < v_flat, (v_climb, v_flat)

    a = climb.log.arrays()
    on = (a["s"] >= foot) & (a["s"] <= s1)
    assert on.sum() > 50
    road_z = np.array([route.path.sample(s).z for s in a["s"][on]])
    assert road_z.max() > z_curve - 0.5  # the samples do span the climb
    z_err = np.abs(a["z"][on] - road_z - PRM.chassis_height)
    assert z_err.max() <= 0.05, z_err.max()

    dz = route.path.sample(s1).z - route.path.sample(s0).z
    loss = 0.5 * (v_twin**2 - v_climb**2)
    assert loss == pytest.approx(G * dz * gravity_share, rel=0.10), (loss, G * dz)


def test_descent_gains_speed(highway, gravity_share):
    """Constant torque down ``ramp`` (3.5 → 0 m): faster than on the flat main lane.

    Against a flat copy of the same route, the gain is g·Δz within 10 %.  The car
    starts on the slope, past the crest (the crest is tested on its own below).
    """
    route = highway.route("ramp")
    crest, foot = _slope_span(route)
    s0, s1 = crest + 5.0, foot + 5.0
    _, (v_down, v_flat, v_twin) = _graded_flat_and_twin(highway, route, s0, s1)
    assert v_down > v_flat, (v_down, v_flat)
    dz = route.path.sample(s0).z - route.path.sample(s1).z
    gain = 0.5 * (v_down**2 - v_twin**2)
    assert gain == pytest.approx(G * dz * gravity_share, rel=0.10), (gain, G * dz)


def test_crest_does_not_throw_the_car(highway):
    """Over the crest at 8–20 m/s the chassis stays within 5 cm of road z + chassis height.

    The crest is a vertical curve of 2.5 % kinks (the grade is 7.5 %): a rigid car
    leaving a sharp 2.5 % kink at 20 m/s flies at most (vθ)²/2g ≈ 1.3 cm.
    """
    route = highway.route("ramp")
    crest, _ = _slope_span(route)
    worst = 0.0
    for v in (8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0):
        with World(highway) as w:
            d = Driver(w, route.path, crest - 15.0, v)
            while d.s < crest + 15.0:
                d.drive(d.observe(), v)
                w.step([])
        a = d.log.arrays()
        near = a["s"] >= crest - 5.0
        road = np.array([route.path.sample(s).z for s in a["s"][near]])
        err = np.abs(a["z"][near] - road - PRM.chassis_height)
        worst = max(worst, float(err.max()))
    assert worst <= 0.05, worst


# -- 5. diagonal drive -------------------------------------------------------------------------


@pytest.mark.parametrize("heading_deg", [30.0, 45.0])
def test_diagonal_straight_drive_holds_heading(roundabout, heading_deg):
    """No steering at 15 m/s for 10 s off the axes: heading within 0.5°, drift < 0.2 m.

    Cylinder wheel colliders snap a car towards the world axes; spheres must not.
    """
    psi = math.radians(heading_deg)
    x0, y0 = 40.0, 40.0  # on the ground plane, clear of the island and the arms
    u = np.array([math.cos(psi), math.sin(psi)])
    with World(roundabout) as w:
        car = w.add_car("car")
        car.spawn(x0, y0, 0.0, psi, 0.0, 15.0)
        w.register("car")
        low = LowLevel(Path([[0.0, 0.0], [1.0, 0.0]]), car.params, LLP, 0.05, 15.0)
        yaws, pts = [], []
        for _ in range(round(10.0 / 0.05)):
            st = car.state()
            yaws.append(st.yaw)
            pts.append((st.x, st.y))
            omega, torque, braking = low.wheel_command(st, 15.0, 0.0, False)
            car.command(0.0, 0.0, omega, torque, braking)
            w.step([])
        st = car.state()
        yaws.append(st.yaw)
        pts.append((st.x, st.y))
    rel = np.asarray(pts) - [x0, y0]
    along = rel @ u
    drift = rel @ np.array([-u[1], u[0]])
    dyaw = np.degrees(np.angle(np.exp(1j * (np.asarray(yaws) - psi))))
    max_dyaw, max_drift = float(np.max(np.abs(dyaw))), float(np.max(np.abs(drift)))
    assert max_dyaw <= 0.5, max_dyaw
    assert max_drift < 0.2, max_drift
    assert along[-1] > 0.95 * 15.0 * 10.0  # it did drive the 150 m


# -- 6. collisions -------------------------------------------------------------------------------
def _two_cars_on_main(gap: float, rear_speed: float, front_speed: float, duration: float) -> str:
    return f"""
name = "physics_two_cars"
duration = {duration}
seed = 0

[track]
type = "ramp_merge"

[noise]
motion_std = 0.0

[[vehicles]]
id = "rear"
route = "main"
start = {{ s = 80.0 }}
speed = {rear_speed}
controller = "constant"
params = {{ speed = {rear_speed}, respect_curves = false }}

[[vehicles]]
id = "front"
route = "main"
start = {{ s = {80.0 + gap} }}
speed = {front_speed}
controller = "constant"
params = {{ speed = {front_speed}, respect_curves = false }}
"""


def _run_pair(text: str) -> tuple[list[dict], np.ndarray, np.ndarray]:
    sc = scenario.loads(text, "physics_two_cars.toml")
    with Simulation(sc) as sim:
        ts, dist = [0.0], []
        ra, fa = sim.agents["rear"].state, sim.agents["front"].state
        dist.append(math.hypot(ra.x - fa.x, ra.y - fa.y))
        for tick in sim.run():
            rows = {r["vehicle"]: r for r in tick.rows}
            ts.append(tick.t)
            dist.append(
                math.hypot(
                    rows["rear"]["x"] - rows["front"]["x"], rows["rear"]["y"] - rows["front"]["y"]
                )
            )
        collisions = list(sim.log.collisions)
    return collisions, np.asarray(ts), np.asarray(dist)


def test_rear_end_collision_is_recorded_when_the_gap_closes():
    """20 m/s into a standing car 20 m ahead: one collision, impulse > 0, at gap closure ± 0.3 s."""
    collisions, t, dist = _run_pair(_two_cars_on_main(20.0, 20.0, 0.0, 3.0))
    closed = dist <= PRM.length
    assert closed.any(), dist.min()
    t_closed = float(t[np.argmax(closed)])
    assert collisions, "no collision recorded"
    first = collisions[0]
    assert {first["a"], first["b"]} == {"rear", "front"}
    assert first["impulse"] > 0.0
    assert abs(first["t"] - t_closed) <= 0.3, (first["t"], t_closed)


def test_well_spaced_cars_do_not_collide():
    """Two cars at the same 20 m/s, 40 m apart: no collision is recorded."""
    collisions, _, dist = _run_pair(_two_cars_on_main(40.0, 20.0, 20.0, 4.0))
    assert collisions == []
    assert dist.min() > 30.0


def test_collision_impulse_is_physical():
    """The recorded impulse of the 20 m/s rear-end hit lies in [m v/4, m v] [N·s].

    Equal masses, one at rest: a plastic impact exchanges m v/2; the recorded event is
    one control tick (0.05 s) of contact, so it cannot exceed the closing momentum m v
    (the drive and brake forces add < 2 % in 0.05 s).
    """
    collisions, _, _ = _run_pair(_two_cars_on_main(20.0, 20.0, 0.0, 1.5))
    assert collisions
    momentum = PRM.mass * 20.0
    impulse = collisions[0]["impulse"]
    assert momentum / 4 <= impulse <= momentum, (impulse, momentum)


# -- 7. off-road -------------------------------------------------------------------------------
def test_off_road_detection(highway):
    """A car steering away (0.3 rad) leaves the lane and is reported; a tracking car is not."""
    route = highway.route("main")
    half = (highway.lane_width + 1.0) / 2  # the paved strip of the main lane
    with World(highway) as w:
        away = Driver(w, route.path, 30.0, 10.0, "away")
        stay = Driver(w, route.path, 80.0, 10.0, "stay")
        flags_away, flags_stay, y_away = [], [], []
        for _ in range(round(3.0 / 0.05)):
            st = away.observe()
            flags_away.append(highway.off_road(st.x, st.y, away.log.lateral[-1]))
            y_away.append(st.y)
            omega, torque, braking = away.low.wheel_command(st, 10.0, 0.0, False)
            left, right = away.low.ackermann(0.3)
            away.car.command(left, right, omega, torque, braking)
            st2 = stay.observe()
            flags_stay.append(highway.off_road(st2.x, st2.y, stay.log.lateral[-1]))
            stay.drive(st2, 10.0)
            w.step(w.pairs())
    y_away = np.abs(np.asarray(y_away))
    assert any(flags_away), y_away.max()
    assert y_away.max() > half + 2.0  # it really left the lane
    # the main lane runs along y = 0 there, nothing else paved nearby: off ⇔ |y| > half
    assert flags_away == [bool(y > half) for y in y_away]
    assert not any(flags_stay)
    assert max(abs(v) for v in stay.log.lateral) < 0.3


# -- 8. determinism and isolation ----------------------------------------------------------------
def _tick_and_record(d: Driver, out: list[bytes]) -> None:
    """Command one tick (the speed command steps at 1.5 s); append the pybullet state bytes."""
    w, c, body = d.world, d.world.client, d.car.body
    d.drive(d.observe(), 5.0 if w.time < 1.5 else 12.0)
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
    lin, ang = p.getBaseVelocity(body, physicsClientId=c)
    joints = p.getJointStates(body, d.car.wheel_joints + d.car.steer_joints, physicsClientId=c)
    values = [*pos, *orn, *lin, *ang, *(js[0] for js in joints), *(js[1] for js in joints)]
    out.append(struct.pack(f"{len(values)}d", *values))


def test_worlds_are_deterministic_and_isolated(roundabout):
    """Two Worlds stepped interleaved reproduce a lone World byte for byte; distinct clients."""
    route = roundabout.route("ring")
    n = 60
    alone = World(roundabout)
    w1 = w2 = None
    rec0: list[bytes] = []
    rec1: list[bytes] = []
    rec2: list[bytes] = []
    try:
        d0 = Driver(alone, route.path, 0.0, 8.0)
        for _ in range(n):
            _tick_and_record(d0, rec0)
            alone.step([])
        w1, w2 = World(roundabout), World(roundabout)
        assert len({alone.client, w1.client, w2.client}) == 3
        d1, d2 = Driver(w1, route.path, 0.0, 8.0), Driver(w2, route.path, 0.0, 8.0)
        for _ in range(n):
            _tick_and_record(d1, rec1)
            _tick_and_record(d2, rec2)
            w1.step([])
            w2.step([])
    finally:
        for w in (alone, w1, w2):
            if w is not None:
                w.close()
    assert len(rec0) == n
    assert b"".join(rec1) == b"".join(rec0)
    assert b"".join(rec2) == b"".join(rec0)
    # the run was not trivial: the car moved and turned
    assert d0.log.s[-1] > 10.0 and abs(d0.log.yaw[-1] - d0.log.yaw[0]) > 0.2


# -- 9. the car as specified ---------------------------------------------------------------------
def test_car_mass_dimensions_and_sphere_wheels(highway):
    """Chassis 1500 kg box 4.5 × 1.8 × 0.6 m; wheels are r = 0.32 m spheres at the axle spots."""
    with World(highway) as w:
        car = w.add_car("car")
        car.spawn(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        c, body = w.client, car.body
        assert p.getDynamicsInfo(body, -1, physicsClientId=c)[0] == pytest.approx(1500.0)
        n = p.getNumJoints(body, physicsClientId=c)
        total = sum(p.getDynamicsInfo(body, j, physicsClientId=c)[0] for j in range(-1, n))
        assert total == pytest.approx(PRM.mass)

        (chassis,) = p.getCollisionShapeData(body, -1, physicsClientId=c)
        assert chassis[2] == p.GEOM_BOX
        assert chassis[3] == pytest.approx((PRM.length, PRM.width, 0.6))

        assert len(car.wheel_joints) == len(WHEELS) == 4
        for j in car.wheel_joints:
            shapes = p.getCollisionShapeData(body, j, physicsClientId=c)
            assert len(shapes) == 1
            assert shapes[0][2] == p.GEOM_SPHERE
            assert shapes[0][3][0] == pytest.approx(PRM.wheel_radius)
            assert p.getDynamicsInfo(body, j, physicsClientId=c)[1] == pytest.approx(
                PRM.tyre_friction
            )

        for _ in range(20):  # settle on the ground plane
            w.step([])
        base, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
        assert base[2] == pytest.approx(PRM.chassis_height, abs=0.01)
        inv_pos, inv_orn = p.invertTransform(base, orn)
        centres = []
        for j in car.wheel_joints:
            world_pos = p.getLinkState(body, j, physicsClientId=c)[0]
            local, _ = p.multiplyTransforms(inv_pos, inv_orn, world_pos, [0, 0, 0, 1])
            centres.append(local)
    xs = sorted(round(q[0], 3) for q in centres)
    ys = sorted(round(q[1], 3) for q in centres)
    assert xs[-1] - xs[0] == pytest.approx(PRM.wheelbase, abs=1e-3)
    assert ys[-1] - ys[0] == pytest.approx(PRM.track, abs=1e-3)
    for q in centres:  # wheel centres one radius above the road
        assert base[2] + q[2] == pytest.approx(PRM.wheel_radius, abs=0.01)


# -- a known Bullet artefact in the car model ----------------------------------------------------
def test_rolling_resistance_does_not_depend_on_heading(roundabout):
    """Coasting from 12 m/s: the deceleration at 45° equals that along the x axis within 5 %."""

    def coast(psi: float) -> float:
        with World(roundabout) as w:
            car = w.add_car("car")
            car.spawn(40.0, 40.0, 0.0, psi, 0.0, 12.0)
            v0 = car.state().speed
            for _ in range(60):
                car.command(0.0, 0.0, FREE_SPIN, 0.0, False)
                w.step([])
            return (v0 - car.state().speed) / w.time

    along_x, diagonal = coast(0.0), coast(math.pi / 4)
    expected = G * PRM.rolling_resistance
    assert along_x == pytest.approx(expected, rel=0.1)
    assert diagonal == pytest.approx(along_x, rel=0.05), (diagonal, along_x)
