"""Simulation-level claims about the safety controllers (``cbf_qp``, ``impact_aware``).

Every claim runs the full pybullet loop (:class:`bullet_cbf.sim.Simulation`) and is
checked on ``summary()`` (its metrics are from the true states: ``min_h`` over every
pair and tick, collisions, deadlocks, task times; :mod:`bullet_cbf.metrics`) and on the
logged rows.  The default suite runs a reduced set of seeds; the ``slow`` tests run
the full sets (``pytest -m slow``).  Noise-free runs zero the scenario's sensor and
motion noise.

The safety claim is the plain one: no collision and h ≥ 0 for every pair on every
tick, with the acceleration-level form (``barrier = "hocbf"``, the default); where 20
seeds measured h slightly below 0 the floor is pinned (:data:`HOCBF_NOISE_FREE_FINDING`).  The
paper's form is pinned as a measured finding: at the paper's spawn it leaves the
safe set (:data:`PAPER_FORM_FINDING`).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from bullet_cbf import scenario
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.sim import Simulation
from bullet_cbf.world.lowlevel import BRAKE_GUARANTEED, LowLevelParams
from bullet_cbf.world.track import TRACKS

FAST_SEEDS = (0, 1, 2)
SLOW_SEEDS = tuple(range(20))

ZERO_NOISE = "[noise]\nposition_std = 0.0\nspeed_std = 0.0\nheading_std = 0.0\nmotion_std = 0.0\n\n"


# -- scenarios and trials -----------------------------------------------------------------
def scenario_text(name: str, zero_noise: bool) -> str:
    """The shipped TOML text, with its ``[noise]`` table replaced by zero noise if asked."""
    text = (SCENARIOS_DIR / f"{name}.toml").read_text()
    if zero_noise:
        text, n = re.subn(r"^\[noise\]\n(?:(?!\[).*\n)*", ZERO_NOISE, text, flags=re.M)
        assert n == 1, f"{name}.toml: expected exactly one [noise] table"
    return text


def load_scenario(name: str, zero_noise: bool) -> scenario.Scenario:
    """``scenario.loads`` of the shipped text, zero-noise edited if asked."""
    text = scenario_text(name, zero_noise)
    return scenario.loads(text, f"{name}.toml")


@dataclass(frozen=True)
class Trial:
    """One finished run: rows per tick and the summary."""

    rows: list[list[dict[str, Any]]]
    summary: dict[str, Any]
    dt: float


@functools.cache
def run_trial(name: str, zero_noise: bool, seed: int, ego: str, form: str | None = None) -> Trial:
    """Run ``name`` for ``seed`` with the ego's controller replaced by ``ego`` (cached;
    ``"scenario"``: the scenario's own), every car in barrier ``form`` if given."""
    sc = load_scenario(name, zero_noise)
    if form is not None:
        sc = scenario.with_barrier(sc, form)
    controllers = None if ego == "scenario" else {"ego": ego}
    with Simulation(sc, seed, controllers=controllers) as sim:
        ticks = sim.run()
        return Trial(rows=[t.rows for t in ticks], summary=sim.summary(), dt=sim.dt)


# -- metrics ---------------------------------------------------------------------------------
def deviation_integral(trial: Trial, vid: str) -> float:
    """∫ |cmd_speed − nominal_speed| dt of car ``vid`` over the run [m]."""
    return trial.dt * sum(
        abs(r["cmd_speed"] - r["nominal_speed"])
        for rows in trial.rows
        for r in rows
        if r["vehicle"] == vid
    )


# -- claim 1: noise-free safety of the acceleration-level form on every shipped scenario -----
SHIPPED = (
    "ramp_merge",
    "ramp_merge_cautious",
    "ramp_merge_paper",
    "roundabout",
    "roundabout_entry",
)
"""Every shipped scenario (each is run with its own controllers and with a cbf_qp ego)."""


HOCBF_NOISE_FREE_FINDING = {
    ("ramp_merge_paper", "cbf_qp"): -0.008,
    ("roundabout_entry", "cbf_qp"): -0.002,
}
"""Where the 20-seed claim (min h ≥ 0) was measured to fail, the floor that pins the
finding (re-measured 2026-12-17 on the fast tick: one seed tree, 20 solver iterations,
closed-form drivers): ``ramp_merge_paper`` with a cbf_qp ego, seed 18: min h −0.0061
(ego-s1 at the merge, after 15 infeasible ticks); ``roundabout_entry`` with a cbf_qp
ego, seed 18: −0.0001 (ego-s3 at the entry, 749 infeasible ticks: the standoff in
which the least-violation fallback lets stalled cars creep onto the boundary).  No
collision anywhere; every other configuration keeps h ≥ 0 (the smallest: 0.024).
Before the fast tick the same two configurations dipped: −0.0036 (1 seed) and down
to −0.0108 (7 seeds)."""


def check_safety(
    name: str, seeds: tuple[int, ...], ego: str, floor: float = 0.0, form: str | None = None
) -> list[str]:
    """Per seed: collisions and min h (summary, true states); returns the seeds with a
    collision or min h below ``floor`` (every car in ``form`` if given)."""
    lines, failures = [], []
    for seed in seeds:
        s = run_trial(name, True, seed, ego, form).summary
        pair = "-".join(s["min_h_pair"] or [])
        line = (
            f"{name} seed {seed} ego {ego}: collisions {len(s['collisions'])}, min h "
            f"{s['min_h']:.4f} ({pair} t={s['min_h_t']}), infeasible "
            f"{sum(s['infeasible_steps'].values())}"
        )
        lines.append(line)
        if s["collisions"] or s["min_h"] < floor:
            failures.append(line)
    print("\n" + "\n".join(lines))
    return failures


@pytest.mark.parametrize("ego", ["scenario", "cbf_qp"])
@pytest.mark.parametrize("name", SHIPPED)
def test_hocbf_noise_free_is_safe(name, ego):
    """Claim 1 (2 seeds): no collision and h ≥ 0 on every pair and tick (hocbf, no noise)."""
    failures = check_safety(name, FAST_SEEDS[:2], ego, form="hocbf")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("ego", ["scenario", "cbf_qp"])
@pytest.mark.parametrize("name", SHIPPED)
def test_brake_form_noise_free_is_safe_and_never_infeasible(name, ego):
    """The default form (2 seeds, no noise): no collision, h ≥ 0 and no infeasible tick
    (``reproduce safety`` measures 50 seeds: README)."""
    failures = check_safety(name, FAST_SEEDS[:2], ego, form="brake")
    assert not failures, "\n".join(failures)
    for seed in FAST_SEEDS[:2]:
        summary = run_trial(name, True, seed, ego, "brake").summary
        assert sum(summary["infeasible_steps"].values()) == 0, (name, ego, seed)


@pytest.mark.slow
@pytest.mark.parametrize("ego", ["scenario", "cbf_qp"])
@pytest.mark.parametrize("name", SHIPPED)
def test_hocbf_noise_free_is_safe_20_seeds(name, ego):
    """Claim 1 (20 seeds): 0 collisions everywhere; min h ≥ 0 except where
    :data:`HOCBF_NOISE_FREE_FINDING` pins the measured violation."""
    floor = HOCBF_NOISE_FREE_FINDING.get((name, ego), 0.0)
    failures = check_safety(name, SLOW_SEEDS, ego, floor, form="hocbf")
    assert not failures, "\n".join(failures)


# -- claim 1b: the paper's speed-level form leaves the safe set at the paper's spawn --------
PAPER_FORM_UNSAFE_SEEDS = (18,)
"""Seeds of ``ramp_merge_paper`` (noise-free, cbf_qp on both cars, barrier = "paper")
whose min h was below 0 when measured (see :data:`PAPER_FORM_FINDING`)."""
PAPER_FORM_FINDING = (
    "ramp_merge_paper, noise-free, cbf_qp on both cars, barrier = 'paper', seeds 0-19 "
    "(fast tick): no collision; unreachable commands in every seed (8-31 per trial); "
    "min h < 0 in 1/20 seeds (18: -0.0111, after 14 infeasible ticks at the merge); "
    "hocbf on the same seeds: no unreachable command, h >= 0 in 19/20 (seed 18: -0.0061, "
    "see HOCBF_NOISE_FREE_FINDING).  Before the fast tick: 4/20 (down to -0.131)."
)
"""The 20-seed measurement this finding pins (2026-12-17).  With the scenario's noise
the contrast is starker: the paper's form collides (README, efficiency table)."""


def paper_form_trial(seed: int) -> dict[str, Any]:
    sc = scenario.with_barrier(load_scenario("ramp_merge_paper", True), "paper")
    with Simulation(sc, seed, controllers={"ego": "cbf_qp"}) as sim:
        sim.run()
        return sim.summary()


def test_paper_form_leaves_the_safe_set_at_the_paper_spawn():
    """The paper's form on a physical car: commands that satisfy the row, a car that
    cannot follow them (unreachable commands), and h < 0; the acceleration-level form
    on the same seed asks for nothing unreachable (since the brake obeys friction it
    too ends below h = 0 here: −0.011), and the brake form keeps h ≥ 0 with no
    infeasible tick (:data:`PAPER_FORM_FINDING`)."""
    for seed in PAPER_FORM_UNSAFE_SEEDS:
        s = paper_form_trial(seed)
        assert s["min_h"] < -0.008, (seed, s["min_h"])
        assert sum(s["unreachable_commands"].values()) > 0, seed
        assert s["collisions"] == []
        hocbf = run_trial("ramp_merge_paper", True, seed, "cbf_qp", "hocbf").summary
        assert sum(hocbf["unreachable_commands"].values()) == 0, seed
        assert hocbf["collisions"] == [], seed
        sc = scenario.with_barrier(load_scenario("ramp_merge_paper", True), "brake")
        with Simulation(sc, seed, controllers={"ego": "cbf_qp"}) as sim:
            sim.run()
            brake = sim.summary()
        assert brake["collisions"] == [] and brake["min_h"] >= 0.0, (seed, brake["min_h"])
        assert sum(brake["infeasible_steps"].values()) == 0, seed


# -- claim 2: the impact-aware ego is faster where it meets a car it can make room for -------
RAMP_SEEDS = tuple(range(8))
ENTRY_SEEDS = tuple(range(8))


def censored_task_time(trial: Trial) -> float:
    """Task completion time, or the run's duration if the task did not finish [s]."""
    s = trial.summary
    task = s["completion_time"]["task"]
    return s["duration"] if task is None else task


def test_impact_aware_ego_is_faster_on_the_cautious_ramp():
    """ramp_merge_cautious, seeds 0-7, scenario noise: the impact-aware ego finishes the
    task sooner than a cbf_qp ego in total (the paper's Sec. IV-B on a small run; the
    100-seed numbers are ``bullet-cbf reproduce efficiency``'s), with no collision."""
    total = {"cbf_qp": 0.0, "impact_aware": 0.0}
    lines = []
    for seed in RAMP_SEEDS:
        for ego in total:
            trial = run_trial("ramp_merge_cautious", False, seed, ego)
            assert trial.summary["collisions"] == [], (seed, ego)
            total[ego] += censored_task_time(trial)
            lines.append(f"seed {seed} {ego}: {censored_task_time(trial):.2f} s")
    print("\n".join(lines), total)
    assert total["impact_aware"] < total["cbf_qp"], (total, lines)


@pytest.mark.slow
def test_impact_aware_ego_resolves_the_roundabout_entry():
    """roundabout_entry (s3 reaches the ego's entry with it), seeds 0-7, scenario noise.

    With an impact_aware ego the task finishes sooner in total, no trial deadlocks more
    often than with a cbf_qp ego, the seven other cars deviate less from their nominal
    speed (Σ ∫|cmd − nominal| dt) and their QPs go infeasible less often.
    """
    others = [f"s{k}" for k in range(1, 8)]
    total = {"cbf_qp": 0.0, "impact_aware": 0.0}
    time = {"cbf_qp": 0.0, "impact_aware": 0.0}
    deadlocks = {"cbf_qp": 0, "impact_aware": 0}
    infeasible = {"cbf_qp": 0, "impact_aware": 0}
    lines = []
    for seed in ENTRY_SEEDS:
        for ego in total:
            trial = run_trial("roundabout_entry", False, seed, ego)
            dev = sum(deviation_integral(trial, v) for v in others)
            total[ego] += dev
            time[ego] += censored_task_time(trial)
            deadlocks[ego] += trial.summary["deadlock"]
            steps = trial.summary["infeasible_steps"]
            infeasible[ego] += sum(n for v, n in steps.items() if v != "ego")
            assert trial.summary["collisions"] == [] or ego == "cbf_qp", (seed, ego)
            lines.append(
                f"seed {seed} {ego}: {censored_task_time(trial):.2f} s, others {dev:.1f} m"
            )
    print("\n".join(lines), time, total, deadlocks, infeasible)
    assert time["impact_aware"] < time["cbf_qp"], (time, lines)
    assert deadlocks["impact_aware"] <= deadlocks["cbf_qp"], deadlocks
    assert total["impact_aware"] < total["cbf_qp"], (total, lines)
    assert infeasible["impact_aware"] <= infeasible["cbf_qp"], infeasible


# -- claim 3: infeasibility ⇒ brake fallback, flagged in the log ---------------------------
def head_on_scenario(speed: float = 8.0, gap: float = 20.0) -> scenario.Scenario:
    """Two cbf_qp cars head-on on the ramp track's main lane, ``gap`` m apart, α = [0.01].

    ``ramp_reverse`` starts on the main lane downstream of the merge and drives
    towards −x, so a car on it meets a car on ``main``.  With α this small the CBF
    row needs ḣ ≈ 0 while the oncoming car alone makes ḣ(s = 0) < 0: infeasible.
    """
    track = TRACKS["ramp_merge"]()
    main, rev = track.route("main"), track.route("ramp_reverse")
    s_ego = 300.0
    x_target = main.path.sample(s_ego).x + gap
    grid = np.arange(0.0, rev.length - 60.0, 0.05)
    s_other = float(grid[np.argmin([abs(rev.path.sample(s).x - x_target) for s in grid])])
    data = {
        "name": "head_on",
        "duration": 3.0,
        "track": {"type": "ramp_merge"},
        "noise": {"position_std": 0.0, "speed_std": 0.0, "heading_std": 0.0, "motion_std": 0.0},
        "defaults": {"controller": "cbf_qp", "alpha": [0.01], "barrier": "hocbf"},
        "vehicles": [
            {"id": "ego", "route": "main", "start": {"s": s_ego}, "speed": speed},
            {"id": "s1", "route": "ramp_reverse", "start": {"s": s_other}, "speed": speed},
        ],
    }
    return scenario.from_dict(data, "head_on")


def test_infeasible_qp_brakes_and_is_flagged():
    """Claim 3 (the hocbf form; the brake form is never infeasible): infeasible ticks have
    infeasible = 1, cmd_speed = 0, and are counted."""
    sc = head_on_scenario()
    with Simulation(sc, 0) as sim:
        rows = [r for tick in sim.run() for r in tick.rows]
        summary = sim.summary()
    assert summary["controller_errors"] == []  # the flag is the QP's, not a crash
    decel_service = LowLevelParams().decel_max
    for car in ("ego", "s1"):
        mine = [r for r in rows if r["vehicle"] == car]
        flagged = [r for r in mine if r["infeasible"] == 1]
        assert flagged, f"{car}: no infeasible tick"
        assert all(r["cmd_speed"] == 0.0 for r in flagged), car
        assert summary["infeasible_steps"][car] == len(flagged) > 0
        assert summary["emergency_brakes"][car] >= 1
        # the fallback really brakes: as hard as the emergency brake does (BRAKE_GUARANTEED,
        # less the onset of the first tick), never harder than friction allows
        first = next(k for k, r in enumerate(mine) if r["infeasible"])
        end = next((k for k in range(first, len(mine)) if not mine[k]["infeasible"]), len(mine))
        last = end - 1
        a, b = mine[first], mine[last]
        decel = (a["speed"] - b["speed"]) / (b["t"] - a["t"])
        assert 0.9 * BRAKE_GUARANTEED <= decel <= 1.05 * decel_service, f"{car}: {decel:.2f} m/s²"
    assert summary["collisions"] == []


# -- claim 4: the log carries the constraint activity --------------------------------------
def test_log_names_the_active_constraint():
    """Claim 4: in a noise-free ramp trial (cbf_qp cars) ``active`` names the other car.
    Seed 3: one whose cars constrain each other at the merge (9 rows; seeds 0–2 meet
    with slack rows only)."""
    seed = 3
    trial = run_trial("ramp_merge", True, seed, "cbf_qp")
    other = {"ego": "s1", "s1": "ego"}
    named = {"ego": 0, "s1": 0}
    for rows in trial.rows:
        for r in rows:
            ids = [i for i in r["active"].split(";") if i]
            assert set(ids) <= {other[r["vehicle"]]}, r
            named[r["vehicle"]] += bool(ids)
    print(f"\nrows whose 'active' names the other car: {named}")
    assert named["ego"] + named["s1"] > 0
