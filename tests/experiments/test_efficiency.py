"""The efficiency experiment's table (:mod:`bullet_cbf.experiments.efficiency`); the
``reproduce efficiency`` command end to end is in ``tests/batch/test_batch.py``."""

from __future__ import annotations

import math

from bullet_cbf.experiments import efficiency as experiments


def test_efficiency_rows_pair_trials_by_index() -> None:
    def rows(times: list[float | None], deadlock: bool = False) -> list[dict]:
        base = {
            "status": "ok",
            "collisions": 0,
            "emergency_brakes": 1,
            "infeasible_steps": 2,
            "deadlock": deadlock,
            "min_distance": 6.0,
            "sim_time": 12.0,
        }
        return [base | {"index": i, "task_time": t} for i, t in enumerate(times)]

    grid = {
        ("hocbf/ramp_merge", "impact_aware"): rows([3.0, 4.0, None, 5.0]),
        ("hocbf/ramp_merge", "cbf_qp"): rows([4.0, 4.0, 6.0, None], deadlock=True),
    }
    ia, cq = experiments.efficiency_rows(grid)
    assert ia["form"] == "hocbf" and ia["scenario"] == "ramp_merge"
    assert ia["not_completed"] == 1 and cq["not_completed"] == 1
    # censored: an unfinished task counts as the run's 12 s
    assert ia["task_time"].mean == 6.0 and cq["task_time"].mean == 6.5
    assert math.isclose(ia["improvement"], 100 * 0.5 / 6.5)
    assert ia["paired_n"] == 4 and ia["faster_in"] == 2 and ia["slower_in"] == 1
    assert ia["paired_gain"].mean == 0.5  # (1 + 0 − 6 + 7) / 4
    # over the seeds where both finished (0 and 1): 4 → 3 and 4 → 4
    assert ia["task_time_both"].mean == 3.5 and cq["task_time_both"].mean == 4.0
    assert math.isclose(ia["improvement_both"], 100 * 0.5 / 4.0)
    assert ia["task_time_paper"] == (3.42, 1.34) and ia["improvement_paper"] == 19.34
    assert ia["emergency_brakes"] == 4 and ia["deadlocks"] == 0 and cq["deadlocks"] == 4
