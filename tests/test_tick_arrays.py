"""The tick as arrays: batched drivers decide as each car would alone.

* ``CbfQp.act_batch`` (every interval driver of a tick in one vectorised call) gives,
  for every driver on every tick of a run, the decision of the same car's own
  ``act`` (closed form) and, within 1e-6 m/s, the CasADi (DAQP) solve of the same QP;
  feasibility and the activity label agree;
* the lazy estimates mapping is the bank's estimates, object for object.
"""

from __future__ import annotations

import numpy as np
import pytest

from bullet_cbf import control, scenario
from bullet_cbf.scenario.load import with_barrier
from bullet_cbf.sim import Simulation


@pytest.mark.parametrize(
    ("name", "form", "seconds"),
    [
        ("roundabout_entry", "hocbf", 6.0),
        ("ramp_merge_paper", "paper", 8.0),
        ("roundabout_entry", "brake", 6.0),
    ],
)
def test_batched_drivers_decide_as_each_car_alone(monkeypatch, name, form, seconds):
    cls = control.resolve("cbf_qp")
    batch = cls.act_batch.__func__
    sc = with_barrier(scenario.load(name), form)
    sim = Simulation(
        sc, seed=5, duration=seconds, controllers={"ego": "cbf_qp"}, controller_timeout=3600.0
    )
    daqp = {k: cls(solver="daqp", q=a.controller.params.q) for k, a in sim.agents.items()}
    counts = {"decisions": 0, "infeasible": 0, "active": 0}

    def checking(klass, controllers, view, cars):
        out = batch(klass, controllers, view, cars)
        for ctrl, k, dec in zip(controllers, cars.tolist(), out, strict=True):
            obs = sim.observation(view.ids[k])
            alone = ctrl.act(obs)
            casadi = daqp[view.ids[k]].act(obs)
            assert dec.infeasible == alone.infeasible == casadi.infeasible
            assert dec.speed == pytest.approx(alone.speed, rel=0, abs=1e-12)
            assert abs(dec.speed - casadi.speed) <= 1e-6
            assert dec.active == alone.active
            assert dec.info["n_constraints"] == alone.info["n_constraints"]
            assert dec.emergency_brake == alone.emergency_brake
            assert dec.override == alone.override
            counts["decisions"] += 1
            counts["infeasible"] += dec.infeasible
            counts["active"] += bool(dec.active)
        return out

    monkeypatch.setattr(cls, "act_batch", classmethod(checking))
    sim.run(keep=False)
    n_cars = len(sim.ids)
    assert not sim.log.controller_errors
    assert counts["decisions"] == sim.ticks * n_cars  # every car is an interval driver
    # the run exercised bound rows and (at the merge) infeasible ticks, not only free roads
    assert counts["active"] >= 10
    assert counts["infeasible"] > 0 or name == "roundabout_entry"


def test_estimates_mapping_is_the_banks_estimates():
    sim = Simulation(scenario.load("roundabout"), seed=1, duration=1.0)
    sim.run(keep=False)
    est = sim.estimates
    live, pos, vel, acc = est.dense()
    assert set(est) == set(sim.ids) and len(est) == len(sim.ids)
    for i, o in enumerate(sim.ids):
        assert est[o] is est[o]  # built once per tick
        tracked = {sim.ids[j] for j in np.flatnonzero(live[i])}
        assert set(est[o]) == tracked and o not in tracked
        for j, t in enumerate(sim.ids):
            if t in est[o]:
                e = est[o][t]
                np.testing.assert_array_equal(e.position, pos[i, j])
                np.testing.assert_array_equal(e.velocity, vel[i, j])
                np.testing.assert_array_equal(e.acceleration, acc[i, j])
            else:
                assert np.isnan(pos[i, j]).all()
    assert est.get("nobody") is None and "nobody" not in est


def test_importing_the_simulator_imports_no_filterpy_or_gymnasium():
    """Nor the RL or the reference-tracker stacks.  numba (and the scipy it loads, 0.3 s)
    is imported, by the modules that call kernels, at their top; compiling waits for a
    Simulation (``tests/test_cbf_kernels.py``)."""
    import subprocess
    import sys

    code = (
        "import sys, bullet_cbf.sim; "
        "print(sorted({m.split('.')[0] for m in sys.modules}"
        " & {'filterpy', 'gymnasium', 'torch', 'optuna'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_nominal_drivers_batched_drive_as_each_car_alone():
    """``Nominal.act_batch`` returns, for every car on every tick, what ``act`` returns on
    its observation; and a run of batched nominal drivers writes the same trajectories
    as one whose drivers decide alone (a subclass with its own ``act`` is not batched)."""
    cls = control.resolve("nominal")
    batch = cls.act_batch.__func__
    sc = scenario.load("roundabout")
    ids = sc.vehicle_ids

    class Alone(cls):
        def act(self, obs):
            return super().act(obs)

    assert cls().batch_key() is not None and Alone().batch_key() is None

    def run(controller_cls):
        sim = Simulation(sc, seed=3, duration=3.0, controllers=dict.fromkeys(ids, "nominal"))
        checked = []

        def checking(klass, controllers, view, cars):
            out = batch(klass, controllers, view, cars)
            for ctrl, k, speed in zip(controllers, cars.tolist(), out, strict=True):
                assert speed == ctrl.act(sim.observation(view.ids[k]))
                checked.append(k)
            return out

        for a in sim.agents.values():
            a.controller = controller_cls()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(cls, "act_batch", classmethod(checking))
            rows = [r for tick in sim.run() for r in tick.rows]
        sim.close()
        return rows, checked

    batched, checked = run(cls)
    alone, unchecked = run(Alone)
    assert len(checked) == len(batched) and not unchecked
    assert batched == alone
