"""Timing of the safety QPs: CbfQp and ImpactAware per tick vs the same problem in Ipopt.

``bench(n)`` draws n random but realistic observations (an ego and 7 neighbours
in sensing range, road speeds), runs both controllers in both barrier forms on
each (``cbf_qp``, ``impact_aware``: acceleration level, the default;
``cbf_qp_paper``, ``impact_aware_paper``: the paper's form), and re-solves the
very QPs they built

* with an Ipopt NLP (``casadi.nlpsol``, built once) — the general-purpose
  baseline the speedup is measured against;
* with every CasADi conic plugin of :data:`bullet_cbf.qp.SOLVER_OPTIONS` and with
  the closed form — to justify the default plugin.

All numbers come from one run on one machine, so the ratios are the result; the
absolute times are only indicative.  Benchmarks are not tests: nothing here
asserts a time.  Run ``python -m bullet_cbf.bench.qp [n]`` for one JSON object.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time
from typing import Any

import casadi as ca
import numpy as np

from bullet_cbf.controllers.cbf_qp import CbfQp
from bullet_cbf.controllers.impact_aware import ImpactAware
from bullet_cbf.observation import Estimate, LearnedAlpha, Observation, SelfState
from bullet_cbf.qp import DEFAULT_SOLVER, SOLVER_OPTIONS, SpeedQp, solve_closed_form

NEIGHBOURS = 7
"""Cars in sensing range per instance (the paper's roundabout: 7 agents + ego)."""
RADIUS = 6.0
"""R_safe [m] (the shipped scenarios')."""


def random_observation(
    rng: np.random.Generator, n_others: int = NEIGHBOURS, barrier: str = "hocbf"
) -> Observation:
    """An ego at the origin and ``n_others`` cars 8–50 m away at 0–20 m/s, turning
    gently (route curvature and the others' accelerations)."""
    heading = rng.uniform(-np.pi, np.pi)
    t = np.array([np.cos(heading), np.sin(heading)])
    speed = rng.uniform(5.0, 20.0)
    curvature = rng.uniform(-0.03, 0.03)
    me = SelfState(np.zeros(2), speed * t, speed, heading, 0.0, 300.0, t, 40.0, 25.0, curvature)
    others, learned = {}, {}
    for k in range(n_others):
        bearing, dist = rng.uniform(-np.pi, np.pi), rng.uniform(8.0, 50.0)
        yaw, v = rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 20.0)
        p = dist * np.array([np.cos(bearing), np.sin(bearing)])
        name = f"car{k}"
        vel = v * np.array([np.cos(yaw), np.sin(yaw)])
        acc = rng.uniform(-0.03, 0.03) * v * np.array([-vel[1], vel[0]])  # a turn
        others[name] = Estimate(name, p, vel, np.eye(4), acc)
        if k % 2:  # half of the targets have a learned α
            learned[name] = LearnedAlpha(rng.uniform([0.5, 0.0], [3.0, 0.1]), samples=5)
    return Observation(
        t=0.0,
        dt=0.05,
        vehicle="ego",
        me=me,
        others=others,
        nominal_speed=20.0,
        alpha=rng.uniform([0.5, 0.0], [3.0, 0.1]),
        safety_radius=RADIUS,
        speed_range=(0.0, 25.0),
        barrier=barrier,
        learned=learned,
    )


class IpoptSpeedQp:
    """The same 1-D QP as an Ipopt NLP, built once with (h, g, a) as parameters."""

    def __init__(self, rows: int) -> None:
        self.rows = rows
        x, p = ca.SX.sym("s"), ca.SX.sym("p", rows + 2)
        nlp = {"x": x, "p": p, "f": 0.5 * p[0] * x**2 + p[1] * x, "g": p[2:] * x}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
        with contextlib.redirect_stdout(io.StringIO()):
            self.solver = ca.nlpsol("speed_nlp", "ipopt", nlp, opts)

    def solve(self, h, g, a, c, lbx, ubx) -> tuple[float, bool, float]:
        """(s [m/s], success, wall time [µs])."""
        pad = self.rows - len(a)
        t0 = time.perf_counter()
        sol = self.solver(
            x0=min(max(-g / h, lbx), ubx),
            p=np.concatenate(([h, g], a, np.zeros(pad))),
            lbx=lbx,
            ubx=ubx,
            lbg=np.concatenate((c, np.full(pad, -1e9))),
            ubg=np.inf,
        )
        ok = bool(self.solver.stats()["success"])
        return float(sol["x"]), ok, (time.perf_counter() - t0) * 1e6


def _stats(times_us: list[float]) -> dict[str, float]:
    t = np.asarray(times_us)
    return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99))}


def _replay(solve, problems: list[tuple]) -> dict[str, Any]:
    """Time ``solve`` on recorded problems; accuracy against the closed form."""
    times, err, wrong = [], 0.0, 0
    for prob in problems:
        x, ok, t_us = solve(*prob)
        ref = solve_closed_form(*prob)
        times.append(t_us)
        if ok != ref.feasible:
            wrong += 1
        elif ok:
            err = max(err, abs(x - ref.x))
    return {**_stats(times), "max_abs_error": err, "feasibility_mismatches": wrong}


def _conic(solver: str):
    qp = SpeedQp(solver=solver)

    def solve(*prob):
        r = qp.solve(*prob)
        return r.x, r.feasible, r.solve_time_us

    return solve


def _closed_form(*prob):
    r = solve_closed_form(*prob)
    return r.x, r.feasible, r.solve_time_us


def bench(n: int = 2000, seed: int = 0) -> dict:
    """Median and p99 solve times [µs] of both controllers' QPs vs Ipopt, one run."""
    rng = np.random.default_rng(seed)
    controllers = {
        # the drivers' CasADi path (their default, "interval", is the closed form, timed
        # per tick in the loop benchmark)
        "cbf_qp": CbfQp(solver=DEFAULT_SOLVER),
        "impact_aware": ImpactAware(),
        "cbf_qp_paper": CbfQp(solver=DEFAULT_SOLVER),
        "impact_aware_paper": ImpactAware(),
    }
    ipopt = IpoptSpeedQp(NEIGHBOURS)
    out: dict[str, Any] = {"n": n, "neighbours": NEIGHBOURS, "solver": DEFAULT_SOLVER}
    problems: dict[str, list[tuple]] = {k: [] for k in controllers}
    record = {k: {"qp": [], "act": [], "feasible": 0, "active": 0, "flag": 0} for k in controllers}
    for _ in range(n):
        state = rng.bit_generator.state
        by_form = {}
        for form in ("hocbf", "paper"):  # the same situation in both forms
            rng.bit_generator.state = state
            by_form[form] = random_observation(rng, barrier=form)
        for name, ctrl in controllers.items():
            obs = by_form["paper" if name.endswith("_paper") else "hocbf"]
            ctrl.reset("ego", seed)  # each instance is a fresh tick, not a trajectory
            t0 = time.perf_counter()
            d = ctrl.act(obs)
            rec = record[name]
            rec["act"].append((time.perf_counter() - t0) * 1e6)
            rec["qp"].append(d.info["solve_time_us"])
            rec["feasible"] += not d.infeasible
            rec["active"] += d.info["n_active"] > 0
            rec["flag"] += bool(d.info.get("predicted_infeasible"))
            problems[name].append(ctrl.qp.last_problem)
    for name, rec in record.items():
        qp, ip = _stats(rec["qp"]), _replay(ipopt.solve, problems[name])
        out[name] = {
            "qp": qp,
            "act": _stats(rec["act"]),
            "ipopt": ip,
            "speedup_median": ip["median_us"] / qp["median_us"],
            "speedup_p99": ip["p99_us"] / qp["p99_us"],
            "feasible_fraction": rec["feasible"] / n,
            "active_fraction": rec["active"] / n,
        }
    for name in ("impact_aware", "impact_aware_paper"):
        out[name]["predicted_infeasible_fraction"] = record[name]["flag"] / n
    everything = [p for name in controllers for p in problems[name]]
    with contextlib.redirect_stdout(io.StringIO()):  # qpOASES reports failures on stdout
        alternatives = {s: _replay(_conic(s), everything) for s in SOLVER_OPTIONS}
    alternatives["closed_form"] = _replay(_closed_form, everything)
    out["alternatives"] = alternatives
    return out


if __name__ == "__main__":
    print(json.dumps(bench(int(sys.argv[1]) if len(sys.argv) > 1 else 2000), indent=1))
