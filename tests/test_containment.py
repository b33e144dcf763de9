"""Controllers that misbehave are contained (bullet_cbf.containment, issue 24).

* The time budget is bounded ([1 ms, 3600 s], tests/test_control.py) and its SIGALRM
  path is safe at any value: an alarm never raises outside the controller's call, the
  timer is always disarmed and the previous handler restored — in a run, in batch
  workers, and through the API at budgets far below the bound.
* ``SystemExit`` in ``act``/``reset``/the constructor, ``sys.exit`` at a controller
  module's import and a ``KeyboardInterrupt`` the controller raises itself are
  controller errors; the user's Ctrl-C stops the command, exit 130, nothing written.
* A thread a controller leaves running does not keep the command from exiting.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cli_helpers import one_error, read_summary, run_cli, write_ramp

from bullet_cbf import control, scenario
from bullet_cbf.cli import process
from bullet_cbf.sim import Simulation

BAD = """
import os, signal, sys, threading, time


class Busy:
    def act(self, obs):
        t = time.perf_counter()
        while time.perf_counter() - t < 0.003:
            pass
        return 10.0


class Exits:
    def act(self, obs):
        raise SystemExit(3)


class ExitsInReset:
    def reset(self, vehicle, seed):
        sys.exit("no")

    def act(self, obs):
        return 1.0


class ExitsInInit:
    def __init__(self):
        raise SystemExit(5)

    def act(self, obs):
        return 1.0


class Interrupts:
    def act(self, obs):
        raise KeyboardInterrupt


class CtrlC:
    def act(self, obs):
        if obs.t >= 0.2:
            os.kill(os.getpid(), signal.SIGINT)  # the user's Ctrl-C, mid-run
            time.sleep(1.0)
        return 10.0


class Weird:
    def act(self, obs):
        class Speed:
            def __float__(self):
                raise SystemExit("from __float__")

        return Speed()


class BadKey:
    def batch_key(self):
        raise SystemExit("from batch_key")

    @classmethod
    def act_batch(cls, controllers, view, cars):
        return [1.0] * len(controllers)

    def act(self, obs):
        return 1.0


class Threads:
    def __init__(self):
        threading.Thread(target=time.sleep, args=(3600,), name="forever").start()

    def act(self, obs):
        return 10.0
"""


@pytest.fixture
def bad(tmp_path: Path) -> Path:
    path = tmp_path / "bad.py"
    path.write_text(BAD)
    return path


def _clean_timer() -> None:
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert signal.getsignal(signal.SIGALRM) is signal.SIG_DFL


# -- the budget's alarm ------------------------------------------------------------------------
@pytest.mark.parametrize("budget", [1e-3, 1e-5, 1e-7])
def test_the_alarm_never_raises_outside_the_call_at_any_budget(budget: float) -> None:
    """Calls of random length around the budget, the repeating timer at its fastest: every
    overrun is a ControllerTimeout inside the ``with``, never after it."""
    rng = random.Random(0)
    timeouts = 0
    for _ in range(300):
        try:
            length = rng.uniform(0.0, 3.0 * max(budget, 1e-4))  # drawn once per call
            with control.time_budget(budget):
                t = time.perf_counter()
                while time.perf_counter() - t < length:
                    pass
        except control.ControllerTimeout:
            timeouts += 1
        _clean_timer()  # no alarm is armed, the handler is the one before
        for _ in range(200):  # bookkeeping after the call: never interrupted
            sum(range(50))
    assert timeouts > 0
    time.sleep(0.01)  # no late alarm arrives


def test_a_run_at_the_smallest_budget_ends_cleanly(bad: Path, tmp_path: Path, capsys) -> None:
    rc, out, err = run_cli(
        capsys, "run", write_ramp(tmp_path), "--controller", f"ego={bad}:Busy",
        "--controller-timeout", "0.001", "--duration", "2", "--no-progress", "--out",
        tmp_path / "out",
    )  # fmt: skip
    assert rc == 0, err
    assert "overran its 0.001 s time budget 3 ticks in a row" in out
    assert read_summary(tmp_path / "out")["stop_reason"].startswith("ego's controller overran")
    _clean_timer()


def test_batch_workers_at_the_smallest_budget_keep_their_rows(bad: Path, tmp_path: Path) -> None:
    from bullet_cbf.batch import run_batch

    res = run_batch(
        write_ramp(tmp_path), 2, tmp_path / "b", controllers={"ego": f"{bad}:Busy"},
        controller_timeout=1e-3, duration=1.0, workers=1, progress=False,
    )  # fmt: skip
    assert [r["status"] for r in res.rows] == ["ok", "ok"]  # no worker died
    assert all(r["controller_errors"] > 0 for r in res.rows)  # each overrun recorded


# -- exits and interrupts ------------------------------------------------------------------------
def test_a_controller_that_exits_or_interrupts_itself_is_a_controller_error(
    bad: Path, tmp_path: Path, capsys
) -> None:
    ramp = write_ramp(tmp_path)
    for cls in ("Exits", "Interrupts"):
        out = tmp_path / cls
        rc, _, err = run_cli(
            capsys, "run", ramp, "--controller", f"ego={bad}:{cls}", "--duration", "0.5",
            "--no-progress", "--out", out,
        )  # fmt: skip
        assert rc == 0, err
        errors = read_summary(out)["controller_errors"]
        assert len(errors) == 10, cls  # every tick braked, and the run went on
        assert errors[0]["error"].startswith(("SystemExit: 3", "KeyboardInterrupt"))
    with Simulation(scenario.load(ramp), controllers={"ego": f"{bad}:Exits"}) as sim:
        sim.step()  # the API too (no CLI handler): an exit in act is contained
        assert sim.log.controller_errors[0]["error"] == "SystemExit: 3"


def test_an_exit_from_the_controllers_other_code_is_contained_too(bad: Path, tmp_path) -> None:
    """Its output's ``__float__`` and its ``batch_key`` are the controller's code as well."""
    sc = scenario.load(write_ramp(tmp_path))
    for cls, said in (("Weird", "from __float__"), ("BadKey", "from batch_key")):
        with Simulation(sc, controllers={"s1": f"{bad}:{cls}"}, duration=0.2) as sim:
            sim.run()
            assert [e["error"] for e in sim.log.controller_errors] == [f"SystemExit: {said}"] * 4


def test_exits_while_loading_are_controller_errors_naming_the_controller(
    bad: Path, tmp_path: Path, capsys
) -> None:
    ramp = write_ramp(tmp_path)
    at_import = tmp_path / "exits_at_import.py"
    at_import.write_text("import sys\nsys.exit(4)\n")
    cases = {
        f"{at_import}:X": "cannot import controller file",
        f"{bad}:ExitsInReset": "ExitsInReset.reset: SystemExit: no",
        f"{bad}:ExitsInInit": "SystemExit: 5",
    }
    for spec, words in cases.items():
        rc, _, err = run_cli(capsys, "run", ramp, "--controller", f"ego={spec}", "--out", "x")
        assert rc == 2
        assert words in one_error(err), spec
    assert not Path("x").exists()


def test_the_users_ctrl_c_stops_the_run_exit_130_nothing_written(
    bad: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "new" / "out"
    rc, _, err = run_cli(
        capsys, "run", write_ramp(tmp_path), "--controller", f"ego={bad}:CtrlC",
        "--duration", "3", "--no-progress", "--out", out,
    )  # fmt: skip
    assert rc == process.INTERRUPTED == 130
    assert err.strip() == "bullet-cbf: interrupted: 'run' stopped; nothing half-written is left"
    assert not (tmp_path / "new").exists()  # not even the folders the run had made
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


# -- threads left running ------------------------------------------------------------------------
def test_exiting_does_not_wait_for_a_thread_left_running(monkeypatch, capsys) -> None:
    release = threading.Event()
    left = threading.Thread(target=release.wait, name="left-by-a-controller")
    left.start()
    exits: list[int] = []
    monkeypatch.setattr(process.os, "_exit", exits.append)
    try:
        process.exit_now(0)
    finally:
        release.set()
        left.join()
    assert exits == [0]
    assert "1 thread(s) still running (left-by-a-controller)" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # nothing left: an ordinary exit
        process.exit_now(0)


@pytest.mark.slow
def test_the_command_exits_after_writing_although_a_controller_left_a_thread(
    bad: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "bullet_cbf.cli", "run", str(write_ramp(tmp_path)),
         "--controller", f"ego={bad}:Threads", "--duration", "0.5", "--no-progress",
         "--out", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "thread(s) still running (forever)" in done.stderr
    assert json.loads((out / "summary.json").read_text())["duration"] == 0.5
