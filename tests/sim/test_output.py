"""Output folders lose nothing (bullet_cbf.sim.output, and run/batch/plot --out).

``run`` replaces only a folder that is an earlier run's own (its summary.json and the
files a run or ``plot`` writes); anything else, the current folder, a file, a path
under a file or a folder it cannot write is an error (exit 2, one line) before the
simulation starts, and the user's files are untouched.  The replacement is a swap: a
failure leaves the old run, and no temporary folder, behind.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from cli_helpers import RUN_FILES, one_error, read_summary, run_cli, write_ramp

from bullet_cbf import cli
from bullet_cbf.sim import output

MARKER_CONTROLLER = """
from pathlib import Path

from bullet_cbf.control import Controller


class Marker(Controller):
    def act(self, obs):
        Path({marker!r}).write_text("the simulation ran")
        return 10.0
"""
"""A controller that leaves a marker file when it runs: the proof that a run simulated."""


@pytest.fixture
def ramp(tmp_path: Path) -> Path:
    return write_ramp(tmp_path)


@pytest.fixture
def marker_spec(tmp_path: Path) -> tuple[str, Path]:
    marker = tmp_path / "simulated.txt"
    path = tmp_path / "marker_ctrl.py"
    path.write_text(MARKER_CONTROLLER.format(marker=str(marker)))
    return f"ego={path}:Marker", marker


def snapshot_tree(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (relative path → bytes)."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def run(capsys, ramp: Path, out: object, *extra: object) -> tuple[int, str, str]:
    return run_cli(capsys, "run", ramp, "--duration", 1, "--no-progress", "--out", out, *extra)


# -- data loss ----------------------------------------------------------------------------------
def test_a_folder_with_the_users_files_is_refused_before_the_simulation(
    tmp_path: Path, ramp: Path, marker_spec: tuple[str, Path], capsys
) -> None:
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "thesis.tex").write_text(r"\documentclass{article}")
    (out / "summary.json").write_text("{}")  # a name a run writes does not make it a run
    before = snapshot_tree(out)
    spec, marker = marker_spec
    rc, _, err = run(capsys, ramp, out, "--controller", spec)
    assert rc == 2
    msg = one_error(err)
    assert msg.startswith(f"--out {out}: exists and is not a bullet-cbf run folder")
    assert snapshot_tree(out) == before
    assert not marker.exists()  # refused before simulating
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "marker_ctrl.py",
        "ramp_merge.toml",
        "thesis",
    ]


def test_an_earlier_run_with_a_users_file_added_is_refused(tmp_path: Path, ramp: Path, capsys):
    out = tmp_path / "out"
    assert run(capsys, ramp, out)[0] == 0
    (out / "notes.txt").write_text("my notes")
    before = snapshot_tree(out)
    rc, _, err = run(capsys, ramp, out, "--seed", 5)
    assert rc == 2
    assert "(notes.txt)" in one_error(err)
    assert snapshot_tree(out) == before


@pytest.mark.parametrize("inside", ["empty", "files", "a run"])
def test_out_dot_never_empties_the_current_folder(
    inside: str, tmp_path: Path, ramp: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    if inside == "files":
        (cwd / "data.csv").write_text("1,2,3\n")
    elif inside == "a run":
        assert run(capsys, ramp, cwd)[0] == 0
    monkeypatch.chdir(cwd)
    before = snapshot_tree(cwd)
    for out in (".", "./", str(cwd), ".."):
        rc, _, err = run(capsys, ramp, out)
        assert rc == 2, out
        assert "current folder" in one_error(err)
    assert snapshot_tree(cwd) == before
    assert cwd.is_dir() and Path.cwd() == cwd


BATCH = ("--trials", 1, "--workers", 1, "--no-progress")


@pytest.mark.parametrize("command", ["run", "batch"])
def test_out_on_a_file_under_a_file_or_unwritable_exits_2_before_running(
    command: str, tmp_path: Path, ramp: Path, marker_spec: tuple[str, Path], capsys
) -> None:
    spec, marker = marker_spec
    a_file = tmp_path / "results.txt"
    a_file.write_text("keep me")
    cases = {
        a_file: "is a file, not a folder",
        a_file / "out": f"{a_file} is a file, not a folder",
        Path("/proc/bullet_cbf_no_such_dir/out"): "cannot write in /proc",
    }
    if command == "batch":
        foreign = tmp_path / "mine"
        foreign.mkdir()
        (foreign / "results.csv").write_text("my own results\n")
        cases[foreign] = "is not empty (results.csv) and holds no batch"
    extra = ("--duration", 1) if command == "run" else BATCH
    for out, fragment in cases.items():
        rc, _, err = run_cli(capsys, command, ramp, "--controller", spec, *extra, "--out", out)
        assert rc == 2, out
        assert fragment in one_error(err), out
    assert a_file.read_text() == "keep me"
    assert not marker.exists()
    left = {"marker_ctrl.py", "ramp_merge.toml", "results.txt"} | (
        {"mine"} if command == "batch" else set()
    )
    assert {p.name for p in tmp_path.iterdir()} == left
    if command == "batch":
        assert snapshot_tree(tmp_path / "mine") == {"results.csv": b"my own results\n"}


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_out_in_a_read_only_folder_exits_2(tmp_path: Path, ramp: Path, capsys) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        rc, _, err = run(capsys, ramp, locked / "out")
        assert rc == 2
        assert "cannot write in" in one_error(err)
    finally:
        locked.chmod(0o700)
    assert list(locked.iterdir()) == []


def test_a_folder_that_stops_being_ours_during_the_run_is_not_replaced(
    tmp_path: Path, ramp: Path, capsys
) -> None:
    out = tmp_path / "out"
    assert run(capsys, ramp, out)[0] == 0
    ctrl = tmp_path / "writer.py"
    ctrl.write_text(
        "from pathlib import Path\nfrom bullet_cbf.control import Controller\n\n\n"
        "class Writer(Controller):\n"
        "    def act(self, obs):\n"
        f"        Path({str(out / 'added.txt')!r}).write_text('added during the run')\n"
        "        return 10.0\n"
    )
    rc, _, err = run(capsys, ramp, out, "--controller", f"ego={ctrl}:Writer")
    assert rc == 2
    assert "(added.txt)" in one_error(err)
    assert (out / "added.txt").read_text() == "added during the run"
    assert sorted(p.name for p in out.iterdir()) == sorted([*RUN_FILES, "added.txt"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "out",
        "ramp_merge.toml",
        "writer.py",
    ]


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two renames"])
def test_a_failure_while_writing_keeps_the_old_run_and_leaves_no_temporary_folder(
    exchange: bool, tmp_path: Path, ramp: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    out = tmp_path / "out"
    assert run(capsys, ramp, out, "--seed", 1)[0] == 0
    before = snapshot_tree(out)
    if not exchange:
        monkeypatch.setattr(output, "_exchange", lambda a, b: False)

    def broken(*args: object) -> None:
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(output, "write_atomic", broken)
        with pytest.raises(OSError, match="No space left"):
            run(capsys, ramp, out, "--seed", 2)
    assert snapshot_tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "ramp_merge.toml"]
    # and with nothing broken, the swap itself replaces the old run
    assert run(capsys, ramp, out, "--seed", 2)[0] == 0
    assert read_summary(out)["seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "ramp_merge.toml"]


def test_replace_folder_swaps_and_deletes_only_the_old_run(tmp_path: Path) -> None:
    for exchange in (True, False):
        target, new = tmp_path / f"run{exchange}", tmp_path / f".new{exchange}"
        target.mkdir()
        (target / "summary.json").write_text("old")
        new.mkdir()
        (new / "summary.json").write_text("new")
        if exchange:
            output.replace_folder(new, target)
        else:
            saved = output._exchange
            output._exchange = lambda a, b: False
            try:
                output.replace_folder(new, target)
            finally:
                output._exchange = saved
        assert (target / "summary.json").read_text() == "new"
        assert not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runFalse", "runTrue"]


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_run_and_batch_folders_follow_the_umask(
    umask: int, tmp_path: Path, ramp: Path, capsys
) -> None:
    old = os.umask(umask)
    try:
        assert run(capsys, ramp, tmp_path / "run")[0] == 0
        rc = cli.main(
            ["batch", str(ramp), "--trials", "1", "--workers", "1", "--duration", "0.5",
             "--no-progress", "--out", str(tmp_path / "batch")]
        )  # fmt: skip
        assert rc == 0
    finally:
        os.umask(old)
    for name in ("run", "batch"):
        mode = stat.S_IMODE((tmp_path / name).stat().st_mode)
        assert mode == 0o777 & ~umask, (name, oct(mode))
    for f in (tmp_path / "run").iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f.name


# -- plot --out ------------------------------------------------------------------------------
def test_plot_out_on_a_file_exits_2(tmp_path: Path, ramp: Path, capsys) -> None:
    out = tmp_path / "run"
    assert run(capsys, ramp, out)[0] == 0
    a_file = tmp_path / "figure.png"
    a_file.write_bytes(b"mine")
    for target in (a_file, a_file / "figs"):
        rc, _, err = run_cli(capsys, "plot", out, "--out", target)
        assert rc == 2
        assert "is a file, not a folder" in one_error(err)
    assert a_file.read_bytes() == b"mine"
    assert not (out / "figures").exists()
