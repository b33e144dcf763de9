"""Pictures of a world: top-down TinyRenderer snapshots (headless, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
from PIL import Image

from bullet_cbf.world import World

EGO_RGBA = (0.1, 0.35, 0.95, 1.0)
OTHER_RGBA = (0.9, 0.25, 0.15, 1.0)
TARGET_RGBA = (0.95, 0.75, 0.1, 1.0)


def colour_cars(world: World, ego: str, target: str | None = None) -> None:
    for name, car in world.cars.items():
        rgba = EGO_RGBA if name == ego else TARGET_RGBA if name == target else OTHER_RGBA
        p.changeVisualShape(car.body, -1, rgbaColor=list(rgba), physicsClientId=world.client)


def top_down(
    world: World,
    centre: tuple[float, float],
    half_width: float,
    size: int = 800,
) -> np.ndarray:
    """An RGB image (size × size × 3, uint8) looking straight down at ``centre``."""
    cx, cy = centre
    # a narrow field of view from high up is close to an orthographic map view
    fov = 20.0
    height = half_width / np.tan(np.radians(fov / 2))
    view = p.computeViewMatrix([cx, cy, height], [cx, cy, 0.0], [0, 1, 0])
    proj = p.computeProjectionMatrixFOV(fov, 1.0, height * 0.5, height * 1.5)
    _, _, rgba, _, _ = p.getCameraImage(
        size,
        size,
        view,
        proj,
        renderer=p.ER_TINY_RENDERER,
        lightDirection=[0.3, 0.2, 1.0],
        shadow=0,
        physicsClientId=world.client,
    )
    img = np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3]
    return img


def snapshot_image(world: World, ego: str, target: str | None = None) -> np.ndarray:
    """A top-down RGB image framing the roundabout, or every car on the highway."""
    states = [c.state() for c in world.cars.values()]
    xs = [s.x for s in states]
    ys = [s.y for s in states]
    if world.track.kind == "roundabout":
        cx, cy, half = 0.0, 0.0, 75.0
    else:
        cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
        half = max(60.0, (max(xs) - min(xs)) / 2 + 25, (max(ys) - min(ys)) / 2 + 25)
    colour_cars(world, ego, target)
    return top_down(world, (cx, cy), half)


def snapshot(world: World, path: Path, ego: str, target: str | None = None) -> None:
    """Save :func:`snapshot_image` as a PNG."""
    Image.fromarray(snapshot_image(world, ego, target)).save(path)
