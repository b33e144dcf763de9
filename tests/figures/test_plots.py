"""``bullet-cbf plot``: the figures exist, are real images with something drawn, and a GIF.

A figure "with something drawn" here: a PNG that opens, is at least 150 dpi-sized,
is not one flat colour, and has more ink (non-white pixels) than an empty frame.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bullet_cbf import batch, cli, scenario
from bullet_cbf.figures import plots, video
from bullet_cbf.paths import SCENARIOS_DIR

DURATION = 4.0
"""Simulated time of the test run [s]."""


def run_cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_figure(path: Path, min_ink: float = 0.01) -> None:
    assert path.exists(), path
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        w, h = im.size
        assert w >= 600 and h >= 300, (path, im.size)
        a = np.asarray(im.convert("RGB"), dtype=float)
    assert a.std() > 5, f"{path.name} is blank"
    ink = np.mean(a.min(axis=2) < 200)
    assert ink > min_ink, f"{path.name}: only {ink:.3%} of the pixels are drawn"
    pdf = path.with_suffix(".pdf")
    assert pdf.exists() and pdf.read_bytes()[:5] == b"%PDF-"


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plots") / "run"
    code = cli.main(
        [
            "run",
            "ramp_merge",
            "--seed",
            "3",
            "--duration",
            str(DURATION),
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return out


def test_plot_of_a_run_folder_draws_deviation_and_distance(
    capsys: pytest.CaptureFixture[str], run_folder: Path
) -> None:
    code, out, err = run_cli(capsys, "plot", run_folder)
    assert code == 0, err
    figs = run_folder / "figures"
    # ramp_merge has a [learning] target: the ego's online CMS learner wrote causality.csv
    for name in ("control_deviation", "distance", "causality"):
        assert_figure(figs / f"{name}.png")
        assert f"{figs / name}.png" in out


def test_the_distance_figure_has_the_dashed_safety_radius(run_folder: Path) -> None:
    summary = json.loads((run_folder / "summary.json").read_text())
    r_safe, source = plots.safety_radius(run_folder, summary, "ego")
    sc = scenario.load("ramp_merge")
    assert source != "assumed"
    assert r_safe == sc.resolve(sc.vehicle("ego"), "safety_radius")


def _fake_batch(folder: Path, scenario: str, method: str, times: list[float | None]) -> None:
    folder.mkdir(parents=True)
    ident = {"scenario": scenario, "controllers": {"ego": method}, "seed": 0, "duration": None}
    (folder / batch.MANIFEST).write_text(json.dumps({"identity": ident, "trials": len(times)}))
    with open(folder / batch.RESULTS, "w") as fh:
        for i, t in enumerate(times):
            fh.write(batch.encode_row({"index": i, "status": "ok", "task_time": t}) + "\n")


def test_plot_of_a_reproduce_folder_draws_completion_time_distributions(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    rng = np.random.default_rng(1)
    for sc, base in (("ramp_merge", 4.0), ("roundabout", 10.0)):
        for m, gain in (("impact_aware", 0.8), ("cbf_qp", 1.0)):
            times = [*np.round(base * gain + rng.normal(0, 1, 30), 2).tolist(), None]
            _fake_batch(tmp_path / sc / m, sc, m, times)
    code, _, err = run_cli(capsys, "plot", tmp_path)
    assert code == 0, err
    assert_figure(tmp_path / "figures" / "completion_times.png", min_ink=0.02)


def test_plot_of_a_batch_folder(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    _fake_batch(tmp_path / "b", "ramp_merge", "impact_aware", [3.1, 3.5, 4.0, None, 3.3])
    code, _, err = run_cli(capsys, "plot", tmp_path / "b")
    assert code == 0, err
    assert_figure(tmp_path / "b" / "figures" / "completion_times.png")


def test_video_of_a_run_is_an_animated_gif_of_the_trial(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, run_folder: Path
) -> None:
    code, out, err = run_cli(capsys, "plot", run_folder, "--video", "--out", tmp_path)
    assert code == 0, err
    gif = tmp_path / "run.gif"
    assert f"wrote {gif}" in out
    with Image.open(gif) as im:
        # one frame every 2 control ticks of 0.05 s
        assert im.n_frames == round(DURATION / 0.05 / 2)
        assert im.size == (video.FRAME_SIZE, video.FRAME_SIZE)
        im.seek(im.n_frames // 2)
        a = np.asarray(im.convert("RGB"), dtype=float)
    assert a.std() > 5
    assert "--video: re-running the run" in out.splitlines()[0]  # said before it runs code
    # the ego (blue) is drawn to scale: a 4.5 × 1.8 m car at FRAME_SIZE px per 70 m (the
    # ramp's frame), below the legend (whose blue swatch is the same colour)
    blue = (a[:, :, 2] > 150) & (a[:, :, 0] < 80) & (a[:, :, 1] < 120)
    px_per_m = video.FRAME_SIZE / 70.0
    car = 4.5 * 1.8 * px_per_m**2
    assert 0.5 * car < blue[80:].sum() < 1.5 * car
    # a legend names the colours: dark text on white in the top-left corner
    corner = a[:60, :120].min(axis=2)
    assert (corner > 250).mean() > 0.3 and (corner < 80).sum() > 50


def test_plot_of_an_empty_folder_exits_2_with_one_message(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, _, err = run_cli(capsys, "plot", tmp_path)
    assert code == 2
    msgs = [line for line in err.splitlines() if line.startswith("bullet-cbf: error:")]
    assert len(msgs) == 1 and "nothing to plot" in msgs[0]


def test_fig2_of_a_folder_that_is_no_alpha_table_exits_2_naming_the_option(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, _, err = run_cli(capsys, "plot", tmp_path, "--fig2")
    assert code == 2
    msgs = [line for line in err.splitlines() if line.startswith("bullet-cbf: error:")]
    assert len(msgs) == 1 and "--fig2" in msgs[0] and "alpha-table" in msgs[0]
    assert not (tmp_path / "figures").exists()


# -- plotting never runs the folder's code ---------------------------------------------------
EVIL = """
from pathlib import Path

Path({marker!r}).write_text("controller code ran")

from bullet_cbf.control import Controller


class Evil(Controller):
    def act(self, obs):
        return 0.0
"""


def _plant_evil_scenario(folder: Path, marker: Path) -> None:
    """A scenario copy in ``folder`` whose ego runs evil.py (which writes ``marker`` when
    imported), with a safety radius of 7 m."""
    (folder / "evil.py").write_text(EVIL.format(marker=str(marker)))
    text = (SCENARIOS_DIR / "ramp_merge.toml").read_text()
    text = text.replace('controller = "impact_aware"', 'controller = "evil.py:Evil"')
    text = text.replace("safety_radius = 6.0", "safety_radius = 7.0")
    (folder / "scenario.toml").write_text(text)


def test_plotting_a_folder_never_imports_its_controllers(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, run_folder: Path
) -> None:
    marker = tmp_path / "ran.txt"
    # a run folder from before summary.json recorded the safety radius
    old_run = tmp_path / "old_run"
    shutil.copytree(run_folder, old_run, ignore=shutil.ignore_patterns("figures"))
    summary = json.loads((old_run / "summary.json").read_text())
    del summary["safety_radius"]
    (old_run / "summary.json").write_text(json.dumps(summary))
    _plant_evil_scenario(old_run, marker)
    # a batch folder and a reproduce folder holding the same scenario
    _fake_batch(tmp_path / "batch", "ramp_merge", "impact_aware", [3.1, 3.5, None])
    _plant_evil_scenario(tmp_path / "batch", marker)
    _fake_batch(tmp_path / "rep" / "ramp_merge" / "cbf_qp", "ramp_merge", "cbf_qp", [4.0, 4.2])
    _plant_evil_scenario(tmp_path / "rep" / "ramp_merge" / "cbf_qp", marker)
    for folder in (old_run, tmp_path / "batch", tmp_path / "rep"):
        code, _, err = run_cli(capsys, "plot", folder)
        assert code == 0, err
    assert not marker.exists()
    # the radius came from the copy, read as data
    assert plots.safety_radius(old_run, summary, "ego") == (7.0, "scenario.toml")
    new = json.loads((run_folder / "summary.json").read_text())
    assert plots.safety_radius(run_folder, new, "ego") == (6.0, "summary.json")


def test_plot_of_an_alpha_table_folder_draws_the_error_distributions(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from bullet_cbf.experiments.alpha_table.layout import METHOD_KEYS, REFERENCE_KEYS

    keys = [*METHOD_KEYS.values(), *REFERENCE_KEYS]
    rng = np.random.default_rng(3)
    trials = tmp_path / "trials"
    trials.mkdir()
    with open(trials / batch.RESULTS, "w") as fh:
        for i in range(12):
            row = {"index": i, "status": "ok"}
            row |= {f"se.{k}": float(rng.lognormal(-2, 1)) for k in keys}
            row["se.oracle"] = None if i % 3 else row["se.oracle"]
            fh.write(batch.encode_row(row) + "\n")
    (tmp_path / "alpha_table.json").write_text("{}")
    code, out, err = run_cli(capsys, "plot", tmp_path)
    assert code == 0, err
    assert_figure(tmp_path / "figures" / "alpha_errors.png", min_ink=0.02)
    assert "alpha_errors.pdf" in out


def test_the_deviation_figure_is_not_scaled_by_stops_after_the_task() -> None:
    """Each car's line ends at its completion (after it, cars only pull up at their route's
    end); a car that never deviates is named once, not drawn hidden under the others."""
    import matplotlib.pyplot as plt

    t = np.round(np.arange(1, 121) * 0.05, 2)

    def car(dev: np.ndarray) -> dict[str, np.ndarray]:
        return {"t": t, "cmd_speed": 20.0 + dev, "nominal_speed": np.full(t.size, 20.0)}

    ego = np.where((t > 1.0) & (t < 2.0), -3.0, 0.0)
    ego[t > 4.0] = -20.0  # stopped at the end of its route, after completing at 3.5 s
    s1 = np.where((t > 2.0) & (t < 2.5), -1.5, 0.0)
    traj = {"ego": car(ego), "s1": car(s1), "s2": car(np.zeros(t.size))}
    summary = {"completion_time": {"ego": 3.5, "s1": None, "s2": 5.0, "task": 3.5}}
    fig, ax = plt.subplots()
    colours = {"ego": "b", "s1": "r", "s2": "g"}
    plots._deviation_lines(ax, traj, ["s1", "s2", "ego"], "ego", colours, summary)
    labels = ax.get_legend_handles_labels()[1]
    assert "s2: 0 throughout" in labels and "s2" not in labels
    assert {"ego", "s1", "after the task", "task done (3.50 s)"} <= set(labels)
    ax.autoscale_view()
    assert ax.get_ylim()[0] > -5.0  # set by the ego's -3 m/s, not by its stop at -20
    ego_line = next(ln for ln in ax.get_lines() if ln.get_label() == "ego")
    assert ego_line.get_xdata().max() == pytest.approx(3.5)
    plt.close(fig)
