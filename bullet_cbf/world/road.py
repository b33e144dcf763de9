"""The road of a track as static pybullet bodies: the seamless ground plane, the pitched
boxes of its slopes and decks, the visual-only lane slabs and the roundabout's island
(why the road is shaped this way: :mod:`bullet_cbf.world.track`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from bullet_cbf import import_pybullet

if TYPE_CHECKING:
    from bullet_cbf.world.track import Slope, Strip, Track

p = import_pybullet()

CURB_HEIGHT = 0.25
"""Height of the island's curb above the road [m]."""
SLAB_MAX_TURN = math.radians(3.0)
"""Largest heading change inside one visual lane slab [rad]."""
SLAB_MAX_LENGTH = 25.0
"""Longest visual lane slab on curves [m]."""
COMPOUND_LIMIT = 16
"""pybullet keeps at most 16 children of a shape array (more are dropped silently)."""
ROAD_FRICTION = 1.0
"""Friction coefficient of the road surface (pybullet multiplies it with the tyre's)."""

ROAD_RGBA = (0.33, 0.33, 0.35, 1.0)
GRASS_RGBA = (0.42, 0.62, 0.35, 1.0)
ISLAND_RGBA = (0.25, 0.5, 0.25, 1.0)


@dataclass
class TrackBodies:
    """pybullet body ids of one built track."""

    ground: int
    road: list[int] = field(default_factory=list)
    """Collision bodies of raised road (slopes, decks)."""
    island: int | None = None
    lanes: list[int] = field(default_factory=list)
    """Visual-only lane slabs."""


def build(track: Track, client: int) -> TrackBodies:
    """Create the static bodies of ``track`` in ``client`` and return their ids."""
    ground_col = p.createCollisionShape(p.GEOM_PLANE, planeNormal=[0, 0, 1], physicsClientId=client)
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
    boxes = [b for strip in track.strips for b in _slabs(strip)]
    bodies.lanes = [
        _visual_compound(client, boxes[i : i + COMPOUND_LIMIT], ROAD_RGBA)
        for i in range(0, len(boxes), COMPOUND_LIMIT)
    ]
    bodies.road = [_slope_body(client, sl) for sl in track.slopes]
    if track.island_radius is not None:
        height = 2 * CURB_HEIGHT
        col = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=track.island_radius, height=height, physicsClientId=client
        )
        vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=track.island_radius,
            length=height,
            rgbaColor=ISLAND_RGBA,
            physicsClientId=client,
        )
        bodies.island = p.createMultiBody(
            0, col, vis, basePosition=[*track.centre, 0.0], physicsClientId=client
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
