"""Scripted events (:mod:`bullet_cbf.sim.events`) and the Python API examples.

The physical claims run the full pybullet loop on the shipped ramp merge, edited in code
so that the car under test is predictable: s1 (main lane) holds 20 m/s with the
``constant`` controller, the ego runs ``cbf_qp``, and there is no motion noise (sensor
noise stays).  Times come from the logged rows: a row at t holds the state at t and the
command decided at t − dt.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bullet_cbf import scenario
from bullet_cbf.cbf import barrier_h
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.scenario.events import EventSpec
from bullet_cbf.sim import Simulation, TrialLog, events, output

ROOT = Path(__file__).resolve().parents[2]
SCRIPTING_PAGE = ROOT / "docs" / "scripting.md"
SEED = 0
NEAR_MERGE_30 = {"type": "near_merge", "vehicle": "ego", "distance": 30.0}


def ramp(evs: list[dict], duration: float = 3.0) -> scenario.Scenario:
    """The shipped ramp merge with s1 at a constant 20 m/s, no motion noise, and ``evs``."""
    data = scenario.load("ramp_merge").spec.model_dump()
    data["duration"] = duration
    data["noise"] = {**data["noise"], "motion_std": 0.0}
    cars = {v["id"]: v for v in data["vehicles"]}
    cars["ego"].update(controller="cbf_qp", params={})
    cars["s1"].update(controller="constant", params={"speed": 20.0})
    data["events"] = evs
    return scenario.from_dict(data, "ramp_merge.toml")


def rows_of(ticks: list, vehicle: str) -> dict[float, dict]:
    return {t.t: r for t in ticks for r in t.rows if r["vehicle"] == vehicle}


def scripted(sim: Simulation) -> list[dict]:
    return [e for e in sim.log.events if e["event"] == "scripted"]


# -- the hard brake ---------------------------------------------------------------------------
@pytest.mark.parametrize("decel", [8.0, 12.0])
def test_scripted_brake_fires_within_one_tick_and_decelerates_as_physics_allows(decel):
    """Trigger: the ego within 30 m of its merge point; action: s1 brakes at ``decel``.

    The event fires on the first tick whose state satisfies the trigger (0 ticks late;
    the claim allows 1), and the command of that same tick already brakes.  Over the
    following second s1 decelerates at the requested 8 m/s² (a ramp below the friction
    limit μg = 0.95 · 9.81 = 9.32 m/s²; the low level's service limit is raised for it),
    or, for 12 m/s² (above the limit), the emergency brake's ``decel_max`` (8 m/s²,
    anti-lock: no car brakes harder than friction allows).  No tick exceeds μg + 0.3 m/s².
    """
    brake = {"type": "brake", "vehicle": "s1", "deceleration": decel}
    with Simulation(ramp([{"trigger": NEAR_MERGE_30, "action": brake}], 4.0), SEED) as sim:
        merge = sim.agents["ego"].route.merge_s
        mu_g = events.friction_decel(sim.agents["s1"])
        ticks = sim.run()
        dt = sim.dt
    (ev,) = scripted(sim)
    ego, s1 = rows_of(ticks, "ego"), rows_of(ticks, "s1")
    first = min(t for t, r in ego.items() if merge - r["route_s"] <= 30.0)
    assert first > dt, "the trigger must not hold at spawn (else the test shows nothing)"
    assert abs(ev["t"] - first) <= dt + 1e-9, (ev["t"], first)
    assert ev["t"] == pytest.approx(first), "expected to fire on the very tick"
    tf = ev["t"]
    ts = [t for t in sorted(s1) if tf - 1e-9 <= t <= tf + 1.0 + 1e-9]
    v = np.array([s1[t]["speed"] for t in ts])
    assert len(v) == round(1.0 / dt) + 1
    before = (s1[round(tf - dt, 9)]["speed"] - v[0]) / dt
    assert abs(before) < 0.5, f"s1 was not cruising before the brake ({before:.2f} m/s²)"
    per_tick = -np.diff(v) / dt
    mean = (v[0] - v[-1]) / 1.0
    assert per_tick.max() <= mu_g + 0.3, (per_tick.max(), mu_g)
    next_cmd = s1[round(tf + dt, 9)]["cmd_speed"]
    if decel < mu_g:
        assert ev["mode"] == "ramp"
        assert next_cmd == pytest.approx(max(ev["speed"] - decel * dt, 0.0), abs=1e-6)
        assert mean == pytest.approx(decel, abs=0.5), per_tick
    else:
        assert ev["mode"] == "emergency"
        assert next_cmd == 0.0
        assert mean == pytest.approx(sim.lowlevel_params.decel_max, abs=0.3), per_tick
    assert per_tick[0] > 0.5 * min(decel, mu_g), "braking must start on the firing tick"


def test_time_trigger_fires_at_its_tick_and_a_timed_brake_expires():
    """``at`` on the tick grid fires on that tick; between ticks on the next one.  A timed
    brake raises s1's service-brake limit while it runs and hands back to the controller."""
    evs = [
        {
            "name": "slow",
            "trigger": {"type": "time", "at": 1.0},
            "action": {"type": "brake", "vehicle": "s1", "deceleration": 8.0, "duration": 0.5},
        },
        {
            "name": "between",
            "trigger": {"type": "time", "at": 0.52},
            "action": {"type": "set_alpha", "vehicle": "ego", "alpha": [2.0, 0.1]},
        },
    ]
    limits = {}
    with Simulation(ramp(evs, duration=2.0), SEED) as sim:
        sim.hooks.append(
            lambda s, tick: limits.__setitem__(tick.t, s.agents["s1"].low.params.decel_max)
        )
        ticks = sim.run()
        base = sim.lowlevel_params.decel_max
    fired = {e["name"]: e["t"] for e in scripted(sim)}
    assert fired == {"slow": 1.0, "between": 0.55}
    assert {e["name"]: e["t"] for e in sim.log.events if e["event"] == "expired"} == {"slow": 1.5}
    s1 = rows_of(ticks, "s1")
    assert s1[1.0]["cmd_speed"] == pytest.approx(20.0)  # decided at 0.95: before the event
    assert s1[1.05]["cmd_speed"] < 19.7  # decided at 1.0: braking
    assert s1[1.55]["cmd_speed"] == pytest.approx(20.0)  # decided at 1.5: the controller again
    assert limits[1.0] == pytest.approx(8.0 + events.BRAKE_HEADROOM)
    assert limits[1.45] == pytest.approx(8.0 + events.BRAKE_HEADROOM)
    assert limits[1.5] == limits[0.95] == base  # hooks run after the expiry
    np.testing.assert_array_equal(sim.agents["ego"].alpha, [2.0, 0.1])


def test_change_of_controller_takes_effect_on_the_next_tick():
    evs = [
        {
            "trigger": {"type": "time", "at": 1.0},
            "action": {
                "type": "set_controller",
                "vehicle": "s1",
                "controller": "constant",
                "params": {"speed": 7.0, "respect_curves": False},
            },
        }
    ]
    with Simulation(ramp(evs, duration=1.5), SEED) as sim:
        ticks = sim.run()
        ctrl = sim.agents["s1"].controller
    s1 = rows_of(ticks, "s1")
    assert [e["t"] for e in scripted(sim)] == [1.0]
    assert s1[1.0]["cmd_speed"] == pytest.approx(20.0)
    assert all(s1[t]["cmd_speed"] == pytest.approx(7.0) for t in s1 if t > 1.0 + 1e-9)
    assert type(ctrl).__name__ == "Constant" and ctrl.params.speed == 7.0
    assert ctrl.vehicle == "s1" and ctrl.seed == SEED


def _rms(err: np.ndarray, t: np.ndarray, lo: float, hi: float) -> float:
    m = (t > lo + 1e-9) & (t <= hi + 1e-9)
    return float(np.sqrt(np.nanmean(err[m] ** 2)))


def test_noise_burst_degrades_the_estimate_and_is_restored():
    """position_std 0.3 → 3 m for 2 s: the ego's estimate of s1 gets worse (the trackers
    keep their 0.3 m tuning), then recovers; sim.noise and the sensor are restored, and a
    reset in the middle of a burst starts the next trial with the scenario's noise."""
    burst = {"type": "noise", "position_std": 3.0, "duration": 2.0}
    sc = ramp([{"name": "fog", "trigger": {"type": "time", "at": 2.0}, "action": burst}], 7.0)
    with Simulation(sc, SEED) as sim:
        base = sim.noise
        seen = {}
        sim.hooks.append(lambda s, tick: seen.__setitem__(tick.t, s.sensor.params.position_std))
        ticks = sim.run()
        assert sim.noise == base and sim.sensor.params == base
        t = np.array(sorted(rows_of(ticks, "s1")))
        r = [rows_of(ticks, "s1")[x] for x in t]
        err = np.array([math.hypot(q["est_x"] - q["x"], q["est_y"] - q["y"]) for q in r])
        before, during, after = _rms(err, t, 0.5, 2.0), _rms(err, t, 2.0, 4.0), _rms(err, t, 5, 7)
        assert seen[1.95] == 0.3 and seen[2.0] == 3.0 and seen[3.95] == 3.0 and seen[4.0] == 0.3
        assert during > 3.0 * before, (before, during, after)
        assert after < 2.0 * before, (before, during, after)
        sim.reset(SEED)
        for _ in range(45):  # into the burst, then reset
            sim.step()
        assert sim.noise.position_std == 3.0
        sim.reset(SEED)
        assert sim.noise == base and sim.sensor.params == base


def test_overlapping_noise_bursts_stack_and_end_independently():
    def burst(at, **changes):
        action = {"type": "noise", "duration": 1.0, **changes}
        return {"name": f"b{at}", "trigger": {"type": "time", "at": at}, "action": action}

    sc = ramp([burst(0.5, position_std=2.0), burst(1.0, speed_std=2.0)], duration=2.5)
    seen = {}
    with Simulation(sc, SEED) as sim:
        base = sim.noise
        sim.hooks.append(lambda s, tick: seen.__setitem__(round(tick.t, 2), s.sensor.params))
        sim.run()
    assert (seen[0.75].position_std, seen[0.75].speed_std) == (2.0, base.speed_std)
    assert (seen[1.25].position_std, seen[1.25].speed_std) == (2.0, 2.0)
    assert (seen[1.75].position_std, seen[1.75].speed_std) == (base.position_std, 2.0)
    assert seen[2.0] == base and sim.noise == base


def test_end_trial_stops_run_early_and_is_in_the_summary():
    evs = [
        {
            "trigger": {"type": "time", "at": 1.5},
            "action": {"type": "end_trial", "reason": "enough"},
        }
    ]
    with Simulation(ramp(evs, duration=5.0), SEED) as sim:
        ticks = sim.run()
        summary = sim.summary()
    assert len(ticks) == 30 and ticks[-1].t == 1.5 and ticks[-1].done
    assert not any(t.done for t in ticks[:-1])
    assert summary["stop_reason"] == "enough" and summary["duration"] == 1.5
    assert summary["events"] == sim.log.events and summary["events"][0]["action"] == "end_trial"
    json.loads(output.summary_json(summary))  # serialisable


def test_barrier_and_cms_triggers_fire_on_the_first_tick_their_condition_holds():
    """h_ego,s1 = (d² − R²)/R² (R = the ego's radius) from the rows, and the ego's CMS
    index as a hook sees it after each tick, against the logged firing times."""
    evs = [
        {
            "name": "close",
            "trigger": {"type": "barrier", "vehicles": ["ego", "s1"], "below": 3.0},
            "action": {"type": "set_speed", "vehicle": "s1", "speed": 20.0},
        },
        {
            "name": "causal",
            "trigger": {"type": "cms", "target": "s1", "neighbour": "ego", "above": 0.0},
            "action": {"type": "release", "vehicle": "s1"},
        },
    ]
    first_cms = []
    with Simulation(ramp(evs, duration=5.0), SEED) as sim:
        radius = sim.agents["ego"].radius

        def watch(s, tick):
            idx = s.causality.get(("s1", "ego"))
            if not first_cms and idx is not None and math.isfinite(idx) and idx >= 0.0:
                first_cms.append(tick.t)

        sim.hooks.append(watch)
        ticks = sim.run()
    ego, s1 = rows_of(ticks, "ego"), rows_of(ticks, "s1")
    h = {t: barrier_h((ego[t]["x"], ego[t]["y"]), (s1[t]["x"], s1[t]["y"]), radius) for t in ego}
    first_h = min(t for t in h if h[t] <= 3.0)  # seed 0 comes down to h = 2.76
    assert first_h > sim.dt, "h must start above the threshold (else the test shows nothing)"
    fired = {e["name"]: e["t"] for e in scripted(sim)}
    assert fired["close"] == pytest.approx(first_h)
    assert first_cms and fired["causal"] == pytest.approx(first_cms[0])


def test_events_fire_once_unless_repeat():
    """A CMS index that goes 0.2, 0.8, 0.9, 0.1, 0.7: once by default, at every rising
    crossing of 0.5 with ``repeat = true``."""
    specs = [
        EventSpec.model_validate(
            {
                "name": name,
                "repeat": repeat,
                "trigger": {"type": "cms", "target": "s1", "neighbour": "ego", "above": 0.5},
                "action": {"type": "end_trial"},
            }
        )
        for name, repeat in (("once", False), ("again", True))
    ]
    engine = events.EventEngine(specs)
    sim = SimpleNamespace(t=0.0, ticks=0, log=TrialLog(), agents={}, causality={})
    sim.stop = lambda reason: None
    for k, idx in enumerate((0.2, 0.8, 0.9, 0.1, 0.7)):
        sim.t, sim.ticks, sim.causality = k * 0.05, k, {("s1", "ego"): idx}
        engine.after_step(sim, None)
    got = [(e["name"], round(e["t"], 2)) for e in sim.log.events]
    assert got == [("once", 0.05), ("again", 0.05), ("again", 0.2)]


def test_hooks_can_act_through_the_engine():
    with Simulation(ramp([], duration=1.0), SEED) as sim:

        def act(s, tick):
            if tick.t == pytest.approx(0.5):
                s.event_engine.apply(s, {"type": "set_speed", "vehicle": "s1", "speed": 12.0})

        sim.hooks.append(act)
        ticks = sim.run()
        with pytest.raises(scenario.ScenarioError, match=r"action\.vehicle: no vehicle 'sx'"):
            sim.event_engine.apply(sim, {"type": "release", "vehicle": "sx"})
        with pytest.raises(scenario.ScenarioError, match=r"action\.deceleration: Input should"):
            sim.event_engine.apply(sim, {"type": "brake", "vehicle": "s1", "deceleration": -1})
    s1 = rows_of(ticks, "s1")
    assert s1[0.5]["cmd_speed"] == pytest.approx(20.0) and s1[0.55]["cmd_speed"] == 12.0
    (ev,) = scripted(sim)
    assert ev["t"] == 0.5 and ev["trigger"] == "api" and ev["action"] == "set_speed"


# -- bad events -------------------------------------------------------------------------------
BRAKE_S1 = '{ type = "brake", vehicle = "s1", deceleration = 8.0 }'
NEAR = '{ type = "near_merge", vehicle = "ego", distance = 30.0 }'
BAD = [
    (
        '{ type = "nearby", vehicle = "ego" }',
        BRAKE_S1,
        "events[0].trigger: unknown trigger type 'nearby' (known: time, near_point,",
    ),
    (NEAR, '{ type = "explode", vehicle = "s1" }', "events[0].action: unknown action type"),
    (NEAR, '{ vehicle = "s1" }', "events[0].action: missing 'type'"),
    (NEAR, '{ type = "brake", vehicle = "sx", deceleration = 8.0 }', "events[0].action.vehicle: "
     "no vehicle 'sx' (vehicles: ego, s1)"),
    ('{ type = "passes", vehicle = "s9", route_s = 1 }', BRAKE_S1, "events[0].trigger.vehicle: "
     "no vehicle 's9'"),
    ('{ type = "barrier", vehicles = ["ego", "s9"], below = 1 }', BRAKE_S1,
     "events[0].trigger.vehicles[1]: no vehicle 's9'"),
    (NEAR, '{ type = "brake", vehicle = "s1", deceleration = -8.0 }',
     "events[0].action.deceleration: Input should be greater than 0"),
    (NEAR, '{ type = "brake", vehicle = "s1" }', "events[0].action.deceleration: Field required"),
    (NEAR, '{ type = "brake", vehicle = "s1", deceleration = 8.0, decel = 1 }',
     "events[0].action.decel: unknown key"),
    ('{ type = "barrier", vehicles = ["ego", "s1"] }', BRAKE_S1,
     "events[0].trigger: give exactly one of 'above' or 'below'"),
    ('{ type = "cms", target = "ego", neighbour = "s1", above = 0.5 }', BRAKE_S1,
     "events[0].trigger.target: CMS indices exist only for the learning target"),
    ('{ type = "passes", vehicle = "s1", route_s = 1e4 }', BRAKE_S1,
     "events[0].trigger.route_s: 10000.0 m is beyond the end of route 'main'"),
    (NEAR, '{ type = "set_controller", vehicle = "s1", controller = "nope" }',
     "events[0].action.controller: unknown controller 'nope'"),
    (NEAR, '{ type = "set_controller", vehicle = "s1", controller = "constant", '
     "params = { sped = 1 } }", "events[0].action.params.sped: unknown parameter"),
    (NEAR, '{ type = "noise", dropout = 2 }',
     "events[0].action.dropout: Input should be less than or equal to 1"),
    (NEAR, '{ type = "noise", duration = 1 }', "events[0].action: a noise action changes nothing"),
    ('"time"', BRAKE_S1, "events[0].trigger: must be a table with a 'type'"),
]  # fmt: skip


@pytest.mark.parametrize(("trigger", "action", "message"), BAD)
def test_bad_events_are_errors_naming_the_field(trigger, action, message):
    text = (SCENARIOS_DIR / "ramp_merge.toml").read_text()
    text += f"\n[[events]]\ntrigger = {trigger}\naction = {action}\n"
    with pytest.raises(scenario.ScenarioError) as info:
        scenario.loads(text, "ramp_merge.toml")
    assert str(info.value).startswith(f"ramp_merge.toml: {message}"), str(info.value)


def test_second_event_is_located_by_its_index_and_names_are_unique():
    ok = {"trigger": {"type": "time", "at": 1.0}, "action": {"type": "end_trial"}}
    bad = {"trigger": {"type": "time", "at": 1.0}, "action": {"type": "release", "vehicle": "x"}}
    data = scenario.load("ramp_merge").spec.model_dump()
    with pytest.raises(scenario.ScenarioError, match=r"^r\.toml: events\[1\]\.action\.vehicle:"):
        scenario.from_dict({**data, "events": [ok, bad]}, "r.toml")
    with pytest.raises(scenario.ScenarioError, match=r"events\[1\]\.name: duplicate name 'a'"):
        scenario.from_dict({**data, "events": [ok | {"name": "a"}, ok | {"name": "a"}]}, "r.toml")


# -- the docs' event syntax and the example script run as written --------------------------------
# (every python block of the docs runs as a script in tests/test_docs.py)
def _blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", SCRIPTING_PAGE.read_text(), flags=re.S | re.M)


def _run_python(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def test_docs_event_syntax_loads_fires_and_is_deterministic():
    """The ``[[events]]`` of ``docs/scripting.md`` appended to the shipped ramp merge; two
    runs of the same seed give the same bytes (noise bursts do not shift the random
    streams)."""
    (block,) = [b for b in _blocks("toml") if "[[events]]" in b]
    text = (SCENARIOS_DIR / "ramp_merge.toml").read_text() + "\n" + block
    outs = []
    for _ in range(2):
        with Simulation(scenario.loads(text, "ramp_merge.toml"), SEED, duration=3.0) as sim:
            ticks = sim.run()
            outs.append((output.trajectory_csv(ticks), json.dumps(sim.log.events)))
    assert outs[0] == outs[1]
    fired = {e["name"]: e for e in scripted(sim)}
    assert {"s1 brakes", "fog"} <= set(fired)
    assert fired["fog"]["t"] == 2.0


def test_api_example_script_runs(tmp_path):
    res = _run_python([str(ROOT / "examples" / "api_example.py"), "--duration", "3"], tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "scripted s1 brakes" in res.stdout
