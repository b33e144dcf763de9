"""Batch scaling benchmark: trials per minute with 1 and 2 local workers, and memory."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

from bullet_cbf.batch import run_batch


def bench(trials: int = 16, scenario: str = "roundabout") -> dict[str, Any]:
    """Batch scaling on this machine: trials per minute with 1 and 2 local workers.

    Each measurement is a fresh batch of ``trials`` trials in a temporary folder,
    timed from the call to the last row (pool start-up included, as a user sees it)
    and from the first row to the last (steady state).  Memory is each worker's
    peak resident set (``ru_maxrss``) [MB] and its resident set after its first and
    last trial (flat ⇒ no leak across trials).
    """
    out: dict[str, Any] = {"scenario": scenario, "trials": trials, "cpus": os.cpu_count()}
    for workers in (1, 2):
        stamps: list[float] = []

        def stamp(_row: dict[str, Any], stamps: list[float] = stamps) -> None:
            stamps.append(time.perf_counter())

        with tempfile.TemporaryDirectory(prefix="bullet-cbf-bench-") as tmp:
            t0 = time.perf_counter()
            res = run_batch(
                scenario,
                trials,
                Path(tmp) / "batch",
                seed=0,
                workers=workers,
                progress=False,
                on_row=stamp,
            )
            wall = time.perf_counter() - t0
        by_pid: dict[int, list[dict[str, Any]]] = {}
        for p in res.perf:
            by_pid.setdefault(p["pid"], []).append(p)
        steady = (len(stamps) - 1) / (stamps[-1] - stamps[0]) * 60 if len(stamps) > 1 else None
        out[f"workers_{workers}"] = {
            "wall_s": round(wall, 3),
            "trials_per_min": round(trials / wall * 60, 2),
            "trials_per_min_steady": None if steady is None else round(steady, 2),
            "failed": res.failed,
            "peak_rss_mb_per_worker": [
                round(max(p["peak_rss_mb"] for p in ps), 1) for ps in by_pid.values()
            ],
            "rss_mb_first_last_trial": [
                [round(ps[0]["rss_mb"] or 0, 1), round(ps[-1]["rss_mb"] or 0, 1)]
                for ps in by_pid.values()
            ],
        }
    w1, w2 = out["workers_1"], out["workers_2"]
    out["speedup_2_over_1"] = round(w2["trials_per_min"] / w1["trials_per_min"], 3)
    if w1["trials_per_min_steady"] and w2["trials_per_min_steady"]:
        out["speedup_2_over_1_steady"] = round(
            w2["trials_per_min_steady"] / w1["trials_per_min_steady"], 3
        )
    return out
