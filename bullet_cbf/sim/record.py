"""What a trial records: each car's row of ``trajectory.csv`` per tick
(:func:`trajectory_row`) and the metrics of the run (:func:`summary`, the content of
``summary.json``), read from a :class:`~bullet_cbf.sim.Simulation`'s state."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from bullet_cbf.learning.algorithm2 import mse
from bullet_cbf.sim.output import platform_fingerprint, versions

if TYPE_CHECKING:
    from bullet_cbf.sim.agent import Agent
    from bullet_cbf.sim.simulation import Simulation


def trajectory_row(sim: Simulation, a: Agent) -> dict[str, Any]:
    """Car ``a``'s row of ``trajectory.csv`` at the current tick (its true state and
    command; the observer's estimate of it)."""
    st, d = a.state, a.decision
    row = {
        "t": sim.t,
        "vehicle": a.id,
        "x": st.x,
        "y": st.y,
        "z": st.z,
        "yaw": st.yaw,
        "speed": st.speed,
        "cmd_speed": a.cmd,
        "steer": a.steer,
        "route_s": a.s,
        "lateral": a.lateral,
        "nominal_speed": a.cruise if d is None or d.nominal_speed is None else d.nominal_speed,
        "infeasible": int(a.infeasible),
        "off_road": int(a.off_road),
    }
    est = sim.estimates.get(sim.observer, {}).get(a.id)
    if est is not None:
        cov = est.covariance
        row.update(
            est_x=est.position[0],
            est_y=est.position[1],
            est_vx=est.velocity[0],
            est_vy=est.velocity[1],
            est_cov_trace=float(cov[0, 0] + cov[1, 1] + cov[2, 2] + cov[3, 3]),  # np.trace's sum
        )
    else:
        row.update(est_x=None, est_y=None, est_vx=None, est_vy=None, est_cov_trace=None)
    row["active"] = "" if d is None else ";".join(d.active)
    return row


def summary(sim: Simulation) -> dict[str, Any]:
    """Metrics of the run so far (the content of ``summary.json``)."""
    cars = sim.log.cars
    task = [cars[a.id].completed for a in sim.agents.values() if a.spec.task]
    task_time = None
    if task and all(t is not None for t in task):
        task_time = max(task)
    completion: dict[str, float | None] = {v: r.completed for v, r in cars.items()}
    completion["task"] = task_time
    return {
        "scenario": sim.scenario.spec.name,
        "scenario_sha256": sim.scenario.sha256,
        "seed": sim.seed,
        "versions": versions(),
        "platform": platform_fingerprint(),
        "duration": sim.t,
        "physics_rate": sim.scenario.spec.physics.rate,
        "control_rate": sim.scenario.spec.physics.control_rate,
        "controllers": {
            a.id: sim.scenario.resolve(a.spec, "controller") for a in sim.agents.values()
        },
        "safety_radius": {a.id: a.radius for a in sim.agents.values()},
        "collisions": sim.log.collisions,
        "min_distance": None if math.isinf(sim.log.min_distance) else sim.log.min_distance,
        "min_distance_pair": sim.log.min_distance_pair,
        "completion_time": completion,
        "infeasible_steps": {v: r.infeasible_steps for v, r in cars.items()},
        "emergency_brakes": {v: r.emergency_brakes for v, r in cars.items()},
        "infeasible_onsets": sim.log.infeasible_onsets,
        "barrier": {a.id: a.barrier for a in sim.agents.values()},
        **_brake_summary(sim),
        **sim.metrics.summary(task_time),
        "off_road": [e for e in sim.log.events if e["event"] == "off_road"],
        "events": sim.log.events,
        "stop_reason": sim.log.stop_reason,
        "controller_errors": sim.log.controller_errors,
        "estimation": dict(sim.trackers.stats),
        "learning": _learning_summary(sim),
    }


def _brake_summary(sim: Simulation) -> dict[str, Any]:
    """The ``brake`` form's counters (:mod:`bullet_cbf.backup`), when a car uses it: per car,
    ticks at which the behaviour rows were overridden and ticks at which even the brake
    failed a certificate.  Absent otherwise (the other forms' outputs stay as they were)."""
    if not any(a.barrier == "brake" for a in sim.agents.values()):
        return {}
    cars = sim.log.cars
    return {
        "override_steps": {v: r.override_steps for v, r in cars.items()},
        "certificate_violations": {v: r.certificate_violations for v, r in cars.items()},
    }


def _learning_summary(sim: Simulation) -> dict[str, Any] | None:
    if sim.online is None:
        return None
    out = sim.online.summary()
    truth = sim.agents[sim.online.target].alpha
    out["alpha_true"] = [float(x) for x in truth]
    out["alpha_mse"] = mse(out["alpha_estimate"], truth)
    return out


def contacts(sim: Simulation, found: list) -> list[dict[str, Any]]:
    """This tick's new collisions (contacts that were not touching a tick ago), recorded."""
    return sim.log.contacts(found)


def progress(sim: Simulation) -> None:
    """The closest approach so far, completions and cars that left the road."""
    if sim._pairs:
        d = sim._pair_distances
        k = int(np.argmin(d))
        sim.log.distance(d[k], sim._pairs[k])
    for a in sim.agents.values():
        if a.completed is None and a.s >= a.goal_s():
            sim.log.completed(sim.t, a.id)
        if not a.off_road and sim.scenario.track.off_road(a.state.x, a.state.y, a.lateral):
            sim.log.left_road(sim.t, a.id)


def metrics(sim: Simulation, rows: list[dict[str, Any]]) -> None:
    """This tick's states into the trial metrics (:mod:`bullet_cbf.metrics`)."""
    state = np.array(
        [
            (r["x"], r["y"], r["yaw"], a.state.vx, a.state.vy, r["speed"], r["cmd_speed"],
             r["nominal_speed"], r["infeasible"])
            for a, r in zip(sim.agents.values(), rows, strict=True)
        ]
    )  # fmt: skip
    done = np.array([a.completed is not None for a in sim.agents.values()])
    reach = np.array([a.unreachable for a in sim.agents.values()], dtype=int)
    sim.metrics.record(sim.t, state, done, reach)
