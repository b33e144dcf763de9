"""Paper Table I: how well four methods learn a target driver's α, over roundabout trials.

``bullet-cbf reproduce alpha-table [--trials 200] [--seed S] [--workers W] [--out DIR]``
runs the trials through the batch machinery (:mod:`bullet_cbf.batch`: one resumable
row per trial in ``OUT/trials/results.jsonl``) and writes ``OUT/alpha_table.{md,csv,json}``
with the paper's columns — average MSE (all), std MSE (all), average MSE (best 95 %),
std MSE (best 95 %) — per method, the paper's values and the relative error beside
ours, and Fig. 2a/2b of one representative trial into ``OUT/figures``.

**The trial** (:func:`run_trial`). The shipped roundabout (``scenario.load("roundabout")``,
its motion noise N(0, 1) m/s and sensor noise unchanged) with these changes, made in
code (:class:`TableLayout`, :func:`table_scenario`):

* the ego learns the target s5 (``[learning] target``);
* a *pace car* drives on the ring 20 m ahead of s5 with a random stop-and-go speed
  profile (slow phases at 2–4 m/s for 3–5 s, then the ring's limit for 2–3 s, ramped
  at 2.5 m/s²), and s5 cruises at 8 m/s: s5 (directly, or behind a car that merged
  in front of it) closes in, is held by its CBF, falls back, and closes in again —
  several causal intervals per trial, whatever α is drawn.  Without it a driver with
  α in the table's range meets only the ring's merging traffic and is constrained
  briefly or never (a larger α lets a merging car in later): on the shipped layout as
  of 2026-12-13, 14–62 truth-active ticks per trial and no Ours w/CMS estimate in 12
  of 24 trials (``TableLayout(pace=None, target_nominal=None)``; with the pace car
  every trial had one).  The ramp keeps the pace car's decelerations within what the
  cars behind it can follow (a step from 10 to 3 m/s made s5's *actual* ḣ miss its
  commanded one by up to 0.8 1/s).  The stop-and-go waves cause some rear-end
  contacts between other ring cars (``collisions``; ``target_collisions`` counts the
  target's);
* s5's α is drawn per trial, uniform on [0.5, 2] × [0, 0.1] 1/s (h scaled by R², see
  :mod:`bullet_cbf.cbf`), from the trial seed.

**The data each method sees — the ego's only.**  The Simulation's tracker bank keeps
its history (the bank is rebuilt with ``history`` before the first tick; same
filters, same numbers); after the run every track of the ego is RTS-smoothed
(:meth:`~bullet_cbf.estimation.TrackerBank.smoothed`, once per unbroken segment:
when a track is dropped and at the end).  For every pair (s5, k): h from the
smoothed positions (the ego's own position is its odometry), ḣ by forward
difference (aligned with the control applied at that tick,
:func:`~bullet_cbf.learning.forward_difference_rate`), and the CMS mask from the
ego's online monitor (``sim.online.records``' causal flag at that tick).  Then

* "Ours w/CMS" — Algorithm 2 per pair on the causal samples, ᾱ = the mean of the
  pooled D_jk (as :class:`~bullet_cbf.learning.TargetAlphaLearner`), with the
  scenario's ``[learning]`` thresholds (those of the online learner);
* "NBF w/CMS" — :func:`~bullet_cbf.learning.fit_nbf` on the causal samples of all pairs;
* "Parametric-CBF", "NBF w/o CMS" — ridge / NBF on every sample of every pair.

Two reference estimates are recorded beside them (rows ``online`` and ``oracle``):
the ᾱ the ego's *online* learner had at the end of the run (filtered estimates,
the same CMS), and Algorithm 2 on the ground-truth active mask (the target's QP
says which rows bind; for scoring only, never seen by a learner).

**No causal interval, no α.**  A method that gets no usable sample (Ours: an empty
D) records None, never a made-up α.  The table's statistics are over the trials in
which *all four* methods have an estimate (paired, the same trials for every
method); the "no estimate" column counts, per method, the trials left out for it.

**What the ego's controller received** is recorded per trial by a proxy around the
ego's controller that reads each tick's ``Observation.learned[s5]`` before
delegating: ``controller_ticks_with_alpha`` (ticks at which it had ᾱ with
samples > 0), ``controller_first_alpha_t`` and ``controller_alpha_end.*``
(``ImpactAware.target_alpha``, the α it used for s5 at its last decision).

Units: α [1/s], squared errors [1/s²] (mean over α's two components).  The paper's
h is in m² (its α in other units), so absolute MSEs are not comparable with its
numbers; the ordering of the methods is.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from bullet_cbf import learning
from bullet_cbf.cbf import barrier, basis
from bullet_cbf.control import Controller, Params
from bullet_cbf.estimation import TrackerBank
from bullet_cbf.observation import Observation

# -- the layout ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableLayout:
    """What the alpha-table trials change in the shipped roundabout (see the module doc)."""

    base: str = "roundabout"
    """Scenario the trials start from (a shipped name or a path)."""
    target: str = "s5"
    """Vehicle whose α the ego learns."""
    alpha_range: tuple[tuple[float, float], ...] = ((0.5, 2.0), (0.0, 0.1))
    """Per component [lo, hi] of the target's α, drawn uniformly per trial [1/s]."""
    target_nominal: float | None = 8.0
    """Target's cruise speed [m/s]: below the ring's limit (≈ 11 m/s), so that the pace
    car pulls away in its fast phases and the target closes in again in the slow ones."""
    pace: str | None = "pace"
    """Id of the added pace car (None: no pace car)."""
    pace_gap: float = 20.0
    """Its start, ahead of the target on the ring [m of arc]."""
    pace_slow: tuple[float, float] = (2.0, 4.0)
    """Speed of a slow phase [m/s], drawn per phase."""
    pace_slow_time: tuple[float, float] = (3.0, 5.0)
    """Duration of a slow phase [s]."""
    pace_fast: float = 11.0
    """Speed of a fast phase [m/s] (capped by the curvature limit)."""
    pace_fast_time: tuple[float, float] = (2.0, 3.0)
    """Duration of a fast phase [s]."""
    pace_first: tuple[float, float] = (0.5, 1.5)
    """Time of the first slow phase [s]."""
    pace_ramp: float = 2.5
    """Rate limit of the pace car's command [m/s²] (s5 can follow it: 3 m/s² drive)."""

    def describe(self) -> str:
        return "alpha-table layout: " + json.dumps(asdict(self), sort_keys=True)


LAYOUT = TableLayout()

METHOD_KEYS = {
    "Ours w/CMS": "ours_cms",
    "NBF w/CMS": "nbf_cms",
    "Parametric-CBF": "parametric_cbf",
    "NBF w/o CMS": "nbf_no_cms",
}
"""Table I's method names (:data:`bullet_cbf.learning.METHODS`) → row keys."""
REFERENCE_KEYS = {
    "online": "Ours online (the ego's ᾱ at the end of the run)",
    "oracle": "Algorithm 2 on the ground-truth active mask (reference)",
}

PAPER = {
    "Ours w/CMS": (0.3267, 3.1323, 0.0023, 0.0041),
    "NBF w/CMS": (0.6905, 3.7423, 0.1678, 0.1477),
    "Parametric-CBF": (0.3692, 0.2121, 0.3454, 0.1893),
    "NBF w/o CMS": (0.5832, 0.2754, 0.5531, 0.2481),
}
"""Paper Table I (200 trials, motion noise N(0, 1)): average MSE (all), std MSE (all),
average MSE (best 95 %), std MSE (best 95 %)."""
STATS = ("mse_all_mean", "mse_all_std", "mse_best_mean", "mse_best_std")
BEST_FRACTION = 0.95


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


def table_scenario(layout: TableLayout = LAYOUT) -> Any:
    """The base scenario with the layout's changes (validated); per-trial draws come later.

    Its text (JSON) holds the layout in ``description``, so a batch folder made with
    another layout is refused, never mixed.
    """
    from bullet_cbf import scenario

    base = scenario.load(layout.base)
    data = base.spec.model_dump(mode="json")
    ids = [v["id"] for v in data["vehicles"]]
    if layout.target not in ids:
        raise scenario.ScenarioError(f"{base.source}: no vehicle '{layout.target}' to learn")
    target = data["vehicles"][ids.index(layout.target)]
    if target["route"] != "ring" or target["start"].get("s") is None:
        raise scenario.ScenarioError(
            f"{base.source}: the alpha table needs '{layout.target}' on route 'ring' "
            f"with a start 's' (it has route '{target['route']}')"
        )
    if layout.target_nominal is not None:
        target["nominal_speed"] = layout.target_nominal
    if layout.pace is not None:
        data["vehicles"].append(
            {
                "id": layout.pace,
                "route": "ring",
                "start": {"s": target["start"]["s"] + layout.pace_gap},
                "speed": target.get("speed", 0.0),
                "controller": "bullet_cbf.alpha_table:PaceCar",
                "params": {"ramp": layout.pace_ramp},
            }
        )
    data["learning"]["target"] = layout.target
    data["description"] = f"{data.get('description', '')} | {layout.describe()}"
    return scenario.from_dict(data, f"{base.source} (alpha-table)")


def draw(seed: int, layout: TableLayout = LAYOUT, horizon: float = 3600.0) -> dict[str, Any]:
    """The trial's random choices from its seed: the target's α [1/s] and the pace
    car's schedule (``times`` [s], ``speeds`` [m/s]) up to ``horizon`` [s]."""
    rng = np.random.default_rng([int(seed), 0xA1FA])
    alpha = [float(rng.uniform(lo, hi)) for lo, hi in layout.alpha_range]
    times, speeds = [0.0], [layout.pace_fast]
    t = float(rng.uniform(*layout.pace_first))
    while t < horizon:
        times.append(t)
        speeds.append(float(rng.uniform(*layout.pace_slow)))
        t += float(rng.uniform(*layout.pace_slow_time))
        times.append(t)
        speeds.append(layout.pace_fast)
        t += float(rng.uniform(*layout.pace_fast_time))
    return {"alpha": alpha, "times": times, "speeds": speeds}


def trial_scenario(base: Any, seed: int, layout: TableLayout = LAYOUT) -> tuple[Any, NDArray]:
    """The scenario of one trial (the target's α and the pace schedule set) and its α."""
    from bullet_cbf.scenario import Scenario

    d = draw(seed, layout, horizon=base.spec.duration + 60.0)
    vehicles = []
    for v in base.spec.vehicles:
        if v.id == layout.target:
            v = v.model_copy(update={"alpha": tuple(d["alpha"])})
        elif v.id == layout.pace:
            params = dict(v.params, times=d["times"], speeds=d["speeds"])
            v = v.model_copy(update={"params": params})
        vehicles.append(v)
    spec = base.spec.model_copy(update={"vehicles": vehicles})
    return Scenario(spec, base.source, base.text), np.asarray(d["alpha"])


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
        # the same bank the Simulation built (same filters, same numbers), with history
        n = round(sim.duration / sim.dt) + 2
        sim.trackers = TrackerBank(sim.noise, sim.ids, sim.ids, history=n)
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
            h = barrier(pos[j], pos[k], radius)
            out[k] = {
                "h": h,
                "h_dot": learning.forward_difference_rate(h, sim.dt),
                "causal": np.array([causal.get((i, k), False) for i in range(n)]),
                "truth": np.array([truth.get((i, k), False) for i in range(n)]),
            }
        return out


# -- the estimates ---------------------------------------------------------------------------


def _pooled_algorithm2(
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
    ours, n_accepted = _pooled_algorithm2(series, "causal", params)
    for name, fn in learning.METHODS.items():
        out[METHOD_KEYS[name]] = ours if name == "Ours w/CMS" else fn(h, h_dot, causal)
    out["oracle"], n_oracle = _pooled_algorithm2(series, "truth", params)
    return out, {"accepted": n_accepted, "accepted_oracle": n_oracle}


def _r(x: float | None, digits: int = 8) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits) + 0.0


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
        while not sim.step().done:
            pass
        rec.finish()
        series = rec.pair_series()
        params = {
            k: getattr(sc.spec.learning, k) for k in ("ridge", "delta_c", "delta_f", "delta_rmse")
        }
        est, counts = estimate_all(series, params)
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
        return head | {
            "status": "failed",
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
        }, {}


def _load_text(text: str, source: str) -> Any:
    from bullet_cbf import scenario

    return scenario.from_dict(json.loads(text), source, text)


def batch_task(spec: dict[str, Any]) -> dict[str, Any]:
    """Worker entry point (the alpha-table counterpart of :func:`bullet_cbf.batch._task`)."""
    import gc
    import os
    import resource

    from bullet_cbf.batch import _current_rss_mb

    t0 = time.perf_counter()
    base = _load_text(spec["scenario_text"], spec["scenario_source"])
    row, extra = trial_row(base, spec["trial_seed"], spec["duration"], spec["index"])
    # Simulation.reset gc.freeze()s what is alive then: a frozen object that ends up in
    # a reference cycle is never collected.  run_trial detaches the recorder (whose hook
    # and controller proxy made sim ↔ recorder a cycle: 15 MB per 6 s trial, 1.5 GB per
    # worker after 70 trials); as a safety net, unfreeze and collect between trials
    # (the next reset freezes again).
    gc.unfreeze()
    gc.collect()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    perf = {
        "index": spec["index"],
        "pid": os.getpid(),
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mb": usage.ru_maxrss / 1024.0,
        "rss_mb": _current_rss_mb(),
    }
    return {"row": row, "perf": perf | extra}


@contextlib.contextmanager
def _alpha_trials() -> Iterator[None]:
    """Make the batch backends run :func:`batch_task` instead of the generic trial.

    ``bullet_cbf.backends`` looks up ``bullet_cbf.batch._task`` when a pool starts
    mapping (local) or a Ray backend is made, and pickles it by its qualified name,
    so workers import this module and run :func:`batch_task`.  Everything else of
    :func:`~bullet_cbf.batch.run_batch` (identity, resume, fsynced rows, failures,
    manifest, perf) is unchanged.  Not thread-safe: one batch at a time per process.
    """
    from bullet_cbf import batch

    saved = batch._task
    batch._task = batch_task
    try:
        yield
    finally:
        batch._task = saved


# -- the table -------------------------------------------------------------------------------


def _stats(values: list[float]) -> dict[str, float | None]:
    """Mean and sample std (ddof = 1) of all values and of the best (smallest) 95 %."""
    v = np.sort(np.asarray(values, dtype=float))
    if v.size == 0:
        return dict.fromkeys(STATS)
    best = v[: max(1, math.floor(BEST_FRACTION * v.size + 1e-9))]

    def sd(x: NDArray) -> float:
        return float(x.std(ddof=1)) if x.size > 1 else 0.0

    return {
        "mse_all_mean": float(v.mean()),
        "mse_all_std": sd(v),
        "mse_best_mean": float(best.mean()),
        "mse_best_std": sd(best),
    }


def table_rows(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Report rows (the four methods, then the two references) and counts.

    The statistics of every row are over the *common* trials: status ok and an
    estimate from each of the four methods.  A reference row uses the common trials
    in which it has an estimate ("no estimate" says how many it lacks).
    """
    ok = [r for r in rows if r.get("status") == "ok"]
    keys = list(METHOD_KEYS.values())
    common = [r for r in ok if all(r.get(f"se.{k}") is not None for k in keys)]
    out = []
    for name, key in [*METHOD_KEYS.items(), *((v, k) for k, v in REFERENCE_KEYS.items())]:
        se = [r[f"se.{key}"] for r in common if r.get(f"se.{key}") is not None]
        row: dict[str, Any] = {
            "method": name,
            "trials": len(se),
            "no_estimate": sum(r.get(f"se.{key}") is None for r in ok),
            "median_se": float(np.median(se)) if se else None,
        }
        row |= _stats(se)
        paper = PAPER.get(name)
        for i, stat in enumerate(STATS):
            row[f"paper_{stat}"] = None if paper is None else paper[i]
            mine = row[stat]
            row[f"rel_{stat}"] = (
                None if paper is None or mine is None else 100.0 * (mine - paper[i]) / paper[i]
            )
        out.append(row)
    counts = {
        "rows": len(rows),
        "failed": len(rows) - len(ok),
        "common": len(common),
        "no_causal_interval": sum(bool(r.get("no_causal_interval")) for r in ok),
        "no_truth_active": sum(r.get("truth_active_samples", 0) == 0 for r in ok),
        "controller_received_alpha": sum(r.get("controller_ticks_with_alpha", 0) > 0 for r in ok),
        "no_estimate": {
            name: sum(r.get(f"se.{key}") is None for r in ok)
            for name, key in [*METHOD_KEYS.items(), *((v, k) for k, v in REFERENCE_KEYS.items())]
        },
    }
    return out, counts


def _columns() -> list[Any]:
    from bullet_cbf.experiments import Column

    heads = {
        "mse_all_mean": "average MSE (all) [1/s²]",
        "mse_all_std": "std MSE (all) [1/s²]",
        "mse_best_mean": "average MSE (best 95 %) [1/s²]",
        "mse_best_std": "std MSE (best 95 %) [1/s²]",
    }
    cols = [Column("method", "method")]
    for stat, head in heads.items():
        cols.append(Column(stat, head, 4, paper=f"paper_{stat}"))
        cols.append(Column(f"rel_{stat}", "rel. err. [%]", 0))
    cols += [Column("trials", "trials"), Column("no_estimate", "no estimate")]
    return cols


def _notes(counts: dict[str, Any], layout: TableLayout, duration: float | None) -> list[str]:
    (a1, b1), (a2, b2) = layout.alpha_range[:2]
    return [
        f"{counts['rows']} trials ({counts['failed']} failed); the statistics are over the "
        f"{counts['common']} trials in which all four methods gave an estimate. "
        f"'no estimate' counts, per method, the trials in which it had no usable data "
        f"(it reports None, never a made-up α): {counts['no_causal_interval']} trials "
        f"had no causal sample, {counts['no_truth_active']} no ground-truth active one.",
        f"MSE: mean over α's two components of (α̂ − α)² [1/s²], one value per trial; "
        f"'best 95 %': the floor(0.95 n) smallest; std: sample std (ddof = 1). Target "
        f"{layout.target}, α ~ U([{a1}, {b1}] × [{a2}, {b2}]) 1/s per trial, h = "
        f"(d² − R²)/R²; the paper's h is in m², so its absolute numbers are not comparable "
        f"with ours, only the ordering of the methods. rel. err. = (ours − paper)/paper.",
        "Roundabout with the paper's motion noise N(0, 1) m/s; "
        + (
            f"{layout.target} cruises at {layout.target_nominal} m/s behind a stop-and-go "
            f"pace car ({layout.pace_slow[0]}–{layout.pace_slow[1]} m/s for "
            f"{layout.pace_slow_time[0]}–{layout.pace_slow_time[1]} s, then "
            f"{layout.pace_fast} m/s, ramped at {layout.pace_ramp} m/s²)"
            if layout.pace is not None
            else "the shipped layout"
        )
        + f"; duration {'the scenario’s' if duration is None else f'{duration} s'}.",
        "Data: the ego's estimates only — RTS-smoothed tracks, forward-difference ḣ, the "
        "CMS mask of the ego's online monitor. Ours w/CMS = Algorithm 2 per pair on causal "
        "samples (pooled D); NBF w/CMS on causal samples; Parametric-CBF and NBF w/o CMS "
        "on every sample.",
        "References (no paper value): the ego's online ᾱ at the end of the run (filtered "
        "estimates), and Algorithm 2 on the ground-truth active mask (the target's own QP "
        "says which rows bind): the error that is left when the selection is perfect.",
        f"The ego's controller had ᾱ (Observation.learned, samples > 0) during "
        f"{counts['controller_received_alpha']} of {counts['rows'] - counts['failed']} trials.",
    ]


def reproduce_alpha_table(
    out: Path,
    trials: int = 200,
    seed: int = 0,
    workers: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    duration: float | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    figures: bool = True,
) -> dict[str, Path]:
    """Run (or resume) the trials into ``out/trials`` and write ``out/alpha_table.*``."""
    from bullet_cbf import scenario
    from bullet_cbf.batch import BatchError, git_commit, run_batch
    from bullet_cbf.experiments import write_table
    from bullet_cbf.output import versions

    out = Path(out)
    try:
        base = table_scenario()
    except scenario.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    with _alpha_trials():
        res = run_batch(
            base,
            trials,
            out / "trials",
            seed=seed,
            duration=duration,
            workers=workers,
            backend=backend,
            ray_address=ray_address,
            retry_failed=retry_failed,
            progress=progress,
        )
    rows = [r for r in res.rows if r["index"] < trials]
    report, counts = table_rows(rows)
    meta = {
        "experiment": "alpha-table",
        "trials": trials,
        "seed": seed,
        "duration": duration,
        "layout": asdict(LAYOUT),
        "counts": counts,
        "median_se": {r["method"]: r["median_se"] for r in report},
        "scenario_sha256": base.sha256,
        "versions": versions(),
        "git": git_commit(),
    }
    title = f"α estimation accuracy (paper Table I): {trials} roundabout trials, seed {seed}"
    paths = write_table(
        out, "alpha_table", title, _columns(), report, _notes(counts, LAYOUT, duration), meta
    )
    if figures:
        pick = representative_trial(rows)
        if pick is not None:
            figure_paths = trial_figures(out, pick, out / "figures")
            paths |= {f"figure_{k}": p for k, p in enumerate(figure_paths)}
    return paths


def representative_trial(rows: list[dict[str, Any]]) -> int | None:
    """The trial whose Ours w/CMS squared error is the median one (None if none has one)."""
    ok = [r for r in rows if r.get("status") == "ok" and r.get("se.ours_cms") is not None]
    if not ok:
        return None
    ok.sort(key=lambda r: (r["se.ours_cms"], r["index"]))
    return int(ok[(len(ok) - 1) // 2]["index"])


def timing_share(folder: Path) -> dict[str, float] | None:
    """Share of the tick spent in learning, from ``folder/perf.json`` (this run's trials)."""
    path = Path(folder) / "perf.json"
    if not path.exists():
        return None
    perf = [p for p in json.loads(path.read_text())["trials"] if p.get("tick_s")]
    if not perf:
        return None
    share = [p["learning_s"] / p["tick_s"] for p in perf]
    ticks = sum(p["ticks"] for p in perf)
    return {
        "trials": len(perf),
        "learning_share_mean": float(np.mean(share)),
        "learning_ms_per_tick": 1e3 * sum(p["learning_s"] for p in perf) / ticks,
        "tick_ms": 1e3 * sum(p["tick_s"] for p in perf) / ticks,
    }


# -- figures ---------------------------------------------------------------------------------

DPI = 150
H_MAX = 4.0
"""Fig. 2a shows samples with h ≤ H_MAX (d ≤ √(1 + H_MAX)·R ≈ 13 m at R = 6 m) [-]."""


def _trial_from_folder(folder: Path, index: int) -> tuple[Any, int, float | None]:
    """The base scenario, trial seed and duration of trial ``index`` of a batch folder."""
    from bullet_cbf.batch import trial_seed

    folder = Path(folder)
    if (folder / "trials" / "manifest.json").exists():
        folder = folder / "trials"
    manifest_path = folder / "manifest.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{folder}: no manifest.json (not an alpha-table folder)")
    manifest = json.loads(manifest_path.read_text())
    ident = manifest["identity"]
    base = _load_text((folder / "scenario.toml").read_text(), manifest["scenario_source"])
    return base, trial_seed(ident["seed"], index), ident["duration"]


def trial_figures(
    folder: Path | None,
    index: int,
    out: Path,
    seed: int | None = None,
    duration: float | None = None,
) -> list[Path]:
    """Re-run one trial (of a reproduce/trials folder, or a fresh one with ``seed``) and
    write Fig. 2a (``alpha_plane_<tag>.png``), Fig. 2b (``alpha_time_<tag>.png``) and the
    per-tick log ``alpha_trace_<tag>.csv`` into ``out``."""
    if folder is not None:
        base, seed, duration = _trial_from_folder(folder, index)
        tag = f"trial{index}"
    else:
        base, tag = table_scenario(), f"seed{seed}"
    res = run_trial(base, int(seed), duration)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    title = f"trial {index}, seed {seed}" if folder is not None else f"seed {seed}"
    return [
        plot_plane(res, out / f"alpha_plane_{tag}.png", title),
        plot_alpha_time(res, out / f"alpha_time_{tag}.png", title),
        write_trace(res, out / f"alpha_trace_{tag}.csv"),
    ]


def write_trace(res: TrialResult, path: Path) -> Path:
    """Per tick: the CMS flags, the learner's published ᾱ and what the ego's controller
    received and used for the target (the log that shows ᾱ reaching the controller)."""
    import csv
    import io

    from bullet_cbf.output import write_atomic

    rec = res.recorder
    pub = {rec.tick_of(p["t"]): p for p in rec.published}
    neighbours = list(res.series)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    q = len(res.alpha_true)
    w.writerow(
        ["t", "causal_neighbours", "truth_active_neighbours"]
        + [f"published_alpha_{i}" for i in range(q)]
        + ["published_samples", "controller_samples"]
        + [f"controller_alpha_{i}" for i in range(q)]
        + [f"controller_used_alpha_{i}" for i in range(q)]
    )

    def cells(a: list[float] | None) -> list[str]:
        return [""] * q if a is None else [f"{x:.6g}" for x in a]

    for c in rec.controller:
        k = rec.tick_of(c["t"])
        # what the learner published after tick k−1 is what the controller got at k
        p = pub.get(k - 1, {"alpha": None, "samples": 0})
        causal = [
            n for n in neighbours if k < len(res.series[n]["causal"]) and res.series[n]["causal"][k]
        ]
        truth = [
            n for n in neighbours if k < len(res.series[n]["truth"]) and res.series[n]["truth"][k]
        ]
        w.writerow(
            [
                f"{c['t']:.2f}",
                ";".join(causal),
                ";".join(truth),
                *cells(p["alpha"] if p["samples"] else None),
                p["samples"],
                c["samples"],
                *cells(c["alpha"] if c["samples"] else None),
                *cells(c["used"]),
            ]
        )
    write_atomic(path, buf.getvalue())
    return path


def _style() -> dict[str, Any]:
    return {
        "font.size": 9,
        "axes.titlesize": 10,
        "axes.labelsize": 9,
        "legend.fontsize": 8,
        "axes.grid": True,
        "grid.alpha": 0.3,
        "savefig.bbox": "tight",
    }


def plot_plane(res: TrialResult, path: Path, title: str = "") -> Path:
    """Fig. 2a: the learned hyperplane ḣ = −ᾱ·H in (H₁, H₂, ḣ) = (h, h³, ḣ) with the
    CMS-selected samples (the others faint), the true plane as a wireframe, and the
    learned plane seen edge-on (ḣ against −ᾱ·H: on the plane ⇔ on the diagonal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.concatenate([s["h"] for s in res.series.values()])
    hd = np.concatenate([s["h_dot"] for s in res.series.values()])
    sel = np.concatenate([s["causal"] for s in res.series.values()])
    keep = np.isfinite(h) & np.isfinite(hd) & (h <= H_MAX)
    h, hd, sel = h[keep], hd[keep], sel[keep]
    H = basis(h, len(res.alpha_true))
    alpha = res.estimates.get("ours_cms")
    truth = res.alpha_true
    zlo = min(float(np.percentile(hd, 1)), -1.0) if hd.size else -3.0
    zhi = max(float(np.percentile(hd, 99)), 1.0) if hd.size else 3.0
    with plt.rc_context(_style()):
        fig = plt.figure(figsize=(11.0, 4.6))
        ax = fig.add_axes((0.0, 0.02, 0.48, 0.86), projection="3d")
        ax.scatter(
            H[~sel, 0],
            H[~sel, 1],
            hd[~sel],
            s=3,
            c="0.55",
            alpha=0.15,
            label="not selected",
            depthshade=False,
        )
        ax.scatter(
            H[sel, 0],
            H[sel, 1],
            hd[sel],
            s=7,
            c="#d8401f",
            alpha=0.85,
            label="CMS-selected",
            depthshade=False,
        )
        g = np.linspace(max(float(h.min()), 0.0) if h.size else 0.0, H_MAX, 25)
        G1 = np.repeat(g[None, :], g.size, axis=0)
        G2 = np.repeat((g**3)[:, None], g.size, axis=1)  # any (h₁, h₂³) pair: the H plane

        def plane(a: NDArray) -> NDArray:
            z = -(a[0] * G1 + a[1] * G2)
            return np.where((z >= zlo) & (z <= zhi), z, np.nan)  # no surface outside the box

        if alpha is not None:
            ax.plot_surface(G1, G2, plane(alpha), color="#1f4fd8", alpha=0.25, lw=0)
            ax.plot(
                [],
                [],
                color="#1f4fd8",
                lw=5,
                alpha=0.4,
                label=r"learned: $\dot h = -\bar\alpha\cdot H$",
            )
        ax.set_zlim(zlo, zhi)
        ax.set_xlabel(r"$H_1 = h$ [-]")
        ax.set_ylabel(r"$H_2 = h^3$ [-]")
        ax.set_zlabel(r"$\dot h$ [1/s]")
        ax.view_init(elev=16, azim=-62)
        ax.legend(loc="upper left", fontsize=7)
        a_txt = "none" if alpha is None else f"[{alpha[0]:.3f}, {alpha[1]:.3f}]"
        ax.set_title(rf"$\bar\alpha$ = {a_txt}, $\alpha$ = [{truth[0]:.3f}, {truth[1]:.3f}] 1/s")

        ax2 = fig.add_axes((0.57, 0.12, 0.42, 0.74))
        ref = alpha if alpha is not None else truth
        x = -(H @ ref)
        ax2.scatter(x[~sel], hd[~sel], s=3, c="0.55", alpha=0.25, label="not selected")
        ax2.scatter(x[sel], hd[sel], s=7, c="#d8401f", alpha=0.85, label="CMS-selected")
        lo = min(float(x.min()) if x.size else -1.0, zlo)
        ax2.plot([lo, zhi], [lo, zhi], color="#1f4fd8", lw=1.5, label="the learned plane, edge-on")
        ax2.set_xlabel(
            (
                r"$-\bar\alpha\cdot H$"
                if alpha is not None
                else r"$-\alpha\cdot H$ (no $\bar\alpha$)"
            )
            + " [1/s]"
        )
        ax2.set_ylabel(r"$\dot h$ [1/s]")
        ax2.set_ylim(zlo, zhi)
        ax2.set_title(
            r"edge-on: above the line the constraint is slack ($\dot h > -\bar\alpha\cdot H$)"
        )
        ax2.legend(loc="upper left")
        fig.suptitle(
            f"Fig. 2a — learned constraint hyperplane ({title}; all pairs of "
            f"{res.row['target']}, samples with h ≤ {H_MAX:g})"
        )
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
    return path


def _shade(ax: Any, t: NDArray, mask: NDArray, **kw: Any) -> None:
    m = np.asarray(mask, dtype=int)
    edges = np.diff(np.concatenate([[0], m, [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    dt = t[1] - t[0] if t.size > 1 else 0.05
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        ax.axvspan(t[a], t[b - 1] + dt, **(kw if k == 0 else {**kw, "label": None}))


def plot_alpha_time(res: TrialResult, path: Path, title: str = "") -> Path:
    """Fig. 2b: the ego's online ᾱ over time per component, the causal intervals shaded
    (any neighbour of the target), the ground-truth active ticks marked, true α dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = res.recorder
    t = np.array([p["t"] for p in rec.published])
    q = len(res.alpha_true)
    a = np.full((t.size, q), np.nan)
    for i, p in enumerate(rec.published):
        if p["samples"] > 0:
            a[i] = p["alpha"]
    n = t.size
    causal = np.zeros(n, bool)
    truth = np.zeros(n, bool)
    for s in res.series.values():
        causal |= s["causal"][:n]
        truth |= s["truth"][:n]
    offline = res.estimates.get("ours_cms")
    with plt.rc_context(_style()):
        fig, axes = plt.subplots(q, 1, figsize=(7.5, 2.1 * q + 1.2), sharex=True)
        axes = np.atleast_1d(axes)
        for i, ax in enumerate(axes):
            values = [res.alpha_true[i], *a[np.isfinite(a[:, i]), i]]
            if offline is not None:
                values.append(offline[i])
            top, bottom = max(values), min(values)
            pad = 0.15 * (top - bottom) + 0.05 * max(abs(top), 1e-3)
            lo, hi = bottom - 2 * pad, top + pad
            _shade(ax, t, causal, color="#f2b134", alpha=0.3, lw=0, label="CMS causal (any pair)")
            ax.plot(
                t,
                a[:, i],
                color="#1f4fd8",
                lw=1.6,
                label=r"$\bar\alpha$ online (published each tick)",
            )
            ax.axhline(res.alpha_true[i], color="k", ls="--", lw=1.0, label=r"true $\alpha$")
            if offline is not None:
                ax.axhline(
                    offline[i],
                    color="#d8401f",
                    ls=":",
                    lw=1.3,
                    label="Ours w/CMS after the run (smoothed tracks)",
                )
            tt = t[truth]
            ax.plot(
                tt,
                np.full(tt.size, lo + 0.6 * pad),
                "|",
                color="#2a9d3c",
                ms=5,
                label="ground-truth active (scoring only)",
            )
            ax.set_ylim(lo, hi)
            ax.set_xlim(0.0, t[-1] + (t[1] - t[0] if t.size > 1 else 0.05))
            ax.set_ylabel(rf"$\alpha_{i + 1}$ [1/s]")
        axes[-1].set_xlabel("t [s]")
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(
            handles,
            labels,
            loc="lower center",
            ncol=3,
            fontsize=7,
            frameon=False,
            bbox_to_anchor=(0.5, 0.0),
        )
        fig.suptitle(
            "Fig. 2b — the ego's "
            + r"$\bar\alpha$"
            + f" of {res.row['target']} over time ({title})"
        )
        fig.subplots_adjust(bottom=0.19, hspace=0.15)
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
    return path


# -- python -m bullet_cbf.alpha_table figures ... ---------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bullet_cbf.alpha_table",
        description="Fig. 2a/2b of alpha-table trials (each is re-run: same seed, same data).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    fig = sub.add_parser("figures", help="Fig. 2a and 2b of trials of a reproduce folder")
    fig.add_argument(
        "folders", nargs="*", type=Path, help="reproduce alpha-table OUT folders (or OUT/trials)"
    )
    fig.add_argument(
        "--trial",
        type=int,
        action="append",
        help="trial index (repeatable; default: the trial with the median Ours w/CMS error)",
    )
    fig.add_argument(
        "--seed",
        type=int,
        action="append",
        help="a fresh trial with this seed (no folder needed; repeatable)",
    )
    fig.add_argument("--duration", type=float, help="with --seed: simulated time [s]")
    fig.add_argument("--out", type=Path, help="where to write (default: FOLDER/figures)")
    args = parser.parse_args(argv)
    if not args.folders and not args.seed:
        parser.error("give a folder or --seed")
    written: list[Path] = []
    try:
        for folder in args.folders:
            from bullet_cbf.store import read_rows

            sub_folder = folder / "trials" if (folder / "trials").exists() else folder
            picks = args.trial or [representative_trial(read_rows(sub_folder))]
            for index in picks:
                if index is None:
                    raise FileNotFoundError(f"{folder}: no trial with an Ours w/CMS estimate")
                written += trial_figures(folder, index, args.out or folder / "figures")
        for seed in args.seed or []:
            out = args.out or Path("runs") / "alpha-figures"
            written += trial_figures(None, 0, out, seed=seed, duration=args.duration)
    except (FileNotFoundError, ValueError) as exc:
        print(f"alpha_table: error: {exc}", file=sys.stderr)
        return 2
    for p in written:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
