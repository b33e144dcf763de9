"""Simulation-level claims about the safety controllers (``cbf_qp``, ``impact_aware``).

Every claim runs the full pybullet loop (:class:`bullet_cbf.sim.Simulation`) and is
checked on the logged rows (true x, y, speed and the commanded speed) and on
``summary()``.  The default suite runs a reduced set of seeds; the ``slow`` tests
run the full sets (``pytest -m slow``).

Barrier.  h_jk = (d_jk² − R²)/R² from the rows' true positions, R the scenario's
default safety radius (5 m), over every pair and every tick (:mod:`bullet_cbf.cbf`).

Tolerance ε of claim 1 (input-to-state safety).  The CBF-QP guarantees
ḣ_jk + κ_j(h_jk) ≥ 0 for the *commanded* velocity s_j·t_j of car j (noise-free,
so the other car's velocity in the row is its true one).  The physical car lags
its command through the low-level speed loop, so the true rate is
ḣ_jk = (commanded rate) + 2 (p_j − p_k)·(v_j − s_j t_j)/R², and where h ≤ 0
(|p_j − p_k| ≤ R) the extra term is at least −2 e/R, e = |speed − cmd_speed|.
With ḣ ≥ −κ(h) − 2e/R and κ odd and increasing, h cannot go below −ε with
κ_w(ε) = 2 ē/R (comparison lemma), where

* ē = the largest |speed − cmd_speed| measured on the rows of the two cars of a
  pair while that pair is near the boundary (h ≤ ``NEAR_BAND`` = 1, i.e. centre
  distance ≤ √2 R): only the lag there can push h below 0; no such tick ⇒ ē = 0;
* κ_w = the weakest class-K term of the scenario (component-wise minimum of the
  cars' α), which makes ε the largest of the per-car bounds (lenient).

Because h ≥ −1 identically, ε ≥ 1 bounds nothing: then the claim holds only if h
never went below 0 (a bound that cannot fail is not a test).  Heading/tangent
misalignment and the 20 Hz zero-order hold are not in ε.  The lemma also needs
h ≥ 0 at spawn and a feasible QP on every tick; neither is excused (they are what
the scenario must provide), but both are reported (``h at spawn``, ``infeasible``).

The per-seed figures are printed (``pytest -s``) and are in every failure message;
the reasons of the strict xfails quote the figures measured when they were written.
"""

from __future__ import annotations

import functools
import itertools
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from bullet_cbf import scenario
from bullet_cbf.cbf import DEFAULT_Q, kappa
from bullet_cbf.lowlevel import LowLevelParams
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.qp import padded_alpha
from bullet_cbf.sim import Simulation
from bullet_cbf.track import TRACKS

NEAR_BAND = 1.0
"""Pairs with h ≤ NEAR_BAND (centre distance ≤ √2 R) count as near the boundary [-]."""

FAST_SEEDS = (0, 1, 2)
SLOW_SEEDS = tuple(range(20))
FAST_DEVIATION_SEEDS = tuple(range(10))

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
    """One finished run: rows per tick, the summary, and what the metrics need."""

    rows: list[list[dict[str, Any]]]
    summary: dict[str, Any]
    dt: float
    radius: float
    weakest_alpha: np.ndarray
    start_h: float
    """Smallest pairwise h at spawn [-]."""


def _min_pair_h(pos: dict[str, tuple[float, float]], radius: float) -> float:
    r2 = radius * radius
    return min(
        ((pos[a][0] - pos[b][0]) ** 2 + (pos[a][1] - pos[b][1]) ** 2 - r2) / r2
        for a, b in itertools.combinations(pos, 2)
    )


@functools.cache
def run_trial(name: str, zero_noise: bool, seed: int, ego: str) -> Trial:
    """Run ``name`` for ``seed`` with the ego's controller replaced by ``ego`` (cached;
    ``"scenario"``: the scenario's own)."""
    sc = load_scenario(name, zero_noise)
    alphas = [padded_alpha(sc.resolve(v, "alpha"), DEFAULT_Q) for v in sc.spec.vehicles]
    controllers = None if ego == "scenario" else {"ego": ego}
    with Simulation(sc, seed, controllers=controllers) as sim:
        start = {k: (a.state.x, a.state.y) for k, a in sim.agents.items()}
        ticks = sim.run()
        summary = sim.summary()
        dt = sim.dt
    radius = float(sc.spec.defaults.safety_radius)
    return Trial(
        rows=[t.rows for t in ticks],
        summary=summary,
        dt=dt,
        radius=radius,
        weakest_alpha=np.min(alphas, axis=0),
        start_h=_min_pair_h(start, radius),
    )


# -- metrics ---------------------------------------------------------------------------------
def pair_barriers(trial: Trial):
    """Yield (t, row_a, row_b, h_ab) for every pair on every tick (true positions)."""
    r2 = trial.radius**2
    for rows in trial.rows:
        for ra, rb in itertools.combinations(rows, 2):
            d2 = (ra["x"] - rb["x"]) ** 2 + (ra["y"] - rb["y"]) ** 2
            yield ra["t"], ra, rb, (d2 - r2) / r2


def min_barrier(trial: Trial) -> tuple[float, str]:
    """min over the run of h_jk, and where it happened."""
    t, ra, rb, h = min(pair_barriers(trial), key=lambda x: x[3])
    return h, f"{ra['vehicle']}-{rb['vehicle']} t={t:.2f}"


def near_boundary_lag(trial: Trial) -> float:
    """ē: max |speed − cmd_speed| of the cars of pairs with h ≤ NEAR_BAND [m/s]."""
    lag = 0.0
    for _, ra, rb, h in pair_barriers(trial):
        if h <= NEAR_BAND:
            for r in (ra, rb):
                lag = max(lag, abs(r["speed"] - r["cmd_speed"]))
    return lag


def max_lag(trial: Trial) -> float:
    """max |speed − cmd_speed| over every row of the run [m/s] (reported only)."""
    return max(abs(r["speed"] - r["cmd_speed"]) for rows in trial.rows for r in rows)


def issf_epsilon(lag: float, alpha: np.ndarray, radius: float) -> float:
    """ε ≥ 0 with κ_α(ε) = 2·lag/R (see the module docstring); inf when κ ≡ 0."""
    delta = 2.0 * lag / radius
    if delta == 0.0:
        return 0.0
    if not np.any(alpha > 0):
        return math.inf
    lo, hi = 0.0, 1.0
    while float(kappa(hi, alpha)) < delta:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(kappa(mid, alpha)) < delta else (lo, mid)
    return hi


def deviation_integral(trial: Trial, vid: str) -> float:
    """∫ |cmd_speed − nominal_speed| dt of car ``vid`` over the run [m]."""
    return trial.dt * sum(
        abs(r["cmd_speed"] - r["nominal_speed"])
        for rows in trial.rows
        for r in rows
        if r["vehicle"] == vid
    )


def known_failure(reason: str) -> pytest.MarkDecorator:
    """A claim measured to fail: strict xfail on the claim's assertion only (not on errors)."""
    return pytest.mark.xfail(strict=True, raises=AssertionError, reason=reason)


# -- claim 1: noise-free safety of the acceleration-level form on every shipped scenario -----
SHIPPED = (
    "ramp_merge",
    "ramp_merge_cautious",
    "ramp_merge_paper",
    "roundabout",
    "roundabout_entry",
)
"""Every shipped scenario (each is run with its own controllers and with a cbf_qp ego)."""


def check_safety(name: str, seeds: tuple[int, ...], ego: str) -> list[str]:
    """Per seed: collisions and min h (summary, true states); returns the failing seeds."""
    lines, failures = [], []
    for seed in seeds:
        s = run_trial(name, True, seed, ego).summary
        pair = "-".join(s["min_h_pair"] or [])
        line = (
            f"{name} seed {seed} ego {ego}: collisions {len(s['collisions'])}, min h "
            f"{s['min_h']:.4f} ({pair} t={s['min_h_t']}), infeasible "
            f"{sum(s['infeasible_steps'].values())}"
        )
        lines.append(line)
        if s["collisions"] or s["min_h"] < 0.0:
            failures.append(line)
    print("\n" + "\n".join(lines))
    return failures


@pytest.mark.parametrize("ego", ["scenario", "cbf_qp"])
@pytest.mark.parametrize("name", SHIPPED)
def test_hocbf_noise_free_is_safe(name, ego):
    """Claim 1 (2 seeds): no collision and h ≥ 0 on every pair and tick (hocbf, no noise)."""
    failures = check_safety(name, FAST_SEEDS[:2], ego)
    assert not failures, "\n".join(failures)


@pytest.mark.slow
@pytest.mark.parametrize("ego", ["scenario", "cbf_qp"])
@pytest.mark.parametrize("name", SHIPPED)
def test_hocbf_noise_free_is_safe_20_seeds(name, ego):
    """Claim 1 (20 seeds)."""
    failures = check_safety(name, SLOW_SEEDS, ego)
    assert not failures, "\n".join(failures)


# -- claim 1b: the paper's speed-level form leaves the safe set at the paper's spawn --------
PAPER_FORM_UNSAFE_SEEDS = (5, 6, 15)
"""Seeds of ``ramp_merge_paper`` (noise-free, cbf_qp on both cars, barrier = "paper")
whose min h was below 0 when measured (see :data:`PAPER_FORM_FINDING`)."""
PAPER_FORM_FINDING = (
    "ramp_merge_paper, noise-free, cbf_qp on both cars, barrier = 'paper', seeds 0-19: "
    "no collision, min h < 0 in 4/20 seeds (5: -0.131, 6: -0.122, 15: -0.027, 18: -0.003), "
    "each after 10-14 infeasible ticks at the merge; hocbf on the same seeds: 0/20"
)
"""The 20-seed measurement this finding pins (2026-12-17)."""


def paper_form_trial(seed: int) -> dict[str, Any]:
    sc = scenario.with_barrier(load_scenario("ramp_merge_paper", True), "paper")
    with Simulation(sc, seed, controllers={"ego": "cbf_qp"}) as sim:
        sim.run()
        return sim.summary()


def test_paper_form_leaves_the_safe_set_at_the_paper_spawn():
    """The paper's form on a physical car: commands that satisfy the row, a car that
    cannot follow them (unreachable commands), and h < 0; the acceleration-level form
    on the same seeds keeps h ≥ 0."""
    for seed in PAPER_FORM_UNSAFE_SEEDS:
        s = paper_form_trial(seed)
        assert s["min_h"] < -0.02, (seed, s["min_h"])
        assert sum(s["unreachable_commands"].values()) > 0, seed
        assert s["collisions"] == []
        hocbf = run_trial("ramp_merge_paper", True, seed, "cbf_qp").summary
        assert hocbf["min_h"] >= 0.0 and hocbf["collisions"] == [], (seed, hocbf["min_h"])


# -- claim 2b: where the ego meets a car at a roundabout entry, the lookahead pays -----------
ENTRY_SEEDS = tuple(range(8))


def test_impact_aware_ego_disturbs_the_others_less_at_a_roundabout_entry():
    """roundabout_entry (s3 reaches the ego's entry with it), seeds 0-7, scenario noise.

    Σ over the seven other cars of ∫|cmd − nominal| dt is smaller with an
    impact_aware ego than with a cbf_qp ego, and the others' QPs go infeasible less.
    Measured when written: 469 m vs 1893 m, and 7 vs 1383 infeasible ticks of the
    others (seeds 5 and 6: the cbf_qp ego and s3 stand off at the entry for the rest
    of the run).  The same controller with c2 = 0 (no lookahead term) behaves like
    cbf_qp on seeds 4-6 (others 1604 m vs 181 m with c2 = 20; 2094 vs 7 infeasible
    ticks, all cars), so the gain is the lookahead's, not its rows against cars behind
    (``constrain_behind = false`` gives the same 181 m).
    """
    others = [f"s{k}" for k in range(1, 8)]
    total = {"cbf_qp": 0.0, "impact_aware": 0.0}
    infeasible = {"cbf_qp": 0, "impact_aware": 0}
    lines = []
    for seed in ENTRY_SEEDS:
        for ego in total:
            trial = run_trial("roundabout_entry", False, seed, ego)
            dev = sum(deviation_integral(trial, v) for v in others)
            total[ego] += dev
            steps = trial.summary["infeasible_steps"]
            infeasible[ego] += sum(n for v, n in steps.items() if v != "ego")
            assert trial.summary["collisions"] == [] or ego == "cbf_qp", (seed, ego)
            lines.append(f"seed {seed} {ego}: others {dev:.1f} m")
    print("\n".join(lines), total, infeasible)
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
        "defaults": {"controller": "cbf_qp", "alpha": [0.01]},
        "vehicles": [
            {"id": "ego", "route": "main", "start": {"s": s_ego}, "speed": speed},
            {"id": "s1", "route": "ramp_reverse", "start": {"s": s_other}, "speed": speed},
        ],
    }
    return scenario.from_dict(data, "head_on")


def test_infeasible_qp_brakes_and_is_flagged():
    """Claim 3: infeasible ticks have infeasible = 1, cmd_speed = 0, and are counted."""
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
        # the fallback really brakes, harder than the service brake (full torque)
        first = next(k for k, r in enumerate(mine) if r["infeasible"])
        end = next((k for k in range(first, len(mine)) if not mine[k]["infeasible"]), len(mine))
        last = end - 1
        a, b = mine[first], mine[last]
        decel = (a["speed"] - b["speed"]) / (b["t"] - a["t"])
        assert decel > decel_service, f"{car}: {decel:.2f} m/s² over the infeasible episode"
    assert summary["collisions"] == []


# -- claim 4: the log carries the constraint activity --------------------------------------
def test_log_names_the_active_constraint():
    """Claim 4: in a noise-free ramp trial (cbf_qp cars) ``active`` names the other car."""
    seed = load_scenario("ramp_merge", True).spec.seed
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
