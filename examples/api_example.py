"""The Python API end to end: load a scenario, change it in code, script events, step the
simulation with hooks that read, record and act, and read the metrics.

    python examples/api_example.py [--seed N] [--duration S]

On the ramp merge, s1 (on the main lane) brakes at 5 m/s² for 1.5 s when the ego comes
within 30 m of its merge point, and a burst of sensor noise follows once s1 is 10 m past
the merge point; a hook records the gap
between the two cars and the ego's estimation error, and ends the trial if they touch.
"""

from __future__ import annotations

import argparse
import math

from bullet_cbf import scenario
from bullet_cbf.sim import Simulation, Tick


def edited_scenario(duration: float) -> scenario.Scenario:
    """The shipped ramp merge, changed in code and validated like a file."""
    data = scenario.load("ramp_merge").spec.model_dump()
    data["duration"] = duration
    data["vehicles"][1]["alpha"] = [2.0, 0.1]  # a more cautious s1 [1/s]
    data["events"] += [
        {
            "name": "s1 brakes",
            "trigger": {"type": "near_merge", "vehicle": "ego", "distance": 30.0},
            "action": {"type": "brake", "vehicle": "s1", "deceleration": 5.0, "duration": 1.5},
        },
        {
            "name": "fog",
            "trigger": {"type": "near_merge", "vehicle": "s1", "distance": -10.0},
            "action": {"type": "noise", "position_std": 1.5, "duration": 1.0},
        },
    ]
    return scenario.from_dict(data, "ramp_merge (edited)")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=8.0)
    args = ap.parse_args(argv)

    log: list[tuple[float, float, float | None]] = []

    def record(sim: Simulation, tick: Tick) -> None:
        """Called after every tick: read the true state and the ego's estimate, maybe act."""
        ego, s1 = sim.agents["ego"].state, sim.agents["s1"].state
        gap = math.hypot(ego.x - s1.x, ego.y - s1.y)
        est = sim.estimates["ego"].get("s1")  # what the ego believes (never ground truth)
        err = None if est is None else math.hypot(est.position[0] - s1.x, est.position[1] - s1.y)
        log.append((tick.t, gap, err))
        if tick.collisions:
            sim.stop("collision")  # ends the trial after this tick

    with Simulation(edited_scenario(args.duration), seed=args.seed) as sim:
        sim.hooks.append(record)
        while not sim.step().done:
            pass
        summary = sim.summary()

    for e in summary["events"]:
        print(f"t = {e['t']:5.2f} s  {e['event']:8s} {e.get('name', '')} {e.get('vehicle', '')}")
    gaps = [g for _, g, _ in log]
    errors = [e for _, _, e in log if e is not None]
    print(f"min gap {min(gaps):.2f} m, worst estimation error {max(errors):.2f} m")
    print(f"collisions {len(summary['collisions'])}, completion {summary['completion_time']}")
    return summary


if __name__ == "__main__":
    main()
