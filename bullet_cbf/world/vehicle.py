"""A full-size car body in pybullet: spawn, state read-out, and joint-motor actuation.

After :meth:`Car.spawn` the car moves only through its joint motors (steering
hinges in position control, wheels in velocity control with a per-tick torque
limit) and its contacts.  Nothing here sets a pose or a velocity during a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bullet_cbf import import_pybullet
from bullet_cbf.paths import ASSETS_DIR

p = import_pybullet()

CAR_URDF = ASSETS_DIR / "car.urdf"


@dataclass(frozen=True)
class CarParams:
    """Physical constants of the car (must match ``assets/car.urdf``)."""

    mass: float = 1590.0
    """Total mass: chassis 1500 + four 20 kg wheels + two 5 kg hinges [kg]."""
    wheel_radius: float = 0.32
    """[m]"""
    wheel_inertia: float = 1.024
    """Spin inertia of one wheel about its axle [kg·m²] (``assets/car.urdf``)."""
    wheelbase: float = 2.7
    """[m]"""
    track: float = 1.55
    """[m]"""
    chassis_height: float = 0.55
    """Chassis centre above the road surface [m]."""
    length: float = 4.5
    """[m]"""
    width: float = 1.8
    """[m]"""
    tyre_friction: float = 0.95
    """Tyre–road friction coefficient μ [-] (the road's own coefficient is 1)."""
    rolling_resistance: float = 0.0125
    """Rolling-resistance coefficient C_rr [-] (force = C_rr · m · g).

    Applied to a coasting car as a constant retarding torque C_rr·m·g·r/4 on each
    wheel (a velocity motor towards 0 with that force limit), not through Bullet's
    rollingFriction, which acts about the world x and y axes separately (it slowed a
    car 1.41× more at 45° than at 0°).  While the rear wheels are driven the rolling
    loss is left to the speed servo and not applied as a separate drag: a front-axle
    drag against the rear drive made the 30-iteration friction solver yaw the car on
    diagonals (0.47 m drift over 150 m at 30°; it takes ≥ 100 iterations, half the
    physics speed, to vanish), while symmetric or rear-only torques drift < 1 cm."""
    drive_torque: float = 1500.0
    """Peak drive torque per rear wheel [N·m]."""
    brake_torque: float = 2500.0
    """Peak brake torque per wheel [N·m] (enough to lock the wheels at μ ≈ 1; the low level
    never asks for it: its brakes are torque limited, :mod:`bullet_cbf.world.lowlevel`)."""
    steer_force: float = 5000.0
    """Steering hinge motor force [N·m]."""
    steer_max: float = 0.6
    """Steering angle limit [rad]."""

    @property
    def rolling_mass(self) -> float:
        """Mass that a force at the tyres accelerates along the road [kg]: the car and
        its four wheels' spin, m + 4 I/r²."""
        return self.mass + 4.0 * self.wheel_inertia / self.wheel_radius**2


WHEELS = ("front_left", "front_right", "rear_left", "rear_right")


@dataclass
class CarState:
    """True state of a car read from pybullet (for metrics, logs and the low level)."""

    x: float
    y: float
    z: float
    yaw: float
    pitch: float
    roll: float
    vx: float
    vy: float
    vz: float
    speed: float
    """Signed speed along the heading [m/s]."""
    yaw_rate: float


class Car:
    """One car body in one pybullet client."""

    def __init__(self, client: int, params: CarParams | None = None) -> None:
        self.client = client
        self.params = params or CarParams()
        self.body = -1
        prm = self.params
        self.rolling_torque = prm.rolling_resistance * prm.mass * 9.81 * prm.wheel_radius / 4
        """Rolling-resistance torque on each wheel of a coasting car [N·m]."""
        self.steer_joints: list[int] = []
        self.wheel_joints: list[int] = []

    def spawn(
        self, x: float, y: float, z_road: float, yaw: float, grade: float, speed: float
    ) -> None:
        """Place the car on the road at (x, y) with heading ``yaw`` moving at ``speed``.

        This is the only place a pose and a velocity are set (spawn time).
        """
        c, prm = self.client, self.params
        pitch = -math.atan(grade)
        orn = p.getQuaternionFromEuler([0.0, pitch, yaw])
        self.body = p.loadURDF(
            str(CAR_URDF),
            [x, y, z_road + prm.chassis_height + 0.003],
            orn,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=c,
        )
        names = {}
        for j in range(p.getNumJoints(self.body, physicsClientId=c)):
            info = p.getJointInfo(self.body, j, physicsClientId=c)
            names[info[1].decode()] = j
        self.steer_joints = [names["front_left_steer"], names["front_right_steer"]]
        self.wheel_joints = [names[f"{w}_axle"] for w in WHEELS]
        for j in self.wheel_joints:
            p.changeDynamics(
                self.body,
                j,
                lateralFriction=prm.tyre_friction,
                rollingFriction=0.0,
                spinningFriction=0.0,
                physicsClientId=c,
            )
        p.changeDynamics(self.body, -1, lateralFriction=0.6, physicsClientId=c)
        # pybullet damps every link's velocity by default (0.04): on wheels spinning at
        # 60 rad/s that is a phantom brake of several m/s² — the car must lose speed
        # only to its tyres, rolling resistance and gravity.
        for link in range(-1, p.getNumJoints(self.body, physicsClientId=c)):
            p.changeDynamics(
                self.body, link, linearDamping=0.0, angularDamping=0.0, physicsClientId=c
            )
        # initial motion (spawn only)
        cp = math.cos(pitch)
        v = [speed * math.cos(yaw) * cp, speed * math.sin(yaw) * cp, speed * math.sin(-pitch)]
        p.resetBaseVelocity(self.body, v, [0, 0, 0], physicsClientId=c)
        omega = speed / prm.wheel_radius
        for j in self.wheel_joints:
            p.resetJointState(self.body, j, 0.0, omega, physicsClientId=c)
        # free-rolling wheels, centred steering until the first command
        p.setJointMotorControlArray(
            self.body,
            self.wheel_joints,
            p.VELOCITY_CONTROL,
            targetVelocities=[omega] * 4,
            forces=[0.0] * 4,
            physicsClientId=c,
        )
        self.command(0.0, 0.0, omega, 0.0, brake=False)

    def state(self) -> CarState:
        c = self.client
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(self.body, physicsClientId=c)
        roll, pitch, yaw = p.getEulerFromQuaternion(orn)
        cy, sy = math.cos(yaw), math.sin(yaw)
        speed = lin[0] * cy + lin[1] * sy
        return CarState(
            pos[0], pos[1], pos[2], yaw, pitch, roll, lin[0], lin[1], lin[2], speed, ang[2]
        )

    def _brake_split(self, torque: float) -> list[float]:
        """Per-wheel brake torques [N·m] for a mean of ``torque``, front-biased like a car's.

        Under deceleration a the load moves forward, N_f/N = ½ + a·h/(g·L); equal torques
        lock the unloaded rear axle first (at ≈ 6.8 m/s² here, capping the car at
        7.1 m/s²), so the split follows the front share.  At the full brake torque
        every wheel gets it (locked wheels; no brake of the low level asks for that).
        """
        prm = self.params
        if torque >= prm.brake_torque:
            return [prm.brake_torque] * 4
        decel = 4.0 * torque / (prm.mass * prm.wheel_radius)
        front = min(0.5 + decel * prm.chassis_height / (9.81 * prm.wheelbase), 0.75)
        tf = min(2.0 * torque * front, prm.brake_torque)
        tr = min(2.0 * torque * (1.0 - front), prm.brake_torque)
        return [tf, tf, tr, tr]

    def command(
        self, steer_left: float, steer_right: float, omega: float, torque: float, brake: bool
    ) -> None:
        """Set the joint motors until the next command.

        ``omega`` is the wheel speed target [rad/s] and ``torque`` the per-wheel torque
        limit [N·m]: when driving, the rear wheels chase ``omega`` with at most
        ``torque`` and the front wheels roll free; when braking, all four wheels are
        held towards ``omega`` with a mean of ``torque``, split front/rear by load
        (the emergency brake: ``omega`` an anti-lock floor below the speed, and the
        torque of ``decel_max``).
        """
        c = self.client
        p.setJointMotorControlArray(
            self.body,
            self.steer_joints,
            p.POSITION_CONTROL,
            targetPositions=[steer_left, steer_right],
            forces=[self.params.steer_force] * 2,
            physicsClientId=c,
        )
        if brake:  # all four wheels brake towards omega
            targets, forces = [omega] * 4, self._brake_split(torque)
        elif torque > 0.0:  # rear drive, front wheels roll free
            targets, forces = [0.0, 0.0, omega, omega], [0.0, 0.0, torque, torque]
        else:  # coasting: rolling resistance on all four wheels (a motor towards 0)
            targets, forces = [0.0] * 4, [self.rolling_torque] * 4
        p.setJointMotorControlArray(
            self.body,
            self.wheel_joints,
            p.VELOCITY_CONTROL,
            targetVelocities=targets,
            forces=forces,
            physicsClientId=c,
        )
