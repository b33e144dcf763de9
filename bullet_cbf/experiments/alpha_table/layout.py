"""The alpha-table layout (paper Table I): what changes in the shipped roundabout
(:class:`TableLayout`), the base scenario (:func:`table_scenario`) and each trial's
random draws and scenario (:func:`draw`, :func:`trial_scenario`).  The pace car it
adds is :class:`bullet_cbf.experiments.alpha_table.trial.PaceCar` (named by that path
in the scenario text, which batch folders store); the folders ``reproduce alpha-table``
writes (:func:`form_folders`)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bullet_cbf import seeds


@dataclass(frozen=True)
class TableLayout:
    """What the alpha-table trials change in the shipped roundabout (see the module doc)."""

    base: str = "roundabout"
    """Scenario the trials start from (a shipped name or a path)."""
    target: str = "s5"
    """Vehicle whose α the ego learns."""
    alpha_range: tuple[tuple[float, float], ...] = ((0.5, 2.0), (0.0, 0.1))
    """Per component [lo, hi] of the target's α, drawn uniformly per trial [1/s]."""
    target_nominal: float | None = 8.0
    """Target's cruise speed [m/s]: below the ring's limit (≈ 11 m/s), so that the pace
    car pulls away in its fast phases and the target closes in again in the slow ones."""
    pace: str | None = "pace"
    """Id of the added pace car (None: no pace car)."""
    pace_gap: float = 20.0
    """Its start, ahead of the target on the ring [m of arc]."""
    pace_slow: tuple[float, float] = (2.0, 4.0)
    """Speed of a slow phase [m/s], drawn per phase."""
    pace_slow_time: tuple[float, float] = (3.0, 5.0)
    """Duration of a slow phase [s]."""
    pace_fast: float = 11.0
    """Speed of a fast phase [m/s] (capped by the curvature limit)."""
    pace_fast_time: tuple[float, float] = (2.0, 3.0)
    """Duration of a fast phase [s]."""
    pace_first: tuple[float, float] = (0.5, 1.5)
    """Time of the first slow phase [s]."""
    pace_ramp: float = 2.5
    """Rate limit of the pace car's command [m/s²] (s5 can follow it: 3 m/s² drive)."""

    def describe(self) -> str:
        return "alpha-table layout: " + json.dumps(asdict(self), sort_keys=True)


LAYOUT = TableLayout()

METHOD_KEYS = {
    "Ours w/CMS": "ours_cms",
    "NBF w/CMS": "nbf_cms",
    "Parametric-CBF": "parametric_cbf",
    "NBF w/o CMS": "nbf_no_cms",
}
"""Table I's method names (:data:`bullet_cbf.learning.METHODS`) → row keys."""
REFERENCE_KEYS = {
    "online": "Ours online (the ego's ᾱ at the end of the run)",
    "oracle": "Algorithm 2 on the ground-truth active mask (reference)",
}


def table_scenario(layout: TableLayout = LAYOUT) -> Any:
    """The base scenario with the layout's changes (validated); per-trial draws come later.

    Its text (JSON) holds the layout in ``description``, so a batch folder made with
    another layout is refused, never mixed.
    """
    from bullet_cbf import scenario

    base = scenario.load(layout.base)
    data = base.spec.model_dump(mode="json")
    ids = [v["id"] for v in data["vehicles"]]
    if layout.target not in ids:
        raise scenario.ScenarioError(f"{base.source}: no vehicle '{layout.target}' to learn")
    target = data["vehicles"][ids.index(layout.target)]
    if target["route"] != "ring" or target["start"].get("s") is None:
        raise scenario.ScenarioError(
            f"{base.source}: the alpha table needs '{layout.target}' on route 'ring' "
            f"with a start 's' (it has route '{target['route']}')"
        )
    if layout.target_nominal is not None:
        target["nominal_speed"] = layout.target_nominal
    if layout.pace is not None:
        data["vehicles"].append(
            {
                "id": layout.pace,
                "route": "ring",
                "start": {"s": target["start"]["s"] + layout.pace_gap},
                "speed": target.get("speed", 0.0),
                "controller": "bullet_cbf.experiments.alpha_table.trial:PaceCar",
                "params": {"ramp": layout.pace_ramp},
            }
        )
    data["learning"]["target"] = layout.target
    data["description"] = f"{data.get('description', '')} | {layout.describe()}"
    return scenario.from_dict(data, f"{base.source} (alpha-table)")


def draw(seed: int, layout: TableLayout = LAYOUT, horizon: float = 3600.0) -> dict[str, Any]:
    """The trial's random choices from its seed: the target's α [1/s] and the pace
    car's schedule (``times`` [s], ``speeds`` [m/s]) up to ``horizon`` [s]."""
    rng = seeds.rng(seed, "alpha_table")
    alpha = [float(rng.uniform(lo, hi)) for lo, hi in layout.alpha_range]
    times, speeds = [0.0], [layout.pace_fast]
    t = float(rng.uniform(*layout.pace_first))
    while t < horizon:
        times.append(t)
        speeds.append(float(rng.uniform(*layout.pace_slow)))
        t += float(rng.uniform(*layout.pace_slow_time))
        times.append(t)
        speeds.append(layout.pace_fast)
        t += float(rng.uniform(*layout.pace_fast_time))
    return {"alpha": alpha, "times": times, "speeds": speeds}


def trial_scenario(base: Any, seed: int, layout: TableLayout = LAYOUT) -> tuple[Any, NDArray]:
    """The scenario of one trial (the target's α and the pace schedule set) and its α."""
    from bullet_cbf.scenario import Scenario

    d = draw(seed, layout, horizon=base.spec.duration + 60.0)
    vehicles = []
    for v in base.spec.vehicles:
        if v.id == layout.target:
            v = v.model_copy(update={"alpha": tuple(d["alpha"])})
        elif v.id == layout.pace:
            params = dict(v.params, times=d["times"], speeds=d["speeds"])
            v = v.model_copy(update={"params": params})
        vehicles.append(v)
    spec = base.spec.model_copy(update={"vehicles": vehicles})
    return Scenario(spec, base.source, base.text), np.asarray(d["alpha"])


def form_folders(folder: Path) -> list[Path]:
    """The one-barrier-form folders (``alpha_table.json`` and ``trials/results.jsonl``) of
    an alpha-table folder: ``[folder]`` when it is one, else its subfolders when all that
    hold trials are ones (``reproduce alpha-table``'s OUT), else none."""
    from bullet_cbf.batch.store import RESULTS

    folder = Path(folder)
    if (folder / "alpha_table.json").exists() and (folder / "trials" / RESULTS).exists():
        return [folder]
    found = sorted(p.parent.parent for p in folder.glob(f"*/trials/{RESULTS}"))
    return found if found and all((f / "alpha_table.json").exists() for f in found) else []
