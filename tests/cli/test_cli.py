"""What a person meets on the command line: help texts, --version, the run line, the
snapshot's moment, option errors (exit 2, one line, nothing written)."""

from __future__ import annotations

import ctypes.util
import importlib.metadata
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import (
    RUN_FILES,
    assert_nothing_written,
    one_error,
    read_summary,
    run_cli,
    write_ramp,
)
from PIL import Image

import bullet_cbf
from bullet_cbf import cli, control
from bullet_cbf.cli import run as cli_run
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.world import render


def help_text(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    with pytest.raises(SystemExit) as exc_info:
        cli.main([*argv, "--help"])
    assert exc_info.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc_info:
        cli.main(["--version"])
    assert exc_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"bullet-cbf {bullet_cbf.__version__}"


def test_run_help_lists_every_output_shipped_scenario_and_controller(capsys) -> None:
    text = help_text(capsys, "run")
    for name in RUN_FILES:
        assert name in text, name
    for path in SCENARIOS_DIR.glob("*.toml"):
        assert path.stem in text, path.stem  # roundabout_entry too
    for name in control.BUILTIN:
        assert name in text, name  # scripted too
    assert "--controller-timeout" in text and "xvfb-run" in text


def test_batch_and_plot_help_list_their_outputs(capsys) -> None:
    text = help_text(capsys, "batch")
    for name in ("results.jsonl", "results.csv", "manifest.json", "scenario.toml", "perf.json"):
        assert name in text, name
    text = help_text(capsys, "plot")
    for name in ("control_deviation.png/.pdf", "distance.png/.pdf", "completion_times.png/.pdf"):
        assert name in text, name
    assert "alpha-table" in text and "never runs its controllers" in text


def test_the_docs_name_every_option_of_every_command() -> None:
    """The docs' synopses and prose (README.md and docs/) name every option each command
    takes (--no-progress, bench --quick, --retry-failed were missing once)."""
    import argparse

    root = Path(__file__).resolve().parents[2]
    readme = "\n".join(p.read_text() for p in [root / "README.md", *(root / "docs").glob("*.md")])
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [
        f"{name} {opt}"
        for name, command in sub.choices.items()
        for action in command._actions
        for opt in action.option_strings
        if opt.startswith("--") and opt != "--help" and f"{opt}" not in readme
    ]
    assert missing == []
    synopsis = next(ln for ln in readme.splitlines() if ln.startswith("`bullet-cbf run SCENARIO ["))
    for opt in sub.choices["run"]._option_string_actions:
        if opt.startswith("--") and opt != "--help":
            assert opt in synopsis, opt


def test_plot_help_says_which_figures_have_no_pdf(capsys) -> None:
    text = help_text(capsys, "plot")
    assert "alpha_plane_trial<N>.png" in text and "PNG only" in text
    assert "alpha_plane_trial<N>.png/.pdf" not in text


def test_a_trial_that_is_not_there_is_refused_before_any_rerun_is_announced(
    tmp_path: Path, capsys
) -> None:
    from bullet_cbf import batch

    folder = tmp_path / "b"
    folder.mkdir()
    ident = {"scenario": "ramp_merge", "controllers": {}, "seed": 0, "duration": None}
    (folder / batch.MANIFEST).write_text(json.dumps({"identity": ident, "trials": 2}))
    (folder / batch.RESULTS).write_text(batch.encode_row({"index": 0, "status": "ok"}) + "\n")
    rc, out, err = run_cli(capsys, "plot", folder, "--video", "--trial", 99)
    assert rc == 2
    assert one_error(err) == f"--trial: {folder} has trials 0..1, not 99"
    assert "re-running" not in out and not (folder / "figures").exists()
    rc, _, err = run_cli(capsys, "plot", folder, "--trial", 1)
    assert rc == 2 and "--trial: only with --video or --fig2" in one_error(err)


@pytest.mark.parametrize(
    ("simulated", "wall", "text"),
    [(12.0, 1.0, "12x"), (3.0, 2.0, "1.5x"), (1.0, 3.2, "0.31x"), (0.05, 100.0, "0.0005x")],
)
def test_the_pace_is_never_a_bare_zero(simulated: float, wall: float, text: str) -> None:
    assert cli_run.pace(simulated, wall) == f"{text} real time"


def test_a_controller_given_twice_for_one_car_exits_2(tmp_path: Path, capsys) -> None:
    path = write_ramp(tmp_path)
    out = tmp_path / "out"
    argv = ["--controller", "ego=nominal", "--controller", "ego=cbf_qp"]
    for command in ("run", "batch"):
        extra = ["--trials", 1] if command == "batch" else []
        rc, _, err = run_cli(capsys, command, path, *argv, *extra, "--out", out)
        assert rc == 2
        assert one_error(err) == (
            "--controller: 'ego' is given twice (ego=nominal and ego=cbf_qp); give each "
            "vehicle once"
        )
    assert_nothing_written(out, {"ramp_merge.toml"})


@pytest.mark.parametrize("command", ["run", "batch"])
def test_duration_is_bounded_by_the_scenario_files_limit(
    command: str, tmp_path: Path, capsys
) -> None:
    path = write_ramp(tmp_path)
    out = tmp_path / "out"
    extra = ["--trials", 1] if command == "batch" else []
    rc, _, err = run_cli(capsys, command, path, "--duration", "1e9", *extra, "--out", out)
    assert rc == 2
    assert one_error(err) == (
        "--duration: must be a positive number of seconds, at most 3600 (the scenario "
        "file's limit), got 1e+09"
    )
    assert_nothing_written(out, {"ramp_merge.toml"})


def _legend_and_scale_bar(png: Path) -> None:
    """A white legend box with the ego's blue swatch top left, a black scale bar bottom
    left, on an 800 px picture."""
    with Image.open(png) as im:
        a = np.asarray(im.convert("RGB")).astype(int)
    assert a.shape == (render.SNAPSHOT_SIZE, render.SNAPSHOT_SIZE, 3)
    corner = a[:40, :40]
    blue = (corner[..., 2] > 200) & (corner[..., 0] < 60)
    assert blue.sum() > 50
    bar = a[-16:, :100].max(axis=2) < 30
    assert bar.sum() > 300  # a black bar, 6 px high, ~100 px long


def test_the_snapshot_says_when_it_was_taken(tmp_path: Path, capsys) -> None:
    path = write_ramp(tmp_path)
    early, late = tmp_path / "early", tmp_path / "late"
    rc, stdout, err = run_cli(capsys, "run", path, "--seed", 3, "--duration", 1, "--out", early)
    assert rc == 0, err
    snap = read_summary(early)["snapshot"]
    assert snap == {"t": 1.0, "moment": "end of the run: ego never reached its merge point"}
    assert "snapshot.png: end of the run: ego never reached its merge point" in stdout
    rc, stdout, err = run_cli(capsys, "run", path, "--seed", 3, "--duration", 5, "--out", late)
    assert rc == 0, err
    snap = read_summary(late)["snapshot"]
    assert snap["moment"] == "ego reached its merge point" and 1.0 < snap["t"] < 5.0
    assert not any(line.startswith("snapshot.png") for line in stdout.splitlines())
    for folder in (early, late):
        _legend_and_scale_bar(folder / "snapshot.png")


def test_versions_name_the_pybullet_package(tmp_path: Path, capsys) -> None:
    path = write_ramp(tmp_path)
    rc, _, err = run_cli(capsys, "run", path, "--duration", 0.1, "--out", tmp_path / "o")
    assert rc == 0, err
    versions = read_summary(tmp_path / "o")["versions"]
    assert versions["pybullet"] == importlib.metadata.version("pybullet")
    assert re.fullmatch(r"\d+\.\d+\.\d+", versions["pybullet"])


def test_gui_without_a_display_exits_2_and_points_to_xvfb(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    path = write_ramp(tmp_path)
    out = tmp_path / "out"
    monkeypatch.delenv("DISPLAY", raising=False)
    rc, _, err = run_cli(capsys, "run", path, "--gui", "--out", out)
    assert rc == 2
    msg = one_error(err)
    assert "the pybullet GUI needs a display (DISPLAY is not set)" in msg
    assert "xvfb-run -a" in msg
    if ctypes.util.find_library("X11") is not None:
        monkeypatch.setenv("DISPLAY", ":987")  # no X server there
        rc, _, err = run_cli(capsys, "run", path, "--gui", "--out", out)
        assert rc == 2
        assert "cannot open the display ':987'" in one_error(err)
    assert_nothing_written(out, {"ramp_merge.toml"})


def test_the_run_line_counts_what_it_wrote(tmp_path: Path, capsys) -> None:
    path = write_ramp(tmp_path)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(capsys, "run", path, "--duration", 0.1, "--out", out)
    assert rc == 0, err
    last = stdout.splitlines()[-1]
    written = sorted(p.name for p in out.iterdir())
    assert last == f"wrote {len(written)} files into {out}: " + ", ".join(
        n for n in ("trajectory.csv", "summary.json", "snapshot.png", "causality.csv",
                    "learning.csv", "scenario.toml") if n in written
    )  # fmt: skip
    assert (out / "scenario.toml").read_text() == path.read_text()
    assert json.loads((out / "summary.json").read_text())["scenario_path"] == str(path.resolve())


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs xvfb-run (apt: xvfb)")
def test_gui_under_xvfb_writes_the_same_bytes_as_direct(tmp_path: Path) -> None:
    """The README's advice: ``xvfb-run -a bullet-cbf run ... --gui`` works headless."""
    path = write_ramp(tmp_path)
    env = dict(os.environ)
    root = str(Path(bullet_cbf.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    outs = {}
    for mode, prefix, extra in (("gui", ["xvfb-run", "-a"], ["--gui"]), ("direct", [], [])):
        outs[mode] = tmp_path / mode
        cmd = [*prefix, sys.executable, "-m", "bullet_cbf.cli", "run", str(path), "--seed", "3",
               "--duration", "1", "--no-progress", "--out", str(outs[mode]), *extra]  # fmt: skip
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
    for name in ("trajectory.csv", "summary.json"):
        assert (outs["gui"] / name).read_bytes() == (outs["direct"] / name).read_bytes()
