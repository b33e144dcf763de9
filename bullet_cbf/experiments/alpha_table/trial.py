"""The alpha-table trial (paper Table I): the pace car, a trial's recording and the four
methods' estimates (the layout and a trial's scenario: :mod:`.layout`).

What a trial is and what data each method sees: see
:mod:`bullet_cbf.experiments.alpha_table.table` (the table, the batch glue and the command
line); Fig. 2a/2b: :mod:`bullet_cbf.experiments.alpha_table.figures`.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from bullet_cbf import learning
from bullet_cbf.cbf import barrier_h
from bullet_cbf.control import Controller, Params
from bullet_cbf.experiments.alpha_table.layout import (
    LAYOUT,
    METHOD_KEYS,
    TableLayout,
    trial_scenario,
)
from bullet_cbf.observation import Observation


class PaceCar(Controller):
    """Stop-and-go pace car: a piecewise-constant speed schedule, rate limited.

    At ``times[i]`` [s] the goal becomes ``speeds[i]`` [m/s]; the command moves towards
    it by at most ``ramp`` [m/s²] × dt per tick (from the car's speed at the first tick).
    """

    class Params(Params):
        times: list[float] = Field(default_factory=lambda: [0.0])
        speeds: list[float] = Field(default_factory=lambda: [10.0])
        ramp: float = Field(2.5, gt=0, description="Rate limit of the command [m/s²].")
        respect_curves: bool = Field(True, description="Cap by the curvature speed limit.")

    def reset(self, vehicle: str, seed: int) -> None:
        super().reset(vehicle, seed)
        self._cmd: float | None = None

    def act(self, obs: Observation) -> float:
        p = self.params
        goal = p.speeds[0]
        for t, s in zip(p.times, p.speeds, strict=False):
            if obs.t >= t - 1e-9:
                goal = s
        if p.respect_curves:
            goal = min(goal, obs.me.speed_limit)
        if self._cmd is None:
            self._cmd = float(obs.me.speed)
        step = p.ramp * obs.dt
        self._cmd = min(max(goal, self._cmd - step), self._cmd + step)
        return self._cmd


# -- recording a trial -----------------------------------------------------------------------


class _ReceivedProxy:
    """Wraps the ego's controller: records what each ``act`` received, then delegates."""

    def __init__(self, inner: Any, recorder: TrialRecorder) -> None:
        self._inner = inner
        self._recorder = recorder

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def act(self, obs: Observation) -> Any:
        self._recorder.received(obs, self._inner)
        return self._inner.act(obs)


@dataclass
class TrialRecorder:
    """Hooks into a fresh Simulation: the ego's tracks (smoothed), its own positions,
    what its controller received and what its learner published, per tick."""

    sim: Any
    target: str
    own: dict[int, NDArray] = field(default_factory=dict)
    """Tick → the ego's own position at its decision [m]."""
    controller: list[dict[str, Any]] = field(default_factory=list)
    """Per ego decision: t, samples and α of Observation.learned[target], α used."""
    published: list[dict[str, Any]] = field(default_factory=list)
    """Per tick: t and the ᾱ the learner published after that tick (used at the next)."""
    segments: dict[str, list] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sim = self.sim
        if sim.ticks:
            raise ValueError("TrialRecorder needs a simulation that has not stepped yet")
        if sim.online is None or sim.online.target != self.target:
            raise ValueError(f"the scenario's [learning] target must be '{self.target}'")
        self.observer = sim.observer
        self.others = [v for v in sim.ids if v != self.observer]
        sim.keep_track_history()
        ego = sim.agents[self.observer]
        ego.controller = _ReceivedProxy(ego.controller, self)
        sim.hooks.append(self._hook)
        self.segments = {v: [] for v in self.others}
        self._live: set[str] = set()

    def detach(self) -> None:
        """Remove the hook and the controller proxy (no sim ↔ recorder cycle is left)."""
        if self._hook in self.sim.hooks:
            self.sim.hooks.remove(self._hook)
        ego = self.sim.agents[self.observer]
        if isinstance(ego.controller, _ReceivedProxy):
            ego.controller = ego.controller._inner

    def tick_of(self, t: float) -> int:
        return round(t / self.sim.dt)

    def received(self, obs: Observation, inner: Any) -> None:
        self.own[self.tick_of(obs.t)] = np.array(obs.me.position, dtype=float)
        la = obs.learned.get(self.target)
        used = None
        if hasattr(inner, "target_alpha"):
            used = [float(x) for x in inner.target_alpha(obs, self.target)]
        self.controller.append(
            {
                "t": obs.t,
                "samples": 0 if la is None else int(la.samples),
                "alpha": None if la is None else [float(x) for x in la.alpha],
                "used": used,
            }
        )

    def _hook(self, sim: Any, tick: Any) -> None:
        la = sim.learned.get(self.target)
        self.published.append(
            {
                "t": round(tick.t - sim.dt, 9),
                "samples": 0 if la is None else int(la.samples),
                "alpha": None if la is None else [float(x) for x in la.alpha],
            }
        )
        live = set(sim.estimates.get(self.observer, {}))
        for v in sorted(self._live - live):  # dropped this tick: keep its segment
            self._keep(v)
        self._live = live

    def _keep(self, v: str) -> None:
        seg = self.sim.trackers.smoothed(self.observer, v)
        if seg is not None:
            self.segments[v].append(seg)

    def finish(self) -> None:
        """Smooth the tracks still live at the end (call once, after the last tick)."""
        for v in sorted(self._live):
            self._keep(v)
        self._live = set()

    def positions(self, n: int) -> dict[str, NDArray]:
        """(n, 2) positions per vehicle by tick: smoothed estimates, the ego's odometry;
        NaN where the ego had no track (or lost the segment to a re-initialisation)."""
        out = {}
        for v in self.others:
            p = np.full((n, 2), np.nan)
            for seg in self.segments[v]:
                idx = np.rint(seg.t / self.sim.dt).astype(int)
                ok = (idx >= 0) & (idx < n)
                p[idx[ok]] = seg.position[ok]
            out[v] = p
        p = np.full((n, 2), np.nan)
        for k, pos in self.own.items():
            if 0 <= k < n:
                p[k] = pos
        out[self.observer] = p
        return out

    def pair_series(self) -> dict[str, dict[str, NDArray]]:
        """Per neighbour k of the target: h, ḣ (forward differences), the CMS causal mask
        and the ground-truth active flag, one entry per tick (t = tick × dt)."""
        sim = self.sim
        n = sim.ticks
        pos = self.positions(n)
        j = self.target
        radius = sim.agents[j].radius
        causal, truth = {}, {}
        for r in sim.online.records:
            key = (self.tick_of(r["t"]), r["neighbour"])
            causal[key] = bool(r["causal"])
            truth[key] = bool(r["truth_active"])
        out = {}
        for k in sim.ids:
            if k == j:
                continue
            h = barrier_h(pos[j], pos[k], radius)
            out[k] = {
                "h": h,
                "h_dot": learning.forward_difference_rate(h, sim.dt),
                "causal": np.array([causal.get((i, k), False) for i in range(n)]),
                "truth": np.array([truth.get((i, k), False) for i in range(n)]),
            }
        return out


# -- the estimates ---------------------------------------------------------------------------


def algorithm2_params(sc: Any) -> dict[str, Any]:
    """The scenario's ``[learning]`` entries that Algorithm 2 takes (its gates and ridge)."""
    return {k: getattr(sc.spec.learning, k) for k in ("ridge", "delta_c", "delta_f", "delta_rmse")}


def pooled_algorithm2(
    series: dict[str, dict[str, NDArray]], mask_key: str, params: dict[str, Any]
) -> tuple[NDArray | None, int]:
    """Algorithm 2 per pair on ``mask_key`` samples, ᾱ = mean of the pooled D; and |D|."""
    dataset: list[NDArray] = []
    for s in series.values():
        est = learning.run_algorithm2(s["h"], s["h_dot"], s[mask_key], **params)
        dataset += est.dataset
    if not dataset:
        return None, 0
    return np.mean(np.vstack(dataset), axis=0), len(dataset)


def estimate_all(
    series: dict[str, dict[str, NDArray]], params: dict[str, Any]
) -> tuple[dict[str, NDArray | None], dict[str, int]]:
    """Each method's α̂ [1/s] (None without usable data) from one trial's pair series."""
    h = np.concatenate([s["h"] for s in series.values()])
    h_dot = np.concatenate([s["h_dot"] for s in series.values()])
    causal = np.concatenate([s["causal"] for s in series.values()])
    out: dict[str, NDArray | None] = {}
    ours, n_accepted = pooled_algorithm2(series, "causal", params)
    for name, fn in learning.METHODS.items():
        out[METHOD_KEYS[name]] = ours if name == "Ours w/CMS" else fn(h, h_dot, causal)
    out["oracle"], n_oracle = pooled_algorithm2(series, "truth", params)
    return out, {"accepted": n_accepted, "accepted_oracle": n_oracle}


def _r(x: float | None, digits: int = 8) -> float | None:
    from bullet_cbf.batch.store import rounded

    return rounded(x, digits)


def _intervals(mask: NDArray) -> int:
    """Number of runs of True in a boolean array."""
    m = np.asarray(mask, dtype=int)
    return int(np.sum(np.diff(np.concatenate([[0], m])) == 1))


@dataclass
class TrialResult:
    row: dict[str, Any]
    recorder: TrialRecorder
    series: dict[str, dict[str, NDArray]]
    estimates: dict[str, NDArray | None]
    alpha_true: NDArray
    perf: dict[str, float]


def run_trial(
    base: Any, seed: int, duration: float | None = None, layout: TableLayout = LAYOUT
) -> TrialResult:
    """One alpha-table trial with seed ``seed`` on ``base`` (from :func:`table_scenario`)."""
    from bullet_cbf.sim import Simulation

    sc, alpha = trial_scenario(base, seed, layout)
    with Simulation(sc, seed=seed, duration=duration) as sim:
        rec = TrialRecorder(sim, layout.target)
        sim.run(keep=False)
        rec.finish()
        series = rec.pair_series()
        est, counts = estimate_all(series, algorithm2_params(sc))
        online = sim.online.summary()["alpha_estimate"]
        est["online"] = None if online is None else np.asarray(online)
        summary = sim.summary()
        timing = dict(sim.timing)
        rec.detach()
    finite = {k: np.isfinite(s["h"]) & np.isfinite(s["h_dot"]) for k, s in series.items()}
    causal = {k: s["causal"] & finite[k] for k, s in series.items()}
    truth = {k: s["truth"] & finite[k] for k, s in series.items()}
    n_causal = sum(int(m.sum()) for m in causal.values())
    n_truth = sum(int(m.sum()) for m in truth.values())
    got = [c for c in rec.controller if c["samples"] > 0]
    row: dict[str, Any] = {
        "target": layout.target,
        "alpha_true.0": _r(alpha[0]),
        "alpha_true.1": _r(alpha[1]),
    }
    for key, a in est.items():
        for i in range(len(alpha)):
            row[f"alpha.{key}.{i}"] = None if a is None else _r(a[i])
        row[f"se.{key}"] = None if a is None else _r(learning.mse(a, alpha))
    row |= {
        "samples": sum(int(m.sum()) for m in finite.values()),
        "causal_samples": n_causal,
        "truth_active_samples": n_truth,
        "causal_and_active": sum(int((causal[k] & truth[k]).sum()) for k in series),
        "causal_intervals": sum(_intervals(m) for m in causal.values()),
        "truth_intervals": sum(_intervals(m) for m in truth.values()),
        "no_causal_interval": n_causal == 0,
        "accepted": counts["accepted"],
        "accepted_oracle": counts["accepted_oracle"],
        "online_samples": rec.published[-1]["samples"] if rec.published else 0,
        "controller_ticks": len(rec.controller),
        "controller_ticks_with_alpha": len(got),
        "controller_first_alpha_t": _r(got[0]["t"], 4) if got else None,
        "active_neighbours": ";".join(k for k, m in truth.items() if m.any()),
        "collisions": len(summary["collisions"]),
        "target_collisions": sum(layout.target in (c["a"], c["b"]) for c in summary["collisions"]),
        "emergency_brakes": sum(summary["emergency_brakes"].values()),
        "sim_time": _r(summary["duration"], 4),
    }
    last = rec.controller[-1]["used"] if rec.controller else None
    for i in range(len(alpha)):
        row[f"controller_alpha_end.{i}"] = None if last is None else _r(last[i])
    total = sum(timing.values())
    perf = {"learning_s": timing["learning"], "tick_s": total, "ticks": len(rec.published)}
    return TrialResult(row, rec, series, est, alpha, perf)


def trial_row(
    base: Any, seed: int, duration: float | None = None, index: int = 0
) -> tuple[dict[str, Any], dict[str, float]]:
    """The batch row of one trial (``status`` failed with a traceback if it raised)."""
    head = {"index": int(index), "trial_seed": int(seed)}
    try:
        res = run_trial(base, seed, duration)
        return head | {"status": "ok"} | res.row, res.perf
    except Exception as exc:
        from bullet_cbf.batch.backends import failed_row

        return failed_row(index, seed, f"{type(exc).__name__}: {exc}", traceback.format_exc()), {}
