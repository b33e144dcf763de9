"""The physical world of one trial: its own pybullet client, the track bodies, the cars.

Physics runs at a fixed step ``1/physics_rate`` under the control step
``1/control_rate`` (an integer number of substeps).  Default 60 Hz physics under
20 Hz control (3 substeps).  Measured on the roundabout and the ramp: braking from
20 m/s stops in 0.992× (60 Hz) / 0.996× (120 Hz) of v²/(2μg), a ring lap stays
within 0.11 m (60 Hz) / 0.07 m (120 Hz) of the centreline, and the grade and
diagonal-drive behaviour is the same; per-step cost barely depends on the rate, so
the rate is the lever on speed (eight cars: ≈ 32× real time of bare physics at
60 Hz, 16× at 120 Hz).  At 25 m/s a step moves a car 0.42 m: less than the chassis'
half width, so car–car contacts cannot tunnel.  Use ``[physics] rate = 120`` (or
240) where contact detail matters more than speed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import itertools
import os
import sys
import weakref
from dataclasses import dataclass

from bullet_cbf import import_pybullet
from bullet_cbf.world.road import TrackBodies
from bullet_cbf.world.track import Track
from bullet_cbf.world.vehicle import Car, CarParams

p = import_pybullet()

NEAR_DISTANCE = 7.0
"""Centre distance under which two cars are checked for contact each substep [m]."""


class NoDisplayError(RuntimeError):
    """The pybullet GUI was asked for where there is no display to open it on."""


def require_display(hint: str) -> None:
    """Raise :class:`NoDisplayError` (ending with ``hint``) unless an X display can be
    opened: pybullet's GUI calls exit() when it cannot reach an X server."""
    if not sys.platform.startswith("linux"):
        return
    name = os.environ.get("DISPLAY")
    if not name:
        raise NoDisplayError(f"the pybullet GUI needs a display (DISPLAY is not set); {hint}")
    lib = ctypes.util.find_library("X11")
    if lib is None:
        return  # cannot check without Xlib; pybullet will try
    x11 = ctypes.CDLL(lib)
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    display = x11.XOpenDisplay(None)
    if not display:
        raise NoDisplayError(f"the pybullet GUI cannot open the display {name!r}; {hint}")
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    x11.XCloseDisplay(display)


def _disconnect(client: int) -> None:
    """Release pybullet client ``client`` (a world's finaliser: once, whatever the path)."""
    try:
        p.disconnect(physicsClientId=client)
    except p.error:
        pass


@dataclass(frozen=True)
class Contact:
    """A recorded collision: time [s], the two bodies' names, normal impulse [N·s]."""

    t: float
    a: str
    b: str
    impulse: float


class World:
    """One pybullet client with a track and cars; never uses the default client."""

    def __init__(
        self,
        track: Track,
        physics_rate: float = 60.0,
        control_rate: float = 20.0,
        solver_iterations: int = 20,
        gui: bool = False,
    ) -> None:
        self.track = track
        self.physics_dt = 1.0 / physics_rate
        self.substeps = round(physics_rate / control_rate)
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        c = self.client
        # the client is released when the world is closed, collected, or fails to build
        self._release = weakref.finalize(self, _disconnect, c)
        try:
            self._build(track, solver_iterations)
        except BaseException:
            self.close()
            raise

    def _build(self, track: Track, solver_iterations: int) -> None:
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt,
            numSubSteps=0,
            numSolverIterations=solver_iterations,
            enableConeFriction=0,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        self.bodies: TrackBodies = track.build(c)
        self.cars: dict[str, Car] = {}
        self._names: dict[int, str] = {self.bodies.ground: "ground"}
        self._names.update({b: "road" for b in self.bodies.road})
        if self.bodies.island is not None:
            self._names[self.bodies.island] = "island"
        self.time = 0.0

    def add_car(self, name: str, params: CarParams | None = None) -> Car:
        car = Car(self.client, params)
        self.cars[name] = car
        return car

    def register(self, name: str) -> None:
        self._names[self.cars[name].body] = name

    def step(
        self,
        near_pairs: list[tuple[str, str]],
        positions: dict[str, tuple[float, float]] | None = None,
    ) -> list[Contact]:
        """Advance one control step (``substeps`` physics steps); return new contacts.

        ``near_pairs`` are the car pairs close enough to touch; they (and every car near
        the island) are checked after each substep, so brief impacts are not missed.
        ``positions`` (x, y of every car, if the caller has read them already) decide
        which cars are near the island.  The impulse of a contact event is the sum over
        its substeps.
        """
        c = self.client
        # (event key, body a, body b, extra getContactPoints arguments)
        probes = [((a, b), self.cars[a].body, self.cars[b].body, ()) for a, b in near_pairs]
        island = self.bodies.island
        if island is not None:
            probes += [
                ((name, "island"), self.cars[name].body, island, (-1, -1))  # chassis only
                for name in self._near_island(positions)
            ]
        impulses: dict[tuple[str, str], float] = {}
        first: dict[tuple[str, str], float] = {}
        dt = self.physics_dt  # pybullet reports normal *forces* [N]; impulse = Σ F·dt
        for k in range(self.substeps):
            p.stepSimulation(physicsClientId=c)
            t = self.time + (k + 1) * self.physics_dt
            for key, body_a, body_b, links in probes:
                pts = p.getContactPoints(body_a, body_b, *links, physicsClientId=c)
                if pts:
                    impulses[key] = impulses.get(key, 0.0) + sum(pt[9] for pt in pts) * dt
                    first.setdefault(key, t)
        self.time += self.substeps * self.physics_dt
        return [Contact(first[k], k[0], k[1], impulses[k]) for k in sorted(impulses)]

    def _near_island(self, positions: dict[str, tuple[float, float]] | None) -> list[str]:
        """Cars whose centre is within reach of the island's curb (checked each substep)."""
        if positions is None:
            positions = {
                name: p.getBasePositionAndOrientation(car.body, physicsClientId=self.client)[0][:2]
                for name, car in self.cars.items()
            }
        r = (self.track.island_radius or 0.0) + NEAR_DISTANCE
        cx, cy = self.track.centre
        return [n for n, (x, y) in positions.items() if (x - cx) ** 2 + (y - cy) ** 2 < r * r]

    def pairs(self) -> list[tuple[str, str]]:
        return list(itertools.combinations(sorted(self.cars), 2))

    def close(self) -> None:
        if self.client >= 0:
            self._release()
            self.client = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
