"""Pictures of a world: top-down TinyRenderer snapshots (headless, no display needed).

The camera looks straight down from high up with a narrow field of view, so a
picture of ``size`` pixels spans ``2 * half_width`` metres at road level: +x to the
right, +y up.  :func:`annotate` adds what a reader needs to read one: a legend of
the car colours, a scale bar and the time; :func:`draw_cars` outlines every car to
scale (for small frames, where the rendered bodies are only a few pixels).
"""

from __future__ import annotations

import math
from collections.abc import Collection

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from bullet_cbf import import_pybullet
from bullet_cbf.world.world import World

p = import_pybullet()

EGO_RGBA = (0.1, 0.35, 0.95, 1.0)
OTHER_RGBA = (0.9, 0.25, 0.15, 1.0)
TARGET_RGBA = (0.95, 0.75, 0.1, 1.0)

SNAPSHOT_SIZE = 800
"""Width and height of ``snapshot.png`` [px]."""


def car_rgba(name: str, ego: str, target: str | None = None) -> tuple[float, ...]:
    """A car's colour: the ego blue, the learner's target yellow, the others red."""
    return EGO_RGBA if name == ego else TARGET_RGBA if name == target else OTHER_RGBA


def colour_cars(world: World, ego: str | Collection[str], target: str | None = None) -> None:
    """Paint the cars: ``ego`` (one id, or several: every car a policy drives) blue."""
    egos = {ego} if isinstance(ego, str) else set(ego)
    for name, car in world.cars.items():
        rgba = car_rgba(name, name if name in egos else "", target)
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


def rgb(rgba: tuple[float, ...]) -> tuple[int, int, int]:
    """0–255 RGB of a 0–1 RGBA colour."""
    return tuple(round(255 * c) for c in rgba[:3])


def legend_entries(ego: str, target: str | None, others: bool) -> list[tuple[str, tuple]]:
    """(label, RGB) of the car colours in a picture."""
    out = [("ego" if ego == "ego" else f"ego ({ego})", rgb(EGO_RGBA))]
    if target is not None:
        out.append((f"learner's target ({target})", rgb(TARGET_RGBA)))
    if others:
        out.append(("other cars", rgb(OTHER_RGBA)))
    return out


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)  # scalable (Pillow >= 10.1 with FreeType)
    except (TypeError, OSError):  # pragma: no cover - old Pillow: the bitmap font
        return ImageFont.load_default()


def _scale_length(metres_per_px: float, size: int) -> float:
    """A round bar length [m] of about a sixth of the picture."""
    target = size * metres_per_px / 6
    for step in (1, 2, 5, 10, 20, 25, 50, 100, 200, 500):
        if step >= target * 0.7:
            return float(step)
    return 1000.0


def annotate(
    img: Image.Image,
    half_width: float,
    legend: list[tuple[str, tuple]],
    t: float | None = None,
    note: str | None = None,
) -> Image.Image:
    """Legend (top left), the time (top right), a scale bar (bottom left) and an optional
    red ``note`` (bottom right) drawn on ``img`` (square, spanning 2·half_width metres)."""
    size = img.size[0]
    draw = ImageDraw.Draw(img)
    fs = max(10, round(size / 45))
    font = _font(fs)
    pad = fs // 2
    box = fs + 2
    # legend
    width = max(draw.textlength(label, font=font) for label, _ in legend) + box + 3 * pad
    height = len(legend) * (fs + pad) + pad
    draw.rectangle([0, 0, width, height], fill=(255, 255, 255))
    for k, (label, rgb) in enumerate(legend):
        y = pad + k * (fs + pad)
        draw.rectangle([pad, y + 1, pad + box, y + fs - 1], fill=rgb, outline=(0, 0, 0))
        draw.text((2 * pad + box, y), label, fill=(0, 0, 0), font=font)
    # time
    if t is not None:
        text = f"t = {t:.2f} s"
        w = draw.textlength(text, font=font)
        draw.rectangle([size - w - 2 * pad, 0, size, fs + 2 * pad], fill=(255, 255, 255))
        draw.text((size - w - pad, pad), text, fill=(0, 0, 0), font=font)
    # scale bar
    m_per_px = 2 * half_width / size
    metres = _scale_length(m_per_px, size)
    bar = metres / m_per_px
    label = f"{metres:g} m"
    y0 = size - fs - 3 * pad - 6
    draw.rectangle([0, y0, bar + 2 * pad, size], fill=(255, 255, 255))
    draw.rectangle([pad, size - pad - 6, pad + bar, size - pad], fill=(0, 0, 0))
    draw.text((pad, y0 + pad // 2), label, fill=(0, 0, 0), font=font)
    if note:
        w = draw.textlength(note, font=font)
        draw.rectangle([size - w - 2 * pad, size - fs - 2 * pad, size, size], fill=(255, 255, 255))
        draw.text((size - w - pad, size - fs - pad), note, fill=(200, 0, 0), font=font)
    return img


def draw_cars(
    img: Image.Image,
    world: World,
    centre: tuple[float, float],
    half_width: float,
    colours: dict[str, tuple],
) -> None:
    """Outline every car to scale (its chassis footprint) in its colour, with a black edge."""
    size = img.size[0]
    scale = size / (2 * half_width)  # [px/m]
    draw = ImageDraw.Draw(img)
    cx, cy = centre
    for name, car in world.cars.items():
        st = car.state()
        half_l, half_w = car.params.length / 2, car.params.width / 2
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        corners = []
        for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            x = st.x + a * half_l * c - b * half_w * s
            y = st.y + a * half_l * s + b * half_w * c
            corners.append((size / 2 + (x - cx) * scale, size / 2 - (y - cy) * scale))
        draw.polygon(corners, fill=colours.get(name, rgb(OTHER_RGBA)), outline=(0, 0, 0))


def snapshot_frame(world: World) -> tuple[tuple[float, float], float]:
    """(centre, half width) [m] of a snapshot: the roundabout whole, or every car on the
    highway."""
    states = [c.state() for c in world.cars.values()]
    xs = [s.x for s in states]
    ys = [s.y for s in states]
    if world.track.kind == "roundabout":
        return (0.0, 0.0), 75.0
    half = max(60.0, (max(xs) - min(xs)) / 2 + 25, (max(ys) - min(ys)) / 2 + 25)
    return ((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2), half


def snapshot_image(
    world: World,
    ego: str,
    target: str | None = None,
    t: float | None = None,
    note: str | None = None,
) -> np.ndarray:
    """A top-down RGB image framing the roundabout, or every car on the highway, with a
    legend, a scale bar and (given ``t``) the time."""
    centre, half = snapshot_frame(world)
    colour_cars(world, ego, target)
    img = Image.fromarray(top_down(world, centre, half, SNAPSHOT_SIZE))
    entries = legend_entries(ego, target, others=len(world.cars) > 1 + (target is not None))
    annotate(img, half, entries, t, note)
    return np.asarray(img)
