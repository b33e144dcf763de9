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
    # warm-up, not timed: the first CMS window imports scipy's kernels (≈ 0.5 s, once
    # per process: a worker pays it in its first trial, not in every tick)
    with Simulation(sc, seed=1, controllers=overrides, duration=2.0) as warm:
        warm.run(keep=False)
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
        "ms_per_tick": 1e3 * wall / sim.ticks,
        "control_ms_per_tick": 1e3 * tm["control"] / sim.ticks,
        "learning_share_of_tick": tm["learning"] / wall,
    }


def _import_seconds(module: str = "bullet_cbf.sim", repeats: int = 3) -> float:
    """Median wall time of ``import module`` in a fresh interpreter [s] (what a batch
    worker pays before its first trial)."""
    import statistics
    import subprocess
    import sys

    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    times = [
        float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True).stdout)
        for _ in range(repeats)
    ]  # fmt: skip
    return statistics.median(times)


def _side_by_side(seconds: float, repeats: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Our full roundabout pipeline, bare physics and HighwayEnv's ``roundabout-v0``,
    measured alternately in this process (so that a change of machine load hits both):
    the medians of the per-round ratios, and the first round's full :func:`_loop`."""
    import statistics

    from bullet_cbf.bench import highway

    rounds = []
    for _ in range(repeats):
        hw = highway.bench(seconds=max(seconds, 10.0))
        ours = _loop(None, seconds)
        rounds.append((hw, ours))
    out: dict[str, Any] = {"rounds": repeats}
    if "missing" in rounds[0][0]:
        out["highway_env"] = rounds[0][0]
    else:
        out["highway_env_real_time_factor"] = [r[0]["real_time_factor"] for r in rounds]
        out["full_pipeline_over_highway_env"] = statistics.median(
            o["real_time_factor"] / hw["real_time_factor"] for hw, o in rounds
        )
    out["full_pipeline_real_time_factor"] = [r[1]["real_time_factor"] for r in rounds]
    out["full_pipeline_over_bare_physics"] = statistics.median(
        o["loop_over_bare"] for _, o in rounds
    )
    out["full_pipeline_ms_per_tick"] = statistics.median(o["ms_per_tick"] for _, o in rounds)
    return out, rounds[0][1]


TARGETS = {
    "full_pipeline_over_highway_env": (">=", 0.75),
    "nominal_loop_over_bare_physics": (">=", 0.65),
    "full_pipeline_over_bare_physics": (">=", 0.45),
    "two_workers_over_one": (">=", 1.8),
    "import_bullet_cbf_sim_s": ("<=", 0.6),
    "whole_process_over_loop": ("<=", 1.45),
    "async_env_2_workers_over_one_env": (">=", 1.7),
}
"""Targets of the one-tick-as-arrays work (issue 15) and of the vector env (issue 28: the
smaller of the two ids' steady-state ratios), on the 2-core reference machine."""


def bench(quick: bool = False) -> dict[str, Any]:
    """Measure everything; ``quick`` shortens each measurement."""
    from bullet_cbf.bench import batch as bench_batch
    from bullet_cbf.bench import causality as bench_causality
    from bullet_cbf.bench import envs as bench_envs
    from bullet_cbf.bench import estimation as bench_estimation
    from bullet_cbf.bench import process as bench_process
    from bullet_cbf.bench import qp as bench_qp

    seconds = 5.0 if quick else 20.0
    out: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "roundabout_nominal": _loop("nominal", seconds, learning=False),
    }
    side, out["roundabout_scenario_controllers"] = _side_by_side(seconds, 1 if quick else 3)
    out["side_by_side"] = side
    out["qp"] = bench_qp.bench(n=300 if quick else 2000)
    out["estimation"] = bench_estimation.bench()
    out["causality"] = bench_causality.bench()
    # Roundabout trials (8 cars, 20 s) as users run them; 16 of them make the pool's
    # start-up (≈ 2 s: a spawned interpreter imports pybullet and CasADi) a small part
    # of the wall time, as it is in a batch of hundreds.
    out["batch"] = bench_batch.bench(trials=4 if quick else 16, scenario="roundabout")
    # Env steps/s with random actions (one env, and AsyncVectorEnv with 2 workers).
    out["envs"] = bench_envs.bench(quick)
    out["import_bullet_cbf_sim_s"] = _import_seconds()
    # a 60 s roundabout run as a user starts it, against the loop time it prints
    out["run_process"] = bench_process.bench(20.0 if quick else 60.0)
    # what a worker pays once more, at its first Simulation: numba and the cached kernels
    out["import_kernels_s"] = _import_seconds("bullet_cbf.cbf_kernels")
    ratios = {
        "full_pipeline_over_highway_env": side.get("full_pipeline_over_highway_env"),
        "nominal_loop_over_bare_physics": out["roundabout_nominal"]["loop_over_bare"],
        "full_pipeline_over_bare_physics": side["full_pipeline_over_bare_physics"],
        "two_workers_over_one": out["batch"]["speedup_2_over_1"],
        "import_bullet_cbf_sim_s": out["import_bullet_cbf_sim_s"],
        "whole_process_over_loop": out["run_process"]["whole_process_over_loop"],
        "async_env_2_workers_over_one_env": min(
            v["async_2_over_one_env"] for v in out["envs"].values() if isinstance(v, dict)
        ),
    }
    out["ratios"] = {}
    for k, v in ratios.items():
        sense, target = TARGETS[k]
        met = None if v is None else (v >= target if sense == ">=" else v <= target)
        out["ratios"][k] = {"value": v, "target": f"{sense} {target}", "met": met}
    return out
