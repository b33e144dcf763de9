"""The Simulation's API used wrongly, and what it owns (bullet_cbf.sim.simulation, issue 24).

* Misuse is an error that names the thing: a bad seed, a noise change that is not
  noise, an unknown scripted action, a step after ``close()`` or after the trial ended,
  ``run(until=nan)``, a duration shorter than one tick.
* Every pybullet client is released: after failed constructions and after dropped
  simulations (the world's finaliser), whatever the path.
* A controller gets read-only views: one that mutates its observation changes nothing
  that the log, the learner or the other cars read.
"""

from __future__ import annotations

import gc
import math

import pytest
from cli_helpers import edit, ramp_text
from hypothesis import given
from hypothesis import strategies as st

import bullet_cbf
from bullet_cbf import scenario
from bullet_cbf.perception.sensing import perturbed_speed
from bullet_cbf.scenario import ScenarioError
from bullet_cbf.sim import Simulation, output
from bullet_cbf.sim.simulation import SimulationError

p = bullet_cbf.import_pybullet()


def ramp() -> scenario.Scenario:
    return scenario.loads(ramp_text(), "ramp_merge.toml")


def clients() -> int:
    """pybullet clients connected in this process."""
    return sum(p.getConnectionInfo(i)["isConnected"] for i in range(256))


@pytest.mark.parametrize("seed", ["x", -1, 1.5, True, None])
def test_a_bad_seed_names_the_seed(seed: object) -> None:
    if seed is None:  # the scenario's own seed
        with Simulation(ramp(), seed=seed, duration=0.1) as sim:
            assert sim.seed == ramp().spec.seed
        return
    with pytest.raises(ScenarioError, match=r"^seed: must be a whole number >= 0, got "):
        Simulation(ramp(), seed=seed)


def test_misuse_of_a_running_simulation_names_the_call() -> None:
    sim = Simulation(ramp(), seed=1, duration=0.1)
    with pytest.raises(ScenarioError, match=r"^set_noise: position_stdd: unknown key"):
        sim.set_noise({"position_stdd": 1.0})
    with pytest.raises(ScenarioError, match=r"^set_noise: position_std: Input should be"):
        sim.set_noise({"position_std": -1.0})
    with pytest.raises(ScenarioError, match=r"^set_noise: expected NoiseParams or a mapping"):
        sim.set_noise(0.5)
    sim.set_noise({"position_std": 1.5})  # what a noise event may change
    assert sim.noise.position_std == 1.5 and sim.sensor.params.position_std == 1.5
    with pytest.raises(ScenarioError, match=r"^event_engine\.apply: action: unknown action type"):
        sim.event_engine.apply(sim, {"type": "teleport", "vehicle": "s1"})
    with pytest.raises(ScenarioError, match=r"^run\(until=\.\.\.\): must be a time"):
        sim.run(until=math.nan)
    ticks = sim.run()
    assert len(ticks) == 2 and sim.ended  # 0.1 s: two ticks
    with pytest.raises(SimulationError, match=r"^step\(\): the trial has ended at t = 0\.1 s"):
        sim.step()
    assert sim.run() == []  # run() at the end: no tick, no error
    sim.close()
    with pytest.raises(SimulationError, match=r"^step\(\): the simulation is closed"):
        sim.step()
    sim.reset(2)  # and it starts again
    assert sim.step().t == pytest.approx(0.05)
    sim.close()


def test_a_duration_shorter_than_one_tick_is_refused_everywhere(tmp_path, capsys) -> None:
    from cli_helpers import one_error, run_cli, write_ramp

    with pytest.raises(ScenarioError, match=r"^duration: 1e-09 s is shorter than one control"):
        Simulation(ramp(), duration=1e-9)
    rc, _, err = run_cli(capsys, "run", write_ramp(tmp_path), "--duration", "1e-9", "--out", "o")
    assert rc == 2 and one_error(err).startswith("--duration: 1e-09 s is shorter than one")
    text = ramp_text().replace("duration = 12.0", "duration = 0.01")
    with pytest.raises(ScenarioError, match=r"^ramp_merge\.toml: duration: 0\.01 s is shorter"):
        scenario.loads(text, "ramp_merge.toml")


def test_no_client_is_left_by_failed_constructions_or_dropped_simulations(tmp_path) -> None:
    raises = tmp_path / "raises.py"
    raises.write_text(
        "class InReset:\n    def reset(self):\n        raise RuntimeError('no')\n"
        "    def act(self, obs):\n        return 1.0\n"
    )
    gc.collect()
    before = clients()
    sc = ramp()
    for bad in (
        {"seed": "x"},
        {"seed": -1},
        {"controllers": {"ego": "no_such_controller"}},
        {"controllers": {"ego": f"{raises}:InReset"}},
    ):
        for _ in range(12):  # 48 failed constructions
            with pytest.raises(ValueError):  # ScenarioError, ControllerError
                Simulation(sc, **bad)
    assert clients() == before
    for _ in range(50):  # dropped without close(), mid-trial
        sim = Simulation(sc, seed=3)
        sim.step()
        del sim
    assert clients() == before
    gc.collect()
    assert clients() == before


# -- read-only observations ----------------------------------------------------------------------
VANDAL = """
class Polite:
    def act(self, obs):
        return 10.0


class Vandal:
    def act(self, obs):
        for attempt in (
            lambda: obs.others.clear(),
            lambda: obs.learned.clear(),
            lambda: obs.causality.clear(),
            lambda: obs.alpha.__setitem__(0, 99.0),
            lambda: obs.prior_alpha.__setitem__(0, 99.0),
            lambda: next(iter(obs.others.values())).position.__setitem__(0, 0.0),
        ):
            try:
                attempt()
            except (TypeError, ValueError, AttributeError, StopIteration):
                pass  # refused: read-only
        mine = dict(obs.others)  # a copy of its own may be changed freely
        mine.clear()
        return 10.0
"""


def test_a_controller_that_mutates_its_observation_changes_nothing_else(tmp_path) -> None:
    """The ego (whose estimates are logged and learned from) vandalises what it is
    handed: the run writes the same bytes as with a controller that does not."""
    path = tmp_path / "vandal.py"
    path.write_text(VANDAL)
    sc = ramp()
    files = {}
    for cls in ("Polite", "Vandal"):
        with Simulation(sc, seed=4, duration=2.0, controllers={"ego": f"{path}:{cls}"}) as sim:
            ticks = sim.run()
            assert sim.log.controller_errors == []
            files[cls] = (
                output.trajectory_csv(ticks),
                output.causality_csv(sim.online.records),
                sim.agents["ego"].alpha.tolist(),
            )
    assert files["Vandal"] == files["Polite"]
    rows = files["Vandal"][0].splitlines()
    assert rows[-1].split(",")[14] != ""  # est_x of s1: the ego's estimate is logged


def test_the_trial_log_owns_every_cars_counters_and_the_summary_reads_them() -> None:
    """One owner: the log's verbs write each car's counters (an onset only after a
    feasible tick, a completion and a departure from the road once); the car reads them
    and ``summary.json``'s per-car entries are the log's."""
    from bullet_cbf.sim.log import TrialLog

    log = TrialLog()
    rec = log.car("a")
    for t, infeasible, onset in ((0.0, True, True), (0.05, True, False), (0.1, True, True)):
        log.decided(t, "a", infeasible, onset, override=True, violation=False)
    log.decided(0.15, "a", False, False, override=False, violation=True)
    assert (rec.infeasible_steps, rec.emergency_brakes) == (3, 2)
    assert (rec.override_steps, rec.certificate_violations) == (3, 1)
    assert log.infeasible_onsets == [{"t": 0.0, "vehicle": "a"}, {"t": 0.1, "vehicle": "a"}]
    log.completed(2.0, "a"), log.completed(3.0, "a")
    log.left_road(4.0, "a"), log.left_road(5.0, "a")
    assert rec.completed == 2.0 and rec.off_road
    assert log.events == [{"t": 4.0, "event": "off_road", "vehicle": "a"}]
    with Simulation(scenario.load("roundabout_entry"), seed=2, duration=4.0) as sim:
        sim.run(keep=False)
        out = sim.summary()
        for vid, agent in sim.agents.items():
            assert agent.record is sim.log.cars[vid]
            assert out["infeasible_steps"][vid] == agent.infeasible_steps
            assert out["emergency_brakes"][vid] == agent.emergency_brakes
            assert out["completion_time"][vid] == agent.completed
        with pytest.raises(AttributeError):
            sim.agents["ego"].completed = 1.0  # read-only: the log writes it


# -- motion noise (issue 26's trace of the entry's min h) ------------------------------------
@given(cmd=st.floats(0.0, 40.0), draw=st.floats(-10.0, 10.0))
def test_the_motion_perturbation_is_symmetric_about_the_command(cmd: float, draw: float) -> None:
    """Zero-mean at every commanded speed (the paper's ε ~ N(0, σ)): a draw and its
    negative move the command by opposite amounts, and the command stays in [0, 2 cmd]."""
    up, down = perturbed_speed(cmd, draw), perturbed_speed(cmd, -draw)
    assert up - cmd == pytest.approx(-(down - cmd), abs=1e-12)
    assert 0.0 <= up <= 2 * cmd + 1e-12


def test_a_car_commanded_to_stand_stands_under_motion_noise() -> None:
    """s1 brakes to a stop and is held at 0 m/s with the scenario's N(0, 1) m/s motion
    noise on: it must not creep.  Rectified noise (max(cmd + ε, 0), a mean forward command
    of ≈ 0.4 m/s) moved it 0.42 m in 6 s, a drift no filter can answer because no car can
    command reverse."""
    s1 = 'id = "s1"\n'
    text = edit(ramp_text(), s1, s1 + 'controller = "scripted"\nparams = { speeds = [0.0] }\n')
    sc = scenario.loads(text, "ramp_merge.toml")
    assert sc.noise.motion_std == 1.0
    with Simulation(sc, seed=3, duration=12.0) as sim:
        sim.run(until=6.0)
        car = sim.agents["s1"]
        assert car.state.speed < 0.05, "s1 should stand by t = 6 s"
        s_stop = car.s
        sim.run()
        assert car.s - s_stop == pytest.approx(0.0, abs=0.02)
