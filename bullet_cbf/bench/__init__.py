"""``bullet-cbf bench``: every performance figure of the project, measured in one run.

Timings are not tests; they are printed as one JSON object of side-by-side
ratios (same machine, same run), so that they can be compared across commits.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any

from bullet_cbf import import_pybullet

p = import_pybullet()


def _loop(controllers: str | None, seconds: float, learning: bool = True) -> dict[str, Any]:
    from bullet_cbf import scenario
    from bullet_cbf.sim import Simulation

    sc = scenario.load("roundabout")
    if not learning:
        spec = sc.spec.model_copy(
            update={"learning": sc.spec.learning.model_copy(update={"target": None})}
        )
        sc = scenario.Scenario(spec, sc.source, sc.text + "\n# learning off")
    overrides = {v: controllers for v in sc.vehicle_ids} if controllers else None
    sim = Simulation(sc, seed=0, controllers=overrides, duration=seconds)
    with sim:
        t0 = time.perf_counter()
        sim.run()
        wall = time.perf_counter() - t0
        steps = sim.ticks * sim.world.substeps
        tm = dict(sim.timing)
        # bare physics: the same bodies, stepped with no control, sensing or logging
        t1 = time.perf_counter()
        for _ in range(steps):
            p.stepSimulation(physicsClientId=sim.world.client)
        bare = time.perf_counter() - t1
    return {
        "steps": steps,
        "wall_s": wall,
        "bare_physics_steps_per_s": steps / bare,
        "loop_steps_per_s": steps / wall,
        "loop_over_bare": bare / wall,
        "real_time_factor": sim.t / wall,
        "share": {k: v / wall for k, v in tm.items()},
        "sensing_over_physics": tm["sensing"] / tm["physics"],
        "control_ms_per_tick": 1e3 * tm["control"] / sim.ticks,
        "learning_share_of_tick": tm["learning"] / wall,
    }


def bench(quick: bool = False) -> dict[str, Any]:
    """Measure everything; ``quick`` shortens each measurement."""
    from bullet_cbf.bench import batch as bench_batch
    from bullet_cbf.bench import causality as bench_causality
    from bullet_cbf.bench import envs as bench_envs
    from bullet_cbf.bench import estimation as bench_estimation
    from bullet_cbf.bench import qp as bench_qp

    seconds = 5.0 if quick else 20.0
    out: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "roundabout_nominal": _loop("nominal", seconds, learning=False),
        "roundabout_scenario_controllers": _loop(None, seconds),
        "qp": bench_qp.bench(n=300 if quick else 2000),
        "estimation": bench_estimation.bench(),
    }
    out["causality"] = bench_causality.bench()
    # Roundabout trials (8 cars, 20 s) as users run them; 16 of them make the pool's
    # start-up (≈ 2 s: a spawned interpreter imports pybullet and CasADi) a small part
    # of the wall time, as it is in a batch of hundreds.
    out["batch"] = bench_batch.bench(trials=4 if quick else 16, scenario="roundabout")
    # Env steps/s with random actions (one env, and AsyncVectorEnv with 2 workers).
    out["envs"] = bench_envs.bench(quick)
    return out
