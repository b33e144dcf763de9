"""A scenario whose chosen cars are driven by policies: what both environments share.

:class:`DrivenScenario` owns the configured scenario (``config=``, :mod:`.config`),
the :class:`~bullet_cbf.envs.seats.Seat` and observation encoder of every driven
car, and the one :class:`~bullet_cbf.sim.Simulation` they run in, across episodes
(``reset(seed, options)``).  :class:`~bullet_cbf.envs.driving.ScenarioEnv` drives
one car with it, :class:`~bullet_cbf.envs.multi.ParallelScenarioEnv` any subset.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from bullet_cbf import control
from bullet_cbf.envs.config import apply_config
from bullet_cbf.envs.encoding import ObservationEncoder, encoder_for
from bullet_cbf.envs.seats import (
    DEFAULT_REWARD,
    DRIVER_SPEC,
    REWARDS,
    RewardWeights,
    Seat,
    fallback_controller,
)
from bullet_cbf.scenario import MAX_VEHICLES, Scenario, ScenarioError, load, shipped_names
from bullet_cbf.sim import Simulation, Tick
from bullet_cbf.world import render

MAX_RENDER_SIZE = 4096
"""The largest ``rgb_array`` frame [px] (checked before anything is allocated)."""


def display_available() -> bool:
    """True where pybullet's GUI can open a window (``render_mode="human"``)."""
    from bullet_cbf.world.world import NoDisplayError, require_display

    try:
        require_display("")
    except NoDisplayError:
        return False
    return True


def render_modes() -> list[str]:
    """The render modes this machine can serve: ``human`` only where a display opens,
    so that gymnasium's checker, which makes the env in every declared mode, passes
    on a headless machine."""
    return ["rgb_array", "human"] if display_available() else ["rgb_array"]


def check_render_mode(render_mode: str | None) -> None:
    if render_mode not in (None, "human", "rgb_array"):
        raise ValueError(f"render_mode: {render_mode!r} is not one of None, 'human', 'rgb_array'")
    if render_mode == "human":
        from bullet_cbf.world.world import require_display

        require_display("render_mode='human' needs it: use 'rgb_array' on a headless machine")


def load_scenario(scenario: str | Path | Scenario | None) -> Scenario:
    if scenario is None:
        raise ValueError(
            "scenario: give a scenario file, a shipped name "
            f"({', '.join(shipped_names())}) or a bullet_cbf.scenario.Scenario"
        )
    return scenario if isinstance(scenario, Scenario) else load(scenario)


def _keep_seats(config: Mapping[str, Any] | None, driven: Sequence[str], source: str) -> None:
    """A config may not give a driven car a controller: the agent drives it."""
    vehicles = (config or {}).get("vehicles")
    if isinstance(vehicles, Mapping):
        for vid, changes in vehicles.items():
            if vid in driven and isinstance(changes, Mapping) and "controller" in changes:
                raise ScenarioError(
                    f"{source}: vehicles.{vid}.controller: '{vid}' is driven by the agent"
                )


WEIGHT_KWARGS = (
    "progress_weight",
    "time_weight",
    "comfort_weight",
    "deviation_weight",
    "collision_penalty",
    "off_road_penalty",
    "goal_reward",
)
"""The reward weights' keyword names, in :class:`~bullet_cbf.envs.seats.RewardWeights`' order."""


@dataclass(frozen=True)
class EnvOptions:
    """The keyword arguments both environments take (validated here, once)."""

    config: Mapping[str, Any] | None = None
    """Scenario fields merged into the scenario (:mod:`bullet_cbf.envs.config`)."""
    render_mode: str | None = None
    """None, ``"rgb_array"`` or ``"human"`` (the pybullet GUI: needs a display)."""
    action: Literal["speed", "accel"] = "speed"
    """What the action means (:mod:`bullet_cbf.envs.seats`)."""
    neighbours: int | None = None
    """Neighbour slots K of the observation (default: every other car)."""
    normalize: bool = True
    """Observation entries scaled into [−1, 1] (False: raw units)."""
    controllers: Mapping[str, str] | None = None
    """Other cars' controllers, {id: spec} (as ``--controller``)."""
    duration: float | None = None
    """Episode length [s] (default: the scenario's)."""
    merge_clip: float = 100.0
    """Distance to the merge point is clipped to ±merge_clip (and divided by it) [m]."""
    reward: str = DEFAULT_REWARD
    """The reward preset (:data:`~bullet_cbf.envs.seats.REWARDS`: ``"time"``, or
    ``"progress"``, the reward before issue 28); the weights below override its terms."""
    # the reward's keyword names; None: the preset's weight (RewardWeights, one place)
    progress_weight: float | None = None
    time_weight: float | None = None
    comfort_weight: float | None = None
    deviation_weight: float | None = None
    collision_penalty: float | None = None
    off_road_penalty: float | None = None
    goal_reward: float | None = None
    render_size: int = 400
    """Width and height of an ``rgb_array`` frame [px]."""
    render_half_width: float = 40.0
    """Half the width of an ``rgb_array`` frame at road level [m]."""

    def __post_init__(self) -> None:
        check_render_mode(self.render_mode)
        if not self.render_half_width > 0 or not 16 <= self.render_size <= MAX_RENDER_SIZE:
            raise ValueError(
                f"render_half_width > 0 and 16 <= render_size <= {MAX_RENDER_SIZE} required"
            )
        k = self.neighbours
        if k is not None and not 0 <= k <= MAX_VEHICLES:  # checked before spaces are built
            raise ValueError(f"neighbours: must be from 0 to {MAX_VEHICLES} (got {k})")
        d = self.duration
        if d is not None and not (math.isfinite(d) and d > 0):
            raise ValueError(f"duration: must be a positive number of seconds (got {d})")
        if not (math.isfinite(self.merge_clip) and self.merge_clip > 0):
            raise ValueError(f"merge_clip: must be a positive number of metres ({self.merge_clip})")
        self.weights()  # the reward weights are checked here too

    def weights(self) -> RewardWeights:
        if self.reward not in REWARDS:
            raise ValueError(f"reward: {self.reward!r} is not one of {', '.join(REWARDS)}")
        given = {
            "progress": self.progress_weight,
            "time": self.time_weight,
            "comfort": self.comfort_weight,
            "deviation": self.deviation_weight,
            "collision": self.collision_penalty,
            "off_road": self.off_road_penalty,
            "goal": self.goal_reward,
        }
        changes = {}
        for (name, value), key in zip(given.items(), WEIGHT_KWARGS, strict=True):
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{key}: must be a finite number >= 0 (got {value!r})")
            changes[name] = float(value)
        return dataclasses.replace(REWARDS[self.reward], **changes)

    def kwargs(self) -> dict[str, Any]:
        """As keyword arguments (what ``env.spec`` records)."""
        return asdict(self)


def env_options(env: str, options: Mapping[str, Any]) -> EnvOptions:
    """``options`` as :class:`EnvOptions`; an unknown one is a TypeError naming it."""
    unknown = sorted(set(options) - set(EnvOptions.__dataclass_fields__))
    if unknown:
        known = ", ".join(EnvOptions.__dataclass_fields__)
        raise TypeError(f"{env}: unknown option {unknown[0]!r} (options: {known})")
    return EnvOptions(**options)


class DrivenScenario:
    """The scenario, its simulation and the seats of the cars that policies drive.

    ``vehicles``: the driven cars' ids; None: the scenario's observer (the ego);
    ``"all"``: every car of the (configured) scenario.
    """

    def __init__(
        self,
        scenario: str | Path | Scenario | None,
        vehicles: Sequence[str] | Literal["all"] | None,
        options: EnvOptions,
    ) -> None:
        config, controllers = options.config, options.controllers
        sc = apply_config(load_scenario(scenario), config, "config")
        observer = sc.spec.learning.observer or sc.vehicle_ids[0]
        if vehicles is None:
            driven = [observer]
        elif vehicles == "all":
            driven = list(sc.vehicle_ids)
        else:
            driven = list(vehicles)
        if not driven or len(set(driven)) != len(driven):
            raise ScenarioError(f"{sc.source}: agents: give distinct vehicle ids, got {driven}")
        unknown = [v for v in driven if v not in sc.vehicle_ids]
        if unknown:
            raise ScenarioError(
                f"{sc.source}: agents: no vehicle '{unknown[0]}' "
                f"(vehicles: {', '.join(sc.vehicle_ids)})"
            )
        overrides = dict(controllers or {})
        taken = sorted(set(overrides) & set(driven))
        if taken:
            raise ValueError(f"controllers: '{taken[0]}' is driven by the agent")
        missing = sorted(set(overrides) - set(sc.vehicle_ids))
        if missing:
            raise ScenarioError(f"controllers: no vehicle '{missing[0]}' in {sc.source}")
        for spec in overrides.values():
            control.resolve(spec)  # a bad spec fails here, not at the first reset
        _keep_seats(config, driven, f"{sc.source} + config")
        self.vehicles = driven
        """Ids of the driven cars, in order."""
        self.observer = observer
        self.overrides = overrides
        self.options = options
        self.duration = options.duration
        self.gui = options.render_mode == "human"
        self._encoding = {
            "neighbours": options.neighbours,
            "normalize": options.normalize,
            "merge_clip": options.merge_clip,
        }
        self.weights = options.weights()
        self.original = sc
        """The configured scenario, before the seats are taken (its own controllers)."""
        self.scenario = self._seated(sc)
        self.encoders = self._encoders(sc)
        self.speed_max = float(sc.spec.defaults.speed_max)
        self.seats = {
            v: Seat(v, action=options.action, speed_max=self.speed_max, weights=self.weights)
            for v in driven
        }
        self.sim: Simulation | None = None
        self._episode: tuple[str, Scenario, Scenario] | None = None
        """(options key, original, seated) of the last reset with options."""
        self._frame_time = 0.0

    def _seated(self, sc: Scenario) -> Scenario:
        return sc.with_controllers({**self.overrides, **dict.fromkeys(self.vehicles, DRIVER_SPEC)})

    def _encoders(self, sc: Scenario) -> dict[str, ObservationEncoder]:
        return {v: encoder_for(sc, v, **self._encoding) for v in self.vehicles}

    @property
    def target(self) -> str | None:
        return self.original.spec.learning.target

    # -- episodes --------------------------------------------------------------------
    def _for_options(self, cfg: Mapping[str, Any]) -> tuple[Scenario, Scenario]:
        """(original, seated) scenario of an episode with reset options ``cfg``."""
        if not cfg:
            return self.original, self.scenario
        key = json.dumps(cfg, sort_keys=True, default=repr)
        if self._episode is not None and self._episode[0] == key:
            return self._episode[1], self._episode[2]
        sc = apply_config(self.original, cfg, "options")
        where = f"{sc.source}: options"
        if sc.vehicle_ids != self.original.vehicle_ids:
            raise ScenarioError(
                f"{where}: vehicles: the cars cannot change at reset (the spaces are "
                "fixed); make a new env with config="
            )
        if (sc.spec.learning.observer or sc.vehicle_ids[0]) != self.observer:
            raise ScenarioError(f"{where}: learning.observer: the agent's car cannot change")
        _keep_seats(cfg, self.vehicles, f"{self.original.source} + options")
        new = self._encoders(sc)
        for vid, enc in new.items():
            if not enc.same_as(self.encoders[vid]):
                raise ScenarioError(
                    f"{where}: changes {vid}'s observation space (features, bounds or "
                    "scales); make a new env with config="
                )
        if float(sc.spec.defaults.speed_max) != self.speed_max:
            raise ScenarioError(f"{where}: defaults.speed_max: would rescale the action")
        seated = self._seated(sc)
        self._episode = (key, sc, seated)
        return sc, seated

    def reset(self, trial: int, cfg: Mapping[str, Any]) -> Simulation:
        """Start trial ``trial`` (with reset options ``cfg``); every seat bound."""
        original, seated = self._for_options(cfg)
        if self.sim is not None and self.sim.scenario is seated:
            self.sim.reset(trial)
        else:
            self.close()
            self.sim = Simulation(seated, seed=trial, gui=self.gui, duration=self.duration)
        self.episode_original = original
        for seat in self.seats.values():
            seat.bind(self.sim)
        return self.sim

    def release(self, vehicle: str) -> None:
        """Hand a driven car whose agent is done to the scenario's controller for it."""
        self.seats[vehicle].release(fallback_controller(self.sim, self.episode_original, vehicle))

    def step(self, actions: Mapping[str, Any]) -> Tick:
        """One control tick with ``actions`` for the driven cars named in it."""
        for vid, action in actions.items():
            self.seats[vid].prepare(action)
        try:
            return self.sim.step()
        finally:
            for vid in actions:
                self.seats[vid].done_with_tick()

    def observe(self, vehicle: str) -> NDArray[np.float32]:
        sim = self.sim
        # The car's Observation as the simulation builds it for its controller; the
        # estimates in it are from this tick's start, one tick older than the state.
        return self.encoders[vehicle].encode(sim.observation(vehicle), sim.dt if sim.ticks else 0.0)

    # -- pictures ----------------------------------------------------------------------
    def colour(self) -> None:
        render.colour_cars(self.sim.world, self.vehicles, self.target)

    def frame(self, centre: tuple[float, float], half_width: float, size: int) -> NDArray[np.uint8]:
        return render.top_down(self.sim.world, centre, half_width, size)

    def gui_camera(self, centre: tuple[float, float], yaw: float, half_width: float) -> None:
        """Point the pybullet GUI at ``centre`` and pace the frames to real time."""
        from bullet_cbf import import_pybullet

        p = import_pybullet()
        p.resetDebugVisualizerCamera(
            cameraDistance=2.0 * half_width,
            cameraYaw=math.degrees(yaw) - 90.0,
            cameraPitch=-40.0,
            cameraTargetPosition=[centre[0], centre[1], 0.0],
            physicsClientId=self.sim.world.client,
        )
        wait = self._frame_time + self.sim.dt - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        self._frame_time = time.perf_counter()

    @property
    def client(self) -> int | None:
        """The simulation's pybullet client id (None before reset / after close)."""
        return None if self.sim is None or self.sim.world is None else self.sim.world.client

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None
