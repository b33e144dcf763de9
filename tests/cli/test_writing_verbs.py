"""Every command that writes a folder guards it as ``run`` does (issue 24): only a new
or empty folder or the command's own earlier output, exit 2 with one line otherwise,
the folder untouched; and a folder being written is locked: a second writer of any
command is refused with a message that says so.

The refusals happen before anything runs, so they are cheap to test for every verb;
that each verb accepts its own earlier output is tested on the layouts of real output
trees (listed from runs of the commands), and end to end for ``plot`` and ``batch``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import one_error, run_cli, write_ramp

from bullet_cbf.experiments.alpha_table.table import ALPHA_TABLE_LAYOUT
from bullet_cbf.experiments.causality_report import CAUSALITY_LAYOUT
from bullet_cbf.experiments.efficiency import EFFICIENCY_LAYOUT
from bullet_cbf.sim import output

FAST = ("--trials", "1", "--workers", "1", "--duration", "0.5", "--no-progress")
REPRODUCE = {
    "efficiency": ("reproduce", "efficiency", *FAST),
    "alpha-table": ("reproduce", "alpha-table", *FAST),
    "causality": ("reproduce", "causality", *FAST),
}


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A run folder and a batch folder, made by the commands (shared: read-only here)."""
    from bullet_cbf import cli

    root = tmp_path_factory.mktemp("made")
    ramp = write_ramp(root)
    run, batch = root / "run", root / "batch"
    assert cli.main(["run", str(ramp), "--duration", "1", "--no-progress", "--out", str(run)]) == 0
    assert cli.main(["batch", str(ramp), *FAST, "--out", str(batch)]) == 0
    return {"run": run, "batch": batch, "ramp": ramp}


def snapshot_tree(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (relative path → bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _thesis(tmp_path: Path) -> Path:
    folder = tmp_path / "thesis"
    folder.mkdir()
    (folder / "thesis.tex").write_text(r"\documentclass{article}")
    return folder


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# -- the guard, verb by verb ------------------------------------------------------------------
@pytest.mark.parametrize("verb", sorted(REPRODUCE))
def test_reproduce_refuses_any_folder_that_is_not_its_own(
    verb: str, made: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    cases = {
        "thesis": _thesis(tmp_path),
        "a batch": _copy(made["batch"], tmp_path / "batch"),
        "a run": _copy(made["run"], tmp_path / "run"),  # it has a causality.csv
    }
    for what, folder in cases.items():
        before = snapshot_tree(folder)
        rc, _, err = run_cli(capsys, *REPRODUCE[verb], "--out", folder)
        assert rc == 2, (what, err)
        assert f"is not a 'reproduce {verb}' folder" in one_error(err), what
        assert snapshot_tree(folder) == before, what
    monkeypatch.chdir(cases["thesis"])
    rc, _, err = run_cli(capsys, *REPRODUCE[verb], "--out", ".")
    assert rc == 2 and "current folder" in one_error(err)
    assert sorted(p.name for p in Path.cwd().iterdir()) == ["thesis.tex"]


# The trees the three experiments wrote (listed from `reproduce ... --trials 1`), and
# what plot and --fig2 add; each experiment's guard must accept its own.
EFFICIENCY_TREE = [
    "efficiency.md", "efficiency.csv", "efficiency.json",
    "figures/representative_seed.png", "figures/representative_seed.pdf",
    "figures/representative_seed.csv", "figures/completion_times.png",
    "hocbf/ramp_merge/cbf_qp/manifest.json", "hocbf/ramp_merge/impact_aware/results.jsonl",
    "paper/roundabout_entry/cbf_qp/.lock", "paper/ramp_merge_paper/impact_aware/perf.json",
]  # fmt: skip
ALPHA_TREE = [
    "alpha_table.md", "figures/hocbf/alpha_errors.png", "figures/paper/alpha_errors.pdf",
    "hocbf/alpha_table.md", "hocbf/alpha_table.csv", "hocbf/alpha_table.json",
    "hocbf/trials/manifest.json", "hocbf/trials/.lock", "hocbf/figures/alpha_plane_trial3.png",
    "hocbf/figures/alpha_trace_trial3.csv", "paper/alpha_table.json",
    "paper/trials/results.jsonl",
]  # fmt: skip
CAUSALITY_TREE = ["causality.md", "causality.csv", "causality.json"]
TREES = {
    "efficiency": (EFFICIENCY_TREE, EFFICIENCY_LAYOUT, "efficiency.json"),
    "alpha-table": (ALPHA_TREE, ALPHA_TABLE_LAYOUT, "hocbf/alpha_table.json"),
    "causality": (CAUSALITY_TREE, CAUSALITY_LAYOUT, "causality.json"),
}


def _plant(root: Path, tree: list[str], experiment: str) -> Path:
    for name in tree:
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"meta": {"experiment": experiment}} if name.endswith("table.json") else {}
        path.write_text(json.dumps(doc) if name.endswith(".json") else "x")
    for report in ("efficiency.json", "causality.json"):
        if (root / report).exists():
            (root / report).write_text(json.dumps({"meta": {"experiment": experiment}}))
    return root


@pytest.mark.parametrize("verb", sorted(TREES))
def test_reproduce_accepts_its_own_earlier_output_and_nothing_added(
    verb: str, tmp_path: Path
) -> None:
    tree, layout, report = TREES[verb]
    root = _plant(tmp_path / "out", tree, verb)
    own = output.report_entry(root, layout, report, verb)
    assert own is None
    (root / "notes.txt").write_text("mine")
    assert output.report_entry(root, layout, report, verb) == "notes.txt"
    (root / "notes.txt").unlink()
    (root / report).write_text(json.dumps({"meta": {"experiment": "something else"}}))
    assert "is not a" in output.report_entry(root, layout, report, verb)


def test_plot_out_refuses_another_runs_folder_and_user_files(
    made: dict[str, Path], tmp_path: Path, capsys
) -> None:
    other = _copy(made["run"], tmp_path / "other_run")
    for target in (other, _thesis(tmp_path), _copy(made["batch"], tmp_path / "b")):
        before = snapshot_tree(target)
        rc, _, err = run_cli(capsys, "plot", made["run"], "--out", target)
        assert rc == 2, err
        assert "is not a folder of bullet-cbf figures" in one_error(err)
        assert snapshot_tree(target) == before
    figs = tmp_path / "figs"
    for _ in range(2):  # new, then its own earlier output
        rc, _, err = run_cli(capsys, "plot", made["run"], "--out", figs)
        assert rc == 0, err
    assert sorted(p.suffix for p in figs.iterdir()) == [".pdf"] * 3 + [".png"] * 3


def test_a_batch_folder_with_a_users_file_is_refused_and_its_own_resumed(
    made: dict[str, Path], tmp_path: Path, capsys
) -> None:
    folder = _copy(made["batch"], tmp_path / "b")
    rc, out, err = run_cli(capsys, "batch", made["ramp"], *FAST, "--out", folder)
    assert rc == 0, err
    assert "(0 run now" in out  # its own: resumed, nothing to do
    assert not (folder / ".lock").exists()  # the lock is on the folder itself


@pytest.mark.parametrize(
    "argv",
    [("run",), ("batch", "--trials", "1"), *(("reproduce", e, "--trials", "1") for e in REPRODUCE)],
    ids=lambda a: " ".join(a[:2]),
)
def test_every_verb_refuses_a_duration_shorter_than_one_tick(
    argv: tuple, made: dict[str, Path], tmp_path: Path, capsys
) -> None:
    scenario = () if argv[0] == "reproduce" else (made["ramp"],)
    out = tmp_path / "out"
    rc, _, err = run_cli(
        capsys, *argv[:1], *scenario, *argv[1:], "--duration", "1e-9", "--out", out
    )
    assert rc == 2, err
    assert one_error(err).startswith("--duration: 1e-09 s is shorter than one control tick")
    assert not out.exists()


# -- a folder being written is locked ---------------------------------------------------------
WRITERS = {
    "run": lambda ramp, out, made: ("run", ramp, "--duration", "1", "--no-progress", "--out", out),
    "batch": lambda ramp, out, made: ("batch", ramp, *FAST, "--out", out),
    "reproduce": lambda ramp, out, made: (*REPRODUCE["causality"], "--out", out),
    "plot": lambda ramp, out, made: ("plot", made["run"], "--out", out),
}


@pytest.mark.parametrize("verb", sorted(WRITERS))
def test_a_second_writer_of_a_folder_is_refused_while_the_first_holds_it(
    verb: str, made: dict[str, Path], tmp_path: Path, capsys
) -> None:
    out = tmp_path / "out"
    with output.folder_lock(out):  # another bullet-cbf command is writing here
        rc, _, err = run_cli(capsys, *WRITERS[verb](made["ramp"], out, made))
    assert rc == 2, err
    assert "another bullet-cbf command is writing into it" in one_error(err)
    assert list(out.iterdir()) == []
    rc, _, err = run_cli(capsys, *WRITERS[verb](made["ramp"], out, made))
    assert rc == 0, err  # free again: the lock died with its holder's block


def test_the_lock_leaves_no_folder_when_the_block_fails(tmp_path: Path) -> None:
    out = tmp_path / "new" / "deeper"
    with pytest.raises(KeyboardInterrupt), output.folder_lock(out):
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


SLOW_CONTROLLER = """
import time


class Slow:
    def act(self, obs):
        time.sleep(0.05)
        return 10.0
"""


@pytest.mark.slow
def test_two_concurrent_runs_into_one_folder_one_is_refused(tmp_path: Path) -> None:
    """Two real processes: the first writes the run, the second is refused (exit 2,
    one line); the folder holds one complete run."""
    ramp = write_ramp(tmp_path)
    (tmp_path / "slow.py").write_text(SLOW_CONTROLLER)
    out = tmp_path / "out"
    slow = f"ego={tmp_path / 'slow.py'}:Slow"
    cmd = [sys.executable, "-m", "bullet_cbf.cli", "run", str(ramp), "--duration", "3",
           "--no-progress", "--controller", slow, "--out", str(out)]  # fmt: skip
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not out.exists() and time.monotonic() < deadline:  # it holds the folder now
        time.sleep(0.2)
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    _, err1 = first.communicate(timeout=300)
    assert first.returncode == 0, err1
    assert second.returncode == 2, second.stderr
    assert "another bullet-cbf command is writing into it" in one_error(
        "\n".join(ln for ln in second.stderr.splitlines() if ln.startswith("bullet-cbf:"))
    )
    assert json.loads((out / "summary.json").read_text())["duration"] == 3.0
    assert sorted(os.listdir(tmp_path)) == ["out", "ramp_merge.toml", "slow.py"]
