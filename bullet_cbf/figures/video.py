"""Animated top-down GIFs of a trial (TinyRenderer, headless).

A video is made by *re-running* the trial — same scenario text, seed, controllers
and duration, hence the same motion (same scenario + seed ⇒ same bytes) — with a
:class:`~bullet_cbf.sim.Simulation` hook that grabs a TinyRenderer frame every
``every`` control ticks.  For a run folder the scenario is its ``scenario.toml`` copy
(or the file ``summary.json`` names, or the shipped scenario of that name), checked
against ``scenario_sha256``; a batch folder keeps its own ``scenario.toml`` and
``manifest.json``.  Re-running runs the controllers the scenario names: unlike the
figures of :mod:`bullet_cbf.figures.plots`, a video executes the folder's scenario.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from bullet_cbf.figures.reading import read_json

FRAME_SIZE = 480
"""Frame width and height [px]: 3 px/m on the roundabout, 7 px/m on the ramp."""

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
    Every car is outlined to scale in its colour — the ego blue, ``target`` (default the
    scenario's learning target, else ``s5`` when present) yellow, the others red — with a
    legend, a scale bar and the time in every frame.
    """
    from bullet_cbf.sim import Simulation
    from bullet_cbf.world import render

    frames: list[Image.Image] = []
    with Simulation(scenario, seed=seed, controllers=controllers, duration=duration) as sim:
        ego = sim.ids[0]
        if target is None and sim.online is not None:
            target = sim.online.target
        target = target or ("s5" if "s5" in sim.agents else None)
        render.colour_cars(sim.world, ego, target)
        colours = {vid: render.rgb(render.car_rgba(vid, ego, target)) for vid in sim.ids}
        legend = render.legend_entries(ego, target, others=len(sim.ids) > 1 + (target is not None))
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
            render.draw_cars(img, s.world, centre, half, colours)
            note = None
            if s.log.collisions:  # from the first contact on, so no frame skip hides it
                first = s.log.collisions[0]
                note = f"collision {first['a']}-{first['b']} t={first['t']:.2f} s"
            render.annotate(img, half, legend, tick.t, note)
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
    """(scenario, seed, controllers, duration, label) of a ``bullet-cbf run`` folder.

    The scenario is the first of :func:`~bullet_cbf.figures.folders.run_scenario_files`
    (its ``scenario.toml`` copy first) whose text matches ``scenario_sha256``.
    """
    from bullet_cbf import scenario
    from bullet_cbf.figures.folders import run_scenario_files
    from bullet_cbf.figures.plots import PlotError

    summary = read_json(folder / "summary.json")
    want = summary.get("scenario_sha256")
    candidates = run_scenario_files(folder, summary)
    for cand, base in candidates:
        try:
            sc = scenario.load(cand, base)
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
    from bullet_cbf.batch import BatchError, folder_trial
    from bullet_cbf.figures.plots import PlotError

    try:
        got = folder_trial(folder, trial)
    except BatchError as exc:
        raise PlotError(str(exc)) from None
    return got.scenario, got.seed, got.controllers, got.duration, f"trial{trial}"


def video_of_folder(
    folder: Path,
    out: Path | None = None,
    trial: int = 0,
    announce: Callable[[str], None] | None = None,
) -> Path:
    """Re-run the trial of a run folder (or trial ``trial`` of a batch folder) as a GIF.

    Re-running runs the controllers the folder's scenario names (its code): ``announce``
    is called with a line saying so before anything is loaded.
    """
    from bullet_cbf.batch import MANIFEST
    from bullet_cbf.figures.plots import PlotError

    folder = Path(folder)
    out = Path(out) if out is not None else folder / "figures"
    if (folder / "summary.json").exists():
        what = "the run"
        given = read_json(folder / "summary.json").get("controllers")
    elif (folder / MANIFEST).exists():
        what = f"trial {trial}"
        given = None
    else:
        raise PlotError(f"{folder}: --video needs a run folder (summary.json) or a batch folder")
    if announce is not None:
        names = (
            " (" + ", ".join(f"{v}={c}" for v, c in given.items()) + ")"
            if isinstance(given, dict)
            else ""
        )
        announce(
            f"--video: re-running {what} of {folder}: this loads and runs the controllers "
            f"its scenario names{names}"
        )
    if what == "the run":
        sc, seed, controllers, duration, label = _run_source(folder)
    else:
        sc, seed, controllers, duration, label = _batch_source(folder, trial)
    return record(sc, seed, out / f"{label}.gif", controllers or None, duration)
