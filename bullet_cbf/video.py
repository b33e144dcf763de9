"""Animated top-down GIFs of a trial (TinyRenderer, headless).

A video is made by *re-running* the trial — same scenario text, seed, controllers
and duration, hence the same motion (same scenario + seed ⇒ same bytes) — with a
:class:`~bullet_cbf.sim.Simulation` hook that grabs a TinyRenderer frame every
``every`` control ticks.  For a run folder the scenario is found from
``summary.json`` (a ``scenario.toml`` copy beside it, ``scenario_path``, or the
shipped scenario of that name, checked against ``scenario_sha256``); a batch folder
keeps its own ``scenario.toml`` and ``manifest.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

FRAME_SIZE = 320
"""Frame width and height [px]."""

EVERY = 2
"""Control ticks between frames (20 Hz control ⇒ 10 frames per simulated second)."""


def record(
    scenario: Any,
    seed: int,
    path: Path,
    controllers: dict[str, str] | None = None,
    duration: float | None = None,
    every: int = EVERY,
    size: int = FRAME_SIZE,
    target: str | None = None,
) -> Path:
    """Run the trial and save an animated GIF of it at ``path`` (played in real time).

    The roundabout is framed whole; on the ramp the camera follows the cars' centroid.
    The ego is blue, ``target`` (default ``s5`` when present) yellow, the others red.
    """
    from bullet_cbf import render
    from bullet_cbf.sim import Simulation

    frames: list[Image.Image] = []
    with Simulation(scenario, seed=seed, controllers=controllers, duration=duration) as sim:
        ego = sim.ids[0]
        target = target or ("s5" if "s5" in sim.agents else None)
        render.colour_cars(sim.world, ego, target)
        ring = sim.world.track.kind == "roundabout"

        def grab(s: Simulation, tick: Any) -> None:
            if s.ticks % every:
                return
            if ring:
                centre, half = (0.0, 0.0), 80.0  # the ring and the arms' start points
            else:
                xs = [a.state.x for a in s.agents.values()]
                ys = [a.state.y for a in s.agents.values()]
                centre, half = (float(np.mean(xs)), float(np.mean(ys))), 35.0
            img = Image.fromarray(render.top_down(s.world, centre, half, size))
            draw = ImageDraw.Draw(img)
            draw.rectangle([0, 0, 92, 14], fill=(255, 255, 255))
            draw.text((3, 2), f"t = {tick.t:5.2f} s", fill=(0, 0, 0))
            if s.collisions:  # from the first contact on, so no frame skip hides it
                first = s.collisions[0]
                label = f"collision {first['a']}-{first['b']} t={first['t']:.2f} s"
                draw.rectangle([0, size - 14, 6 * len(label) + 6, size], fill=(255, 255, 255))
                draw.text((3, size - 12), label, fill=(220, 0, 0))
            frames.append(img)

        sim.hooks.append(grab)
        sim.run()
        dt = sim.dt
    if not frames:
        raise ValueError("the trial was too short for a single frame")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.gif")
    pal = [f.convert("P", palette=Image.Palette.ADAPTIVE, colors=64) for f in frames]
    pal[0].save(
        tmp, save_all=True, append_images=pal[1:], duration=round(1000 * every * dt), loop=0
    )
    tmp.replace(path)
    return path


def _run_source(folder: Path) -> tuple[Any, int, dict[str, str], float | None, str]:
    """(scenario, seed, controllers, duration, label) of a ``bullet-cbf run`` folder."""
    from bullet_cbf import scenario
    from bullet_cbf.plots import PlotError

    summary = json.loads((folder / "summary.json").read_text())
    want = summary.get("scenario_sha256")
    candidates = [folder / "scenario.toml"]
    if summary.get("scenario_path"):
        candidates.append(Path(summary["scenario_path"]))
    candidates.append(summary.get("scenario", ""))
    for cand in candidates:
        try:
            sc = scenario.load(cand)
        except scenario.ScenarioError:
            continue
        given = summary.get("controllers") or {}
        overrides = {
            v: c
            for v, c in given.items()
            if v in sc.vehicle_ids and c != sc.resolve(sc.vehicle(v), "controller")
        }
        check = sc.with_controllers(overrides) if overrides else sc
        if check.sha256 == want:
            return sc, int(summary["seed"]), overrides, summary.get("duration"), folder.name
    raise PlotError(
        f"{folder}/summary.json: cannot find the scenario file of this run (scenario "
        f"'{summary.get('scenario')}', sha256 {str(want)[:12]}): put a copy of it in the "
        f"folder as scenario.toml"
    )


def _batch_source(folder: Path, trial: int) -> tuple[Any, int, dict[str, str], float | None, str]:
    from bullet_cbf import scenario
    from bullet_cbf.batch import MANIFEST, SCENARIO_COPY, trial_seed
    from bullet_cbf.plots import PlotError

    manifest = json.loads((folder / MANIFEST).read_text())
    ident = manifest["identity"]
    if not 0 <= trial < manifest["trials"]:
        raise PlotError(f"--trial: {folder} has trials 0..{manifest['trials'] - 1}")
    sc = scenario.loads((folder / SCENARIO_COPY).read_text(), manifest["scenario_source"])
    seed = trial_seed(ident["seed"], trial)
    return sc, seed, ident["controllers"], ident["duration"], f"trial{trial}"


def video_of_folder(folder: Path, out: Path | None = None, trial: int = 0) -> Path:
    """Re-run the trial of a run folder (or trial ``trial`` of a batch folder) as a GIF."""
    from bullet_cbf.batch import MANIFEST
    from bullet_cbf.plots import PlotError

    folder = Path(folder)
    out = Path(out) if out is not None else folder / "figures"
    if (folder / "summary.json").exists():
        sc, seed, controllers, duration, label = _run_source(folder)
    elif (folder / MANIFEST).exists():
        sc, seed, controllers, duration, label = _batch_source(folder, trial)
    else:
        raise PlotError(f"{folder}: --video needs a run folder (summary.json) or a batch folder")
    return record(sc, seed, out / f"{label}.gif", controllers or None, duration)
