"""Batch trials: nothing lost on a kill, the same rows on every backend, clear bad-input errors.

What must be true (issue 7):

* a batch whose process (or one of its workers) is killed mid-run finishes on rerun
  with exactly N rows, no duplicate trial index, and the rows of the trials that had
  finished byte-for-byte unchanged;
* the local process pool and a real local Ray instance give identical rows for the
  same seeds;
* ``--trials 0``, ``--workers 0``, a folder holding another scenario's (or other
  options') batch, and an unreachable Ray address each exit 2 with one message;
* a trial's row is the metrics of ``bullet-cbf run SCENARIO --seed <trial_seed>``;
* a trial that raises is recorded as failed with its traceback and the batch goes on.

Trials are kept short with ``--duration`` (the ramp merge at 20 Hz control).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bullet_cbf import batch, cli, scenario
from bullet_cbf.batch import BatchError, BatchOptions, run_batch, trial, trial_seed
from bullet_cbf.experiments import efficiency as experiments
from bullet_cbf.sim import Simulation

ROOT = Path(__file__).resolve().parents[2]
SHORT = 3.0
"""Duration of a test trial [s] (the cars are still approaching the merge)."""


def lines(folder: Path) -> list[str]:
    return (folder / batch.RESULTS).read_text().splitlines()


def by_index(folder: Path) -> dict[int, str]:
    out: dict[int, str] = {}
    for line in lines(folder):
        i = json.loads(line)["index"]
        assert i not in out, f"duplicate row for trial {i}"
        out[i] = line
    return out


def run_cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error(err: str) -> str:
    msgs = [line for line in err.splitlines() if line.startswith("bullet-cbf: error:")]
    assert len(msgs) == 1, err
    return msgs[0]


def batch_cmd(out: Path, trials: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "bullet_cbf.cli",
        "batch",
        "ramp_merge",
        "--trials",
        str(trials),
        "--duration",
        str(SHORT),
        "--no-progress",
        "--out",
        str(out),
        *extra,
    ]


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), e.get("PYTHONPATH")) if p)
    e["OPENBLAS_NUM_THREADS"] = "1"
    return e


def wait_for_rows(folder: Path, n: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    path = folder / batch.RESULTS
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.read_bytes().count(b"\n") >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f"no {n} rows within {timeout} s")


# -- seeds and rows -------------------------------------------------------------------------
TRIAL_SEEDS_7 = [2083679832, 369571992, 1009178997, 3466196061]
"""``trial_seed(7, i)`` for i = 0..3 as batch folders written so far hold them (pinned, so
that a rerun resumes those folders with the same trials)."""


def test_trial_seeds_come_from_the_batch_seed_and_the_index() -> None:
    """Distinct uint32 seeds, the same on every call, none shared with the neighbouring
    batch seeds' trials (as ``seed + index`` would share them), and the stored values."""
    seeds = [trial_seed(7, i) for i in range(50)]
    assert len(set(seeds)) == 50 and all(0 <= s < 2**32 for s in seeds)
    assert seeds == [trial_seed(7, i) for i in range(50)]
    assert not set(seeds) & {trial_seed(b, i) for b in (6, 8) for i in range(50)}
    assert seeds[: len(TRIAL_SEEDS_7)] == TRIAL_SEEDS_7


def test_a_trial_row_is_the_run_of_its_seed_and_byte_stable() -> None:
    seed = trial_seed(0, 2)
    row = trial("ramp_merge", seed, duration=SHORT, index=2)
    with Simulation(scenario.load("ramp_merge"), seed=seed, duration=SHORT) as sim:
        sim.run()
        summary = sim.summary()
    assert row["status"] == "ok" and row["index"] == 2 and row["trial_seed"] == seed
    assert row["min_distance"] == round(summary["min_distance"], batch.DIGITS)
    assert row["collisions"] == len(summary["collisions"])
    assert row["emergency_brakes.ego"] == summary["emergency_brakes"]["ego"]
    assert row["infeasible_steps"] == sum(summary["infeasible_steps"].values())
    assert row["sim_time"] == SHORT
    assert row["deadlock"] is False  # nobody stops within 3 s of the start
    # every number rounded: the line is the same bytes on a second run
    again = trial("ramp_merge", seed, duration=SHORT, index=2)
    assert batch.encode_row(again) == batch.encode_row(row)
    for k, v in row.items():
        if isinstance(v, float):
            assert v == round(v, batch.DIGITS), k


def test_the_deviation_metrics_are_means_and_integrals_over_the_task_window() -> None:
    row = trial("ramp_merge", trial_seed(0, 1), duration=SHORT)
    # the task does not complete in 3 s: the window is the whole run (60 ticks of 0.05 s)
    assert row["task_time"] is None
    assert row["ego"] == "ego" and row["cmd_deviation.ego"] >= 0
    assert row["cmd_deviation_others"] == row["cmd_deviation.s1"]
    # one column per quantity: no second name for the ego's value (results.csv)
    assert not [k for k in row if k.endswith("_ego")]
    # ∫|s − s̄| dt over 3 s is at most 3 s × the largest speed gap (speed ≤ 25 m/s)
    assert 0 <= row["speed_deviation_integral.ego"] <= SHORT * 25


# -- durability -----------------------------------------------------------------------------
def test_killed_batch_finishes_on_rerun_with_n_rows_and_unchanged_finished_rows(
    tmp_path: Path,
) -> None:
    out, n = tmp_path / "b", 12
    proc = subprocess.Popen(
        batch_cmd(out, n, "--workers", "2"),
        env=env(),
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for_rows(out, 2, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the batch and its workers, mid-run
        proc.communicate()
    before = by_index(out)
    assert 2 <= len(before) < n, "the kill came too late to test anything"
    with open(out / batch.RESULTS, "ab") as fh:  # and a row torn by a kill mid-write
        fh.write(b'{"cmd_deviation.ego":0.1,"ind')
    res = run_batch("ramp_merge", n, out, duration=SHORT, workers=2, progress=False)
    after = by_index(out)
    assert sorted(after) == list(range(n))
    assert len(lines(out)) == n
    assert res.ran == n - len(before)
    for i, line in before.items():
        assert after[i] == line, f"trial {i}'s row changed"
    # the rows are those of an uninterrupted batch
    fresh = run_batch(
        "ramp_merge", n, tmp_path / "fresh", duration=SHORT, workers=2, progress=False
    )
    assert [batch.encode_row(r) for r in fresh.rows] == [after[i] for i in range(n)]
    # a third run has nothing to do
    assert run_batch("ramp_merge", n, out, duration=SHORT, progress=False).ran == 0
    assert len(lines(out)) == n


def _workers_of(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"spawn_main" in cmd:
            kids.append(int(d.name))
    return kids


def test_a_killed_worker_is_replaced_and_the_batch_completes(tmp_path: Path) -> None:
    out, n = tmp_path / "b", 10
    proc = subprocess.Popen(
        batch_cmd(out, n, "--workers", "2"),
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_rows(out, 1, proc)
    workers = _workers_of(proc.pid)
    assert workers, "no worker processes found"
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    assert "worker process died" in err
    rows = by_index(out)
    assert sorted(rows) == list(range(n))
    assert all(json.loads(line)["status"] == "ok" for line in rows.values())


def _boom_controller(tmp_path: Path) -> str:
    path = tmp_path / "boom.py"
    path.write_text(
        "from bullet_cbf.control import Controller\n\n\n"
        "class Boom(Controller):\n"
        "    def reset(self, vehicle_id, seed):\n"
        "        if seed % 2:\n"
        "            raise RuntimeError(f'odd seed {seed}')\n\n"
        "    def act(self, obs):\n"
        "        return obs.nominal_speed\n"
    )
    return f"{path}:Boom"


def test_a_trial_that_raises_is_recorded_as_failed_and_the_batch_goes_on(
    tmp_path: Path,
) -> None:
    spec, out, n = _boom_controller(tmp_path), tmp_path / "b", 6
    res = run_batch(
        "ramp_merge", n, out, controllers={"s1": spec}, duration=1.0, workers=1, progress=False
    )
    odd = {i for i in range(n) if trial_seed(0, i) % 2}
    assert 0 < len(odd) < n  # both kinds in this batch
    assert {r["index"] for r in res.rows if r["status"] == "failed"} == odd
    bad = next(r for r in res.rows if r["status"] == "failed")
    # the controller's reset raised: a controller error naming the car and the method
    assert bad["error"].startswith("ControllerError: s1's controller: Boom.reset: RuntimeError")
    assert "Traceback" in bad["traceback"] and "boom.py" in bad["traceback"]
    assert res.failed == len(odd)
    # deterministic failures are not retried by a plain rerun ...
    assert (
        run_batch("ramp_merge", n, out, controllers={"s1": spec}, duration=1.0, progress=False).ran
        == 0
    )
    # ... only on request, and the folder still has one row per trial
    again = run_batch(
        "ramp_merge",
        n,
        out,
        controllers={"s1": spec},
        duration=1.0,
        progress=False,
        retry_failed=True,
    )
    assert again.ran == len(odd)
    assert sorted(by_index(out)) == list(range(n))
    csv_text = (out / "results.csv").read_text()
    assert csv_text.count("\n") == n + 1 and "traceback" not in csv_text.splitlines()[0]


def test_manifest_records_what_the_batch_is(tmp_path: Path) -> None:
    out = tmp_path / "b"
    run_batch("ramp_merge", 2, out, seed=5, duration=1.0, workers=1, progress=False)
    m = json.loads((out / batch.MANIFEST).read_text())
    assert m["identity"]["scenario"] == "ramp_merge"
    assert len(m["identity"]["scenario_sha256"]) == 64
    assert m["identity"]["seed"] == 5 and m["identity"]["duration"] == 1.0
    (run,) = m["runs"]
    assert {"numpy", "pybullet", "python", "bullet_cbf"} <= set(run["versions"])
    assert "git" in run and len(run["code_sha256"]) == 64
    assert run["backend"] == "local" and run["workers"] == 1 and run["ran"] == 2
    # a rerun is recorded as a second run that ran nothing
    run_batch("ramp_merge", 2, out, seed=5, duration=1.0, workers=1, progress=False)
    m = json.loads((out / batch.MANIFEST).read_text())
    assert [r["ran"] for r in m["runs"]] == [2, 0]
    assert (out / batch.SCENARIO_COPY).read_text().startswith("#")


# -- backends -------------------------------------------------------------------------------
def test_local_and_ray_backends_give_identical_rows(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'bullet-cbf[ray]')")
    n = 4
    local = run_batch(
        "ramp_merge", n, tmp_path / "local", duration=SHORT, workers=2, progress=False
    )
    ray = run_batch(
        "ramp_merge", n, tmp_path / "ray", duration=SHORT, workers=2, backend="ray", progress=False
    )
    assert ray.failed == 0 and len(ray.rows) == n
    assert by_index(tmp_path / "ray") == by_index(tmp_path / "local")
    assert [batch.encode_row(r) for r in ray.rows] == [batch.encode_row(r) for r in local.rows]
    m = json.loads((tmp_path / "ray" / batch.MANIFEST).read_text())
    assert m["runs"][0]["backend"] == "ray"


# -- bad input ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--trials", "0"], ["--trials", ">= 1"]),
        (["--trials", "-3"], ["--trials", ">= 1"]),
        (["--trials", "2", "--workers", "0"], ["--workers", ">= 1"]),
        (["--trials", "1000000000"], ["--trials", "at most 100000 trials"]),
        (["--trials", "2", "--workers", "5000"], ["--workers", "<= 1024"]),
        (["--trials", "2", "--seed", "-1"], ["--seed"]),
        (["--trials", "2", "--duration", "0"], ["--duration"]),
        (["--trials", "2", "--controller", "nobody=cbf_qp"], ["nobody", "--controller"]),
        (["--trials", "2", "--controller", "ego=no_such_ctrl"], ["no_such_ctrl"]),
        (["--trials", "2", "--ray-address", "127.0.0.1:1"], ["--ray-address", "ray"]),
    ],
)
def test_bad_batch_options_exit_2_with_one_message(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, args: list[str], words: list[str]
) -> None:
    out = tmp_path / "b"
    code, _, err = run_cli(capsys, "batch", "ramp_merge", *args, "--out", out)
    assert code == 2
    msg = one_error(err)
    for w in words:
        assert w in msg, msg
    assert not out.exists(), "nothing may be left behind"


def test_unreachable_ray_address_fails_within_seconds(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    t0 = time.monotonic()
    code, _, err = run_cli(
        capsys,
        "batch",
        "ramp_merge",
        "--trials",
        2,
        "--backend",
        "ray",
        "--ray-address",
        "127.0.0.1:1",
        "--out",
        tmp_path / "b",
    )
    elapsed = time.monotonic() - t0
    assert code == 2
    msg = one_error(err)
    assert "127.0.0.1:1" in msg and "no Ray cluster answers" in msg
    assert elapsed < 20, f"took {elapsed:.1f} s"  # a hang (Ray's retries) is the failure
    assert not (tmp_path / "b").exists()


def test_a_folder_of_another_batch_is_refused(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "b"
    run_batch("ramp_merge", 2, out, duration=1.0, workers=1, progress=False)
    before = (out / batch.RESULTS).read_bytes()
    for args, words in [
        (["roundabout", "--trials", "2", "--duration", "1"], ["roundabout", "ramp_merge", "mix"]),
        (["ramp_merge", "--trials", "2", "--duration", "1", "--seed", "1"], ["--seed", "mix"]),
        (["ramp_merge", "--trials", "2"], ["--duration", "mix"]),
        (
            ["ramp_merge", "--trials", "2", "--duration", "1", "--controller", "ego=cbf_qp"],
            ["--controller", "mix"],
        ),
    ]:
        code, _, err = run_cli(capsys, "batch", *args, "--out", out)
        assert code == 2, args
        msg = one_error(err)
        for w in words:
            assert w in msg, msg
    assert (out / batch.RESULTS).read_bytes() == before
    # growing the batch is not a different batch
    code, _, _ = run_cli(
        capsys,
        "batch",
        "ramp_merge",
        "--trials",
        3,
        "--duration",
        1,
        "--workers",
        1,
        "--no-progress",
        "--out",
        out,
    )
    assert code == 0
    assert (out / batch.RESULTS).read_bytes().startswith(before)
    assert len(lines(out)) == 3


def test_a_corrupt_results_file_is_refused_not_guessed(tmp_path: Path) -> None:
    out = tmp_path / "b"
    run_batch("ramp_merge", 2, out, duration=1.0, workers=1, progress=False)
    path = out / batch.RESULTS
    path.write_text("not json\n" + path.read_text())
    with pytest.raises(BatchError, match="line 1 is not a result row"):
        run_batch("ramp_merge", 3, out, duration=1.0, workers=1, progress=False)


# -- reports --------------------------------------------------------------------------------
def test_reproduce_efficiency_end_to_end(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "eff"
    code, stdout, err = run_cli(
        capsys,
        "reproduce",
        "efficiency",
        "--trials",
        2,
        "--duration",
        1,
        "--workers",
        2,
        "--no-progress",
        "--out",
        out,
    )
    assert code == 0, err
    for sc in experiments.EFFICIENCY_SCENARIOS:
        for form in experiments.EFFICIENCY_FORMS:
            for m in experiments.EFFICIENCY_METHODS:
                folder = out / form / sc / m
                assert len(lines(folder)) == 2
                ident = json.loads((folder / batch.MANIFEST).read_text())["identity"]
                assert ident["controllers"] == {"ego": m}
                scenario_text = json.loads((folder / batch.SCENARIO_COPY).read_text())
                assert scenario_text["defaults"]["barrier"] == form

    # paired: the same trial seeds for both methods
    def seeds(method: str) -> dict[int, int]:
        rows = by_index(out / "hocbf" / "ramp_merge" / method)
        return {i: json.loads(line)["trial_seed"] for i, line in rows.items()}

    assert seeds("cbf_qp") == seeds("impact_aware") == {0: trial_seed(0, 0), 1: trial_seed(0, 1)}
    doc = json.loads((out / "efficiency.json").read_text())
    keys = [(r["form"], r["scenario"], r["method"]) for r in doc["rows"]]
    assert keys == [
        (form, sc, m)
        for form in experiments.EFFICIENCY_FORMS
        for sc in experiments.EFFICIENCY_SCENARIOS
        for m in experiments.EFFICIENCY_METHODS
    ]
    assert doc["rows"][0]["task_time_paper"] == {"mean": 3.42, "std": 1.34}
    entry = keys.index(("hocbf", "roundabout_entry", "impact_aware"))
    assert doc["rows"][entry]["improvement_paper"] == 4.87
    md = (out / "efficiency.md").read_text()
    assert "completion time (paper)" in md and "3.42 ± 1.34" in md and md in stdout
    assert (out / "efficiency.csv").read_text().count("\n") == len(keys) + 1


def test_the_code_hash_covers_every_subpackage(tmp_path: Path) -> None:
    """A change in a subpackage (``envs/``, ``sim/``, ...) changes the batch's code hash."""
    from bullet_cbf.batch import code_sha256

    pkg, ctl = tmp_path / "pkg", tmp_path / "controllers"
    (pkg / "sub").mkdir(parents=True)
    ctl.mkdir()
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 1\n")
    before = code_sha256(pkg, ctl)
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    assert code_sha256(pkg, ctl) != before
    (pkg / "sub" / "b.py").write_text("y = 1\n")
    assert code_sha256(pkg, ctl) == before
    (pkg / "sub" / "b.py").rename(pkg / "b.py")  # the same text in another module
    assert code_sha256(pkg, ctl) != before


def test_the_manifest_says_which_code_ran_also_when_not_a_checkout(monkeypatch) -> None:
    """In a checkout: the commit; an installed copy (no git, or site-packages inside some
    other repository) says it is not a checkout and where pip installed it from, never a
    bare null."""
    import subprocess

    from bullet_cbf.batch import store

    here = batch.git_commit()
    package = Path(batch.__file__).resolve().parent.parent  # the imported bullet_cbf
    if (package.parent / ".git").exists():  # an editable install or a checkout on sys.path
        assert here["checkout"] is True and len(here["commit"]) == 40
    else:  # `pip install .` (as .ci/run does): an installed copy, said to be one
        assert here["checkout"] is False and here["commit"] is None, here

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    def other_repo(*args, **kwargs):
        return subprocess.CompletedProcess(args, 0, stdout="/somewhere/else\n" + "a" * 40 + "\n")

    for fake in (no_git, other_repo):
        monkeypatch.setattr(store.subprocess, "run", fake)
        got = batch.git_commit()
        assert got["checkout"] is False and got["commit"] is None, got
        assert "not a git checkout" in got["note"]
        source = got.get("installed_from")  # pip's direct_url.json, when pip installed it
        assert source is None or source.startswith(("file://", "http", "git"))


def test_reproduce_efficiency_in_the_brake_form_resumes_its_own_folder(tmp_path: Path) -> None:
    """A folder of ``reproduce efficiency --barrier brake`` is the experiment's own: a
    rerun resumes it (the folder guard knew only the default forms' folders)."""
    out = tmp_path / "eff"
    opts = BatchOptions(trials=1, duration=0.5, workers=1, progress=False)
    for _ in range(2):
        paths = experiments.reproduce_efficiency(
            out, opts, scenarios=("ramp_merge",), forms=("brake",), figure=False
        )
    rows = json.loads(paths["json"].read_text())["rows"]
    assert {(r["form"], r["method"]) for r in rows} == {
        ("brake", "impact_aware"),
        ("brake", "cbf_qp"),
    }
