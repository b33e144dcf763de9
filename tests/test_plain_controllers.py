"""A controller is any object with ``act(observation)`` (:mod:`bullet_cbf.control`).

Plain classes, as a user writes them (no base class of ours; with and without ``reset``,
with ``reset()`` taking no arguments), run through every way a controller reaches a car:
``run`` and ``batch`` on the command line, the Python API, a ``set_controller`` event,
the gymnasium env's ``config`` and the PettingZoo env, named by file path,
``module:Class`` and an entry point.  ``reset``, ``Params``, ``batch_key`` and
``act_batch`` are optional; an object without a callable ``act`` is a one-line error at
load (exit 2).  A batch in which a trial failed exits non-zero and keeps the rows.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from cli_helpers import ramp_text, read_csv, rows_of, run_cli, write_ramp

import bullet_cbf  # noqa: F401
from bullet_cbf import control, scenario
from bullet_cbf.sim import Simulation

SPEED = 7.25
"""What every plain controller here commands [m/s]."""

PLAIN = f"""
class Mine:
    def reset(self, *args, **kwargs):
        self.resets = getattr(self, "resets", 0) + 1

    def act(self, observation):
        return {SPEED}


class OnlyAct:
    def act(self, observation):
        return {SPEED}


class NoArgReset:
    def reset(self):
        self.was_reset = True

    def act(self, observation):
        assert self.was_reset
        return {SPEED}


class WithArgs:
    def __init__(self, speed=1.0):
        self.speed = speed

    def act(self, observation):
        return self.speed


class BadReset:
    def reset(self, a, b, c):
        pass

    def act(self, observation):
        return 1.0


class NoAct:
    pass


class ActNotCallable:
    act = 3
"""

PLAIN_CLASSES = ["Mine", "OnlyAct", "NoArgReset"]


@pytest.fixture
def plain_file(tmp_path: Path) -> Path:
    path = tmp_path / "plain.py"
    path.write_text(PLAIN)
    return path


def ego_commands(sim: Simulation, ticks: int = 6) -> list[float]:
    out = []
    for _ in range(ticks):
        sim.step()
        out.append(sim.agents["ego"].cmd)
    return out


@pytest.mark.parametrize("cls", PLAIN_CLASSES)
def test_cli_run_with_a_plain_class(
    cls: str, plain_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rc, _, err = run_cli(
        capsys, "run", "ramp_merge", "--seed", 1, "--duration", 0.5,
        "--controller", f"ego={plain_file}:{cls}", "--out", out,
    )  # fmt: skip
    assert rc == 0, err
    ego = rows_of(read_csv(out), "ego")
    assert len(ego) == 10 and all(float(r["cmd_speed"]) == SPEED for r in ego)
    assert json.loads((out / "summary.json").read_text())["controller_errors"] == []


def test_api_reset_is_called_once_per_trial_with_any_signature(plain_file: Path) -> None:
    with Simulation(
        scenario.load("ramp_merge"), seed=2, duration=1.0, controllers={"ego": f"{plain_file}:Mine"}
    ) as sim:
        assert sim.agents["ego"].controller.resets == 1
        assert ego_commands(sim) == [SPEED] * 6
        sim.reset(3)
        assert sim.agents["ego"].controller.resets == 1  # a new object per trial
    assert control.batch_key(control.create(f"{plain_file}:OnlyAct")) is None


def test_module_class_spec(
    plain_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pkg = tmp_path / "site" / "plain_ctrl_pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "drivers.py").write_text(PLAIN)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    monkeypatch.delitem(sys.modules, "plain_ctrl_pkg", raising=False)
    with Simulation(
        scenario.load("ramp_merge"),
        seed=2,
        duration=1.0,
        controllers={"ego": "plain_ctrl_pkg.drivers:OnlyAct"},
    ) as sim:
        assert ego_commands(sim) == [SPEED] * 6


def test_entry_point_spec(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A third party's distribution registers a plain class in ``bullet_cbf.controllers``."""
    site = tmp_path / "site"
    (site / "plain_ep_pkg").mkdir(parents=True)
    (site / "plain_ep_pkg" / "__init__.py").write_text(PLAIN)
    info = site / "plain_ep_pkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: plain-ep-pkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[bullet_cbf.controllers]\nplain_ep = plain_ep_pkg:NoArgReset\n"
    )
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.delitem(sys.modules, "plain_ep_pkg", raising=False)
    with Simulation(
        scenario.load("ramp_merge"), seed=2, duration=1.0, controllers={"ego": "plain_ep"}
    ) as sim:
        assert ego_commands(sim) == [SPEED] * 6


def test_plain_class_params_are_its_constructor_arguments(plain_file: Path) -> None:
    spec = f'controller = "{plain_file}:WithArgs"\nparams = {{ speed = 4.5 }}'
    text = ramp_text().replace('controller = "impact_aware"', spec)
    with Simulation(scenario.loads(text, "plain.toml"), seed=1, duration=1.0) as sim:
        assert ego_commands(sim, 3) == [4.5] * 3


def test_set_controller_event_installs_a_plain_class(plain_file: Path) -> None:
    text = ramp_text() + (
        '\n[[events]]\ntrigger = { type = "time", at = 0.2 }\n'
        'action = { type = "set_controller", vehicle = "s1", '
        f'controller = "{plain_file}:Mine" }}\n'
    )
    with Simulation(scenario.loads(text, "event.toml"), seed=1, duration=1.0) as sim:
        cmds = []
        for _ in range(12):
            sim.step()
            cmds.append(sim.agents["s1"].cmd)
        assert type(sim.agents["s1"].controller).__name__ == "Mine"
        assert all(c == SPEED for c in cmds[6:]) and cmds[0] != SPEED
        assert sim.log.controller_errors == []


def test_cli_batch_with_a_plain_class_and_a_failing_batch_exits_1(
    plain_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ok = tmp_path / "ok"
    rc, _, err = run_cli(
        capsys, "batch", "ramp_merge", "--trials", 2, "--duration", 0.5, "--workers", 1,
        "--no-progress", "--controller", f"ego={plain_file}:OnlyAct", "--out", ok,
    )  # fmt: skip
    assert rc == 0, err
    rows = [json.loads(line) for line in (ok / "results.jsonl").read_text().splitlines()]
    assert [r["status"] for r in rows] == ["ok", "ok"]
    bad = tmp_path / "bad"
    argv = (
        "batch", "ramp_merge", "--trials", 2, "--duration", 0.5, "--workers", 1,
        "--no-progress", "--controller", f"ego={plain_file}:BadReset", "--out", bad,
    )  # fmt: skip
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 1
    assert "2 of 2 trials failed" in err and "--retry-failed" in err
    assert "BadReset.reset(a, b, c) takes neither" in err
    rows = [json.loads(line) for line in (bad / "results.jsonl").read_text().splitlines()]
    assert [r["status"] for r in rows] == ["failed", "failed"]
    rc, _, err = run_cli(capsys, *argv, "--retry-failed")  # still failing: still 1
    assert rc == 1


@pytest.mark.parametrize(
    ("cls", "message"),
    [
        ("NoAct", "has no act(observation) method"),
        ("ActNotCallable", "has no act(observation) method"),
        ("Missing", "no class 'Missing'"),
    ],
)
def test_an_object_without_a_callable_act_is_refused_at_load(
    cls: str, message: str, plain_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    rc, _, err = run_cli(
        capsys, "run", "ramp_merge", "--controller", f"ego={plain_file}:{cls}", "--out", out
    )
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    # the same in a scenario file: the message names the field
    path = write_ramp(tmp_path, ramp_text().replace(
        'id = "s1"', f'id = "s1"\ncontroller = "{plain_file}:{cls}"'
    ))  # fmt: skip
    rc, _, err = run_cli(capsys, "run", path, "--out", out)
    assert rc == 2 and "vehicles[1].controller" in err and message in err


def test_gymnasium_config_with_a_plain_class(plain_file: Path) -> None:
    env = gym.make(
        "bullet_cbf/RampMerge-v0",
        config={"vehicles": {"s1": {"controller": f"{plain_file}:OnlyAct"}}},
    )
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.0], dtype=np.float32))
    sim = env.unwrapped.sim
    assert type(sim.agents["s1"].controller).__name__ == "OnlyAct"
    assert sim.agents["s1"].cmd == SPEED
    env.close()


def test_pettingzoo_env_with_a_plain_class(plain_file: Path) -> None:
    pytest.importorskip("pettingzoo")
    from bullet_cbf.envs import parallel_env

    env = parallel_env("ramp_merge", agents=["ego"], controllers={"s1": f"{plain_file}:NoArgReset"})
    env.reset(seed=0)
    for _ in range(5):
        env.step({"ego": np.array([0.0], dtype=np.float32)})
    assert env.driven.sim.agents["s1"].cmd == SPEED
    env.close()
