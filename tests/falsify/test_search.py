"""The search of ``bullet-cbf falsify``: exactly N evaluations after a SIGKILL and a rerun,
the same evaluations with one worker (local, Ray, and across a kill), a counterexample
that ``bullet-cbf run`` reproduces exactly, the folder guard, the plots (which import no
controller), several drivers on one study, and a two-node Ray cluster.

Trials are kept short (the space cuts them at 3 s: the cars are at the merge by then),
the paper's form on both cars, noise-free, as the samplers' table of
docs/falsification.md searches it."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import one_error, run_cli

from bullet_cbf.falsify.objective import evaluate, run_folder_objective
from bullet_cbf.falsify.search import evaluation_text, open_study, search
from bullet_cbf.falsify.space import loads_space

SPACE = """scenario = "ramp_merge_paper"
[overrides]
"defaults.barrier" = "paper"
"vehicles.ego.controller" = "cbf_qp"
"noise.position_std" = 0.0
"noise.speed_std" = 0.0
"noise.heading_std" = 0.0
"noise.motion_std" = 0.0
"duration" = 3.0
[[param]]
path = "vehicles.ego.start.distance_to_merge"
low = 38.0
high = 46.0
[[param]]
path = "vehicles.s1.start.distance_to_merge"
low = 38.0
high = 46.0
[[param]]
path = "vehicles.s1.speed"
low = 18.0
high = 22.0
"""


def space_file(folder: Path, text: str = SPACE) -> Path:
    path = folder / "space.toml"
    path.write_text(text)
    return path


def rows(folder: Path) -> list[dict[str, str]]:
    with open(folder / "evaluations.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def falsify_cmd(space: Path, out: Path, budget: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "bullet_cbf.cli", "falsify", str(space), "--budget", str(budget),
        "--workers", "1", "--no-progress", "--out", str(out), *extra,
    ]  # fmt: skip


def env() -> dict[str, str]:
    return os.environ | {"OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def finished(out: Path) -> int:
    if not (out / "study.db").exists():
        return 0
    try:
        return sum(t.state.name == "COMPLETE" for t in open_study(out).get_trials())
    except Exception:  # the database is still being created
        return 0


def underway(out: Path) -> bool:
    """Two evaluations of ``out``'s study are done and a third is running, in one look."""
    try:
        trials = open_study(out).get_trials()
    except Exception:
        return False
    done = sum(t.state.name == "COMPLETE" for t in trials)
    return done >= 2 and any(t.state.name == "RUNNING" and "number" in t.user_attrs for t in trials)


def test_a_counterexample_file_reproduces_its_evaluation_exactly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "search"
    rc, printed, _ = run_cli(
        capsys, "falsify", space_file(tmp_path), "--budget", 3, "--workers", 1,
        "--sampler", "random", "--seed", 4, "--no-progress", "--out", out,
    )  # fmt: skip
    assert rc == 0 and "3 evaluations" in printed
    table = rows(out)
    assert [r["number"] for r in table] == ["0", "1", "2"] and all(r["trial_seed"] for r in table)
    best = min(table, key=lambda r: float(r["objective"]))
    cx = out / "counterexamples" / "01.toml"
    assert f"seed = {best['trial_seed']}" in cx.read_text()
    again = tmp_path / "again"
    rc, _, _ = run_cli(capsys, "run", cx, "--out", again, "--no-progress")
    assert rc == 0
    assert run_folder_objective(again, "min_h") == float(best["objective"])
    for name in ("trajectory.csv", "summary.json"):  # the falsify folder's own replay
        assert (again / name).read_bytes() == (out / "counterexamples" / "01" / name).read_bytes()
    assert "reproduced exactly" in (out / "report.md").read_text()
    assert len(list((out / "counterexamples").glob("0*.toml"))) == 3
    # the plots: convergence and the counterexample beside the unperturbed scenario
    rc, printed, _ = run_cli(capsys, "plot", out)
    assert rc == 0 and "convergence.png" in printed and "counterexample.png" in printed
    # a rerun of a finished search runs nothing and keeps its evaluations
    rc, printed, _ = run_cli(
        capsys, "falsify", tmp_path / "space.toml", "--budget", 3, "--sampler", "random",
        "--seed", 4, "--no-progress", "--out", out,
    )  # fmt: skip
    assert rc == 0 and "(0 run now" in printed and rows(out) == table


def test_plotting_a_falsify_folder_imports_no_controller(tmp_path: Path) -> None:
    out = tmp_path / "search"
    search(loads_space(SPACE, "space.toml"), 1, out, "random", workers=1, progress=False)
    from bullet_cbf.falsify.outputs import write_outputs

    write_outputs(loads_space(SPACE, "space.toml"), open_study(out), out, "random", 0)
    code = (
        "import sys; from pathlib import Path\n"
        "from bullet_cbf.figures.plots import plot_folder\n"
        "from bullet_cbf.paths import CONTROLLERS_DIR\n"
        f"print(len(plot_folder(Path({str(out)!r}))))\n"
        "bad = [m for m, mod in list(sys.modules.items()) if str(getattr(mod, '__file__', '')"
        ").startswith(str(CONTROLLERS_DIR)) or m.startswith('bullet_cbf.controllers')]\n"
        "assert not bad, bad\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env())
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "2"  # convergence .png and .pdf (no replays: no comparison)


def test_a_search_killed_with_sigkill_resumes_to_exactly_n_and_the_same_evaluations(
    tmp_path: Path,
) -> None:
    # n is large because a warm evaluation of this space takes about 0.2 s: the kill must
    # land while one is underway, well before the last (a budget of 6 was over before a
    # loaded machine's poll saw the study twice)
    space, n = space_file(tmp_path), 40
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        falsify_cmd(space, killed, n, "--sampler", "random"),
        env=env(),
        start_new_session=True,  # its own process group: the pool's workers die with it
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while not underway(killed) and time.monotonic() < deadline:
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # an evaluation is underway (a trial is running)
    proc.wait()
    study = open_study(killed)
    assert 2 <= finished(killed) < n
    orphans = [t for t in study.get_trials() if t.state.name == "RUNNING"]
    assert any("number" in t.user_attrs for t in orphans)
    done = subprocess.run(falsify_cmd(space, killed, n, "--sampler", "random"), env=env())
    assert done.returncode == 0
    table = rows(killed)
    assert [int(r["number"]) for r in table] == list(range(n))
    assert all(r["state"] == "COMPLETE" for r in table)
    # re-run once with the same parameters (one whose row was saved is told with it)
    for orphan in (t for t in orphans if "number" in t.user_attrs and "row" not in t.user_attrs):
        again = [
            t
            for t in open_study(killed).get_trials()
            if t.user_attrs.get("retry_of") == orphan.number
        ]
        assert len(again) == 1 and again[0].params == orphan.params
    whole = tmp_path / "whole"
    assert (
        subprocess.run(falsify_cmd(space, whole, n, "--sampler", "random"), env=env()).returncode
        == 0
    )
    assert rows(whole) == table  # one worker: the kill changed nothing


@pytest.mark.parametrize("sampler, n", [("tpe", 11), ("cmaes", 4)])
def test_one_worker_gives_the_same_evaluations_run_after_run(
    sampler: str, n: int, tmp_path: Path
) -> None:
    space = loads_space(SPACE, "space.toml")
    tables = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        search(space, n, out, sampler, seed=3, workers=1, progress=False)
        from bullet_cbf.falsify.outputs import evaluation_rows, evaluations_csv

        tables.append(evaluations_csv(evaluation_rows(open_study(out), space), space.names))
    assert tables[0] == tables[1] and tables[0].count("\n") == n + 1


def test_a_folder_that_is_not_this_search_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    space = space_file(tmp_path)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "thesis.tex").write_text("mine")
    rc, _, err = run_cli(capsys, "falsify", space, "--budget", 1, "--out", tmp_path / "other")
    assert rc == 2 and "is not empty (thesis.tex)" in one_error(err)
    out = tmp_path / "search"
    search(loads_space(space.read_text(), "space.toml"), 1, out, "tpe", workers=1, progress=False)
    for flag, value in (("--sampler", "cmaes"), ("--seed", "1")):
        rc, _, err = run_cli(capsys, "falsify", space, "--budget", 1, flag, value, "--out", out)
        assert rc == 2 and f"holds a search with {flag}" in one_error(err)
    space.write_text(SPACE.replace("high = 22.0", "high = 21.0"))
    rc, _, err = run_cli(capsys, "falsify", space, "--budget", 1, "--out", out)
    assert rc == 2 and "holds a search with the space space.toml (sha256" in one_error(err)
    rc, _, err = run_cli(capsys, "falsify", space, "--budget", 0, "--out", tmp_path / "new")
    assert rc == 2 and "--budget: must be" in one_error(err) and not (tmp_path / "new").exists()


def test_an_evaluation_is_the_trial_of_its_scenario_text_and_seed() -> None:
    """What a worker returns is the batch row of that scenario and seed, plus the objective."""
    from bullet_cbf import scenario
    from bullet_cbf.batch import trial

    space = loads_space(SPACE, "space.toml")
    values = {
        "vehicles.ego.start.distance_to_merge": 39.0,
        "vehicles.s1.start.distance_to_merge": 39.5,
    }
    values["vehicles.s1.speed"] = 19.0
    text = evaluation_text(space, values, 7, 12345)
    spec = {"index": 7, "trial_seed": 12345, "scenario_text": text, "scenario_source": "e7"}
    got = evaluate(spec | {"objective": "min_distance"})["row"]
    row = trial(scenario.loads(text, "e7"), 12345, index=7)
    assert {k: got[k] for k in row} == row
    assert abs(got["objective"] - (row["min_distance"] - 6.0)) <= 1e-4  # d − R (row: 4 digits)
    assert got["violation"] == (got["objective"] < 0 or row["collisions"] > 0)


@pytest.mark.slow
def test_two_drivers_search_one_study_to_exactly_n(tmp_path: Path) -> None:
    space, n = space_file(tmp_path), 12
    out = tmp_path / "shared"
    out.mkdir()
    drivers = [
        subprocess.Popen(falsify_cmd(space, out, n), env=env(), stdout=subprocess.DEVNULL)
        for _ in range(2)
    ]  # started together: each asks while the other runs
    assert [d.wait() for d in drivers] == [0, 0]
    subprocess.run(falsify_cmd(space, out, n), env=env(), check=True)  # the outputs, once all done
    table = rows(out)
    assert [int(r["number"]) for r in table] == list(range(n))
    pids = {json.dumps(t.user_attrs["driver"]["pid"]) for t in open_study(out).get_trials()}
    assert len(pids) == 2  # both searched


@pytest.mark.slow
def test_local_and_ray_give_the_same_evaluations_with_one_worker(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'bullet-cbf[ray]')")
    from bullet_cbf.falsify.outputs import evaluation_rows, evaluations_csv

    space = loads_space(SPACE, "space.toml")
    tables = []
    for backend in ("local", "ray"):
        out = tmp_path / backend
        search(space, 4, out, "cmaes", seed=2, workers=1, backend=backend, progress=False)
        tables.append(evaluations_csv(evaluation_rows(open_study(out), space), space.names))
    assert tables[0] == tables[1]


@pytest.mark.slow
def test_a_two_node_ray_cluster_runs_evaluations_on_both_nodes(tmp_path: Path) -> None:
    """Two raylets on this machine (ray.cluster_utils.Cluster); every row equals its local
    re-run from its scenario text and seed."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'bullet-cbf[ray]')")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        space = loads_space(SPACE, "space.toml")
        out = tmp_path / "cluster"
        search(
            space,
            6,
            out,
            "random",
            workers=2,
            backend="ray",
            ray_address=cluster.address,
            progress=False,
        )
    finally:
        cluster.shutdown()
    trials = open_study(out).get_trials()
    nodes = {t.user_attrs["perf"]["node"] for t in trials}
    assert len(nodes) == 2, nodes
    for t in trials:
        values = {p: t.params[p] for p in space.names}
        number, seed = t.user_attrs["number"], t.user_attrs["trial_seed"]
        spec = {"index": number, "trial_seed": seed, "objective": "min_h"}
        spec["scenario_text"] = evaluation_text(space, values, number, seed)
        local = evaluate(spec | {"scenario_source": "local"})["row"]
        assert local["objective"] == t.value and local["min_h"] == t.user_attrs["row"]["min_h"]


def test_an_stl_objective_is_measured_in_the_trial_and_reproduced_from_its_run_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip(
        "rtamt", reason="rtamt is not installed (pip install 'bullet-cbf[falsify]')"
    )
    formula = "always (d_ego_s1 >= 6.0) and eventually (v_ego >= 19.0)"
    text = f'objective = "stl"\nstl = "{formula}"\n' + SPACE
    space = loads_space(text, "space.toml")
    values = {p: 0.5 * (q.low + q.high) for p, q in zip(space.names, space.spec.param, strict=True)}
    scenario_text = evaluation_text(space, values, 0, 99)
    spec = {"index": 0, "trial_seed": 99, "scenario_text": scenario_text, "objective": "stl"}
    row = evaluate(spec | {"scenario_source": "e0", "stl": formula})["row"]
    assert row["status"] == "ok", row.get("error")
    # the first conjunct bounds the robustness: it is at most min d − 6 (d of the row)
    assert row["objective"] <= row["min_distance"] - 6.0 + 1e-3
    (tmp_path / "e0.toml").write_text(scenario_text)
    rc, _, _ = run_cli(capsys, "run", tmp_path / "e0.toml", "--out", tmp_path / "run")
    assert rc == 0
    assert run_folder_objective(tmp_path / "run", "stl", formula) == row["objective"]
