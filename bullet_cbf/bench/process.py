"""A whole ``bullet-cbf run`` against the loop time it prints: what a run costs outside
the simulation (start-up, imports, kernel loading, the summary, writing the files)."""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

SCENARIO, SEED = "roundabout", 1
RUN = "from bullet_cbf.cli import main; raise SystemExit(main())"


def whole_process(seconds: float) -> dict[str, float]:
    """Wall time of ``bullet-cbf run roundabout --seed 1 --duration S`` in a fresh
    interpreter and the loop time that run prints [s]."""
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "run")
        cmd = [sys.executable, "-c", RUN, "run", SCENARIO, "--seed", str(SEED),
               "--duration", str(seconds), "--out", out, "--no-progress"]  # fmt: skip
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t0
    loop = float(re.search(r"simulated in ([0-9.]+) s", done.stdout).group(1))
    return {"wall_s": wall, "loop_s": loop}


def summary_share(seconds: float) -> dict[str, float]:
    """In this process, the same trial: the loop, then ``summary()`` and the CSV texts."""
    from bullet_cbf import scenario
    from bullet_cbf.sim import Simulation, output

    with Simulation(scenario.load(SCENARIO), seed=SEED, duration=seconds) as sim:
        t0 = time.perf_counter()
        ticks = sim.run()
        t1 = time.perf_counter()
        sim.summary()
        t2 = time.perf_counter()
        output.trajectory_csv(ticks)
        if sim.online is not None:
            output.causality_csv(sim.online.records)
            output.learning_csv(sim.online.alpha_log)
        t3 = time.perf_counter()
    return {"loop_s": t1 - t0, "summary_s": t2 - t1, "csv_s": t3 - t2}


def bench(seconds: float) -> dict[str, Any]:
    proc = whole_process(seconds)
    inner = summary_share(seconds)
    return {
        "simulated_s": seconds,
        **{f"process_{k}": v for k, v in proc.items()},
        "whole_process_over_loop": proc["wall_s"] / proc["loop_s"],
        "outside_loop_s": proc["wall_s"] - proc["loop_s"],
        **inner,
        "summary_share_of_process": inner["summary_s"] / proc["wall_s"],
    }
