"""A controller's time budget (bullet_cbf.control.time_budget, Agent.decide).

A controller that sleeps or loops is interrupted within its per-call budget: the call
is a logged controller error and the car brakes; OVERRUN_STRIKES overruns in a row end
the trial with a reason that says so.  The timer is always disarmed and the previous
SIGALRM handler restored; normal controllers run exactly as without a budget.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest
from cli_helpers import ramp_text, read_csv, read_summary, rows_of, run_cli, write_ramp

from bullet_cbf import control, scenario
from bullet_cbf.sim import OVERRUN_STRIKES, Simulation, output

SLOW = """
import time

from bullet_cbf.control import Controller


class Sleeper(Controller):
    def act(self, obs):
        time.sleep(60)
        return 10.0


class Spinner(Controller):
    def act(self, obs):
        while True:
            try:
                pass
            except Exception:  # swallowing exceptions does not swallow the budget
                pass


class Hiccup(Controller):
    '''Slow at two ticks only (t = 0.1 and 0.5 s): two single overruns, no strike-out.'''

    def act(self, obs):
        if round(obs.t, 2) in (0.1, 0.5):
            time.sleep(60)
        return 10.0
"""


@pytest.fixture
def slow_file(tmp_path: Path) -> Path:
    path = tmp_path / "slow.py"
    path.write_text(SLOW)
    return path


def ramp(timeout: float | None = None) -> scenario.Scenario:
    text = ramp_text()
    if timeout is not None:
        text = text.replace("[defaults]\n", f"[defaults]\ncontroller_timeout = {timeout}\n")
    return scenario.loads(text, "ramp_merge.toml")


@pytest.mark.parametrize("cls", ["Sleeper", "Spinner"])
def test_a_hanging_controller_is_a_logged_error_within_its_budget(
    cls: str, slow_file: Path
) -> None:
    budget = 0.2
    t0 = time.perf_counter()
    with Simulation(ramp(budget), seed=1, controllers={"ego": f"{slow_file}:{cls}"}) as sim:
        ticks = sim.run()
        summary = sim.summary()
    wall = time.perf_counter() - t0
    # ends after OVERRUN_STRIKES ticks, each interrupted after about its budget
    assert len(ticks) == OVERRUN_STRIKES
    assert wall < 60  # never the 60 s sleep, nor an endless loop
    errors = summary["controller_errors"]
    assert [e["vehicle"] for e in errors] == ["ego"] * OVERRUN_STRIKES
    assert all("ControllerTimeout" in e["error"] and "0.2 s budget" in e["error"] for e in errors)
    assert summary["stop_reason"] == (
        f"ego's controller overran its 0.2 s time budget {OVERRUN_STRIKES} ticks in a row"
    )
    ego = [r for t in ticks for r in t.rows if r["vehicle"] == "ego"]
    assert all(r["cmd_speed"] == 0.0 and r["infeasible"] == 1 for r in ego)  # it brakes
    assert summary["emergency_brakes"]["ego"] == 1
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert signal.getsignal(signal.SIGALRM) is signal.SIG_DFL


def test_single_overruns_brake_for_a_tick_and_the_trial_goes_on(slow_file: Path) -> None:
    with Simulation(
        ramp(), seed=1, controllers={"ego": f"{slow_file}:Hiccup"}, duration=1.0,
        controller_timeout=0.1,
    ) as sim:  # fmt: skip
        ticks = sim.run()
        summary = sim.summary()
    assert len(ticks) == 20 and summary["stop_reason"] is None
    assert [e["t"] for e in summary["controller_errors"]] == [0.1, 0.5]
    ego = {r["t"]: r for t in ticks for r in t.rows if r["vehicle"] == "ego"}
    assert ego[0.15]["cmd_speed"] == 0.0 and ego[0.2]["cmd_speed"] == 10.0


def test_the_cli_option_sets_the_budget_and_the_run_says_why_it_stopped(
    tmp_path: Path, slow_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_ramp(tmp_path)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(
        capsys, "run", path, "--controller", f"ego={slow_file}:Sleeper",
        "--controller-timeout", 0.1, "--no-progress", "--out", out,
    )  # fmt: skip
    assert rc == 0, err
    first = stdout.splitlines()[0]
    assert f"{OVERRUN_STRIKES} controller errors" in first
    assert "stopped: ego's controller overran its 0.1 s time budget" in first
    summary = read_summary(out)
    assert len(summary["controller_errors"]) == OVERRUN_STRIKES
    assert len(rows_of(read_csv(out), "ego")) == OVERRUN_STRIKES


@pytest.mark.parametrize("value", ["0", "-1", "nan", "1e9", "1e-5", "0.0009"])
def test_a_budget_outside_its_bounds_exits_2(value: str, tmp_path: Path, capsys) -> None:
    """The budget is bounded: from MIN_CONTROLLER_TIMEOUT (1 ms) to MAX_DURATION (3600 s),
    on the command line and in [defaults]; outside, exit 2 before anything runs."""
    assert (scenario.MIN_CONTROLLER_TIMEOUT, scenario.MAX_DURATION) == (1e-3, 3600.0)
    path = write_ramp(tmp_path)
    rc, _, err = run_cli(
        capsys, "run", path, f"--controller-timeout={value}", "--out", tmp_path / "o"
    )
    assert rc == 2
    assert err.startswith(
        "bullet-cbf: error: --controller-timeout: must be at least 0.001 and at most 3600 seconds"
    )
    assert not (tmp_path / "o").exists()
    with pytest.raises(scenario.ScenarioError, match=r"defaults\.controller_timeout"):
        scenario.loads(
            ramp_text().replace("[defaults]\n", f"[defaults]\ncontroller_timeout = {value}\n"),
            "ramp_merge.toml",
        )


def test_the_budget_does_not_change_a_normal_run() -> None:
    """Same bytes with the default budget, a generous one, and none at all."""
    outs = []
    for timeout in (None, 30.0, 1e9):
        with Simulation(ramp(), seed=2, duration=1.0) as sim:
            if timeout is not None:
                sim.controller_timeout = timeout
            outs.append(output.trajectory_csv(sim.run()))
    assert outs[0] == outs[1] == outs[2]


def test_the_timer_is_disarmed_and_the_previous_handler_restored() -> None:
    calls = []

    def mine(signum: int, frame: object) -> None:
        calls.append(signum)

    saved = signal.signal(signal.SIGALRM, mine)
    try:
        with control.time_budget(0.5):
            pass
        assert signal.getsignal(signal.SIGALRM) is mine
        assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
        with pytest.raises(control.ControllerTimeout), control.time_budget(0.05):
            time.sleep(5)
        assert signal.getsignal(signal.SIGALRM) is mine
        assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
        time.sleep(0.2)  # no late alarm reaches the handler or raises
        assert calls == []
    finally:
        signal.signal(signal.SIGALRM, saved)


def test_an_outer_timer_and_other_threads_are_left_alone() -> None:
    """Another ITIMER_REAL keeps running (the budget steps aside); outside the main thread
    there is no budget (signals reach the main thread only): the limitation is documented."""
    fired = []
    saved = signal.signal(signal.SIGALRM, lambda *a: fired.append(1))
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        with control.time_budget(0.01):
            time.sleep(0.05)  # longer than the budget: not interrupted
        assert 0.0 < signal.getitimer(signal.ITIMER_REAL)[0] <= 0.3
        time.sleep(0.4)
        assert fired == [1]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, saved)
    result = []

    def worker() -> None:
        with control.time_budget(0.01):
            time.sleep(0.05)
        result.append("finished")

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert result == ["finished"]
