"""The alpha table (issue 6, Build 3–4): paper Table I over roundabout trials.

What must be true:

* a small run (12 trials, through ``bullet-cbf reproduce alpha-table``) in which
  "Ours w/CMS" has a lower median squared error than Parametric-CBF and NBF w/o CMS;
* the report has the paper's four columns per method with the paper's values and a
  relative error beside ours, as Markdown, CSV and JSON; rerunning resumes (no trial
  runs twice) and gives the same table;
* the ego's impact-aware controller receives ᾱ of the target during the run: its
  ``Observation.learned`` has samples > 0 at some tick, it is what the learner
  published one tick before, and the controller uses it;
* a trial without causal data reports no α (None), and the table leaves it out and
  counts it;
* Fig. 2a/2b are written for a trial of the folder (``bullet-cbf plot FOLDER --fig2``;
  a re-run gives the same row).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bullet_cbf import cli, scenario
from bullet_cbf.batch import BatchOptions, trial_seed
from bullet_cbf.batch.store import read_rows
from bullet_cbf.cbf import basis
from bullet_cbf.experiments.alpha_table import table as alpha_table

TRIALS = 12
WORKERS = 2


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory):
    """The acceleration-level drivers' table (``--barrier hocbf``): OUT/hocbf."""
    out = tmp_path_factory.mktemp("alpha") / "table"
    argv = ["reproduce", "alpha-table", "--trials", TRIALS, "--workers", WORKERS, "--seed", 0]
    argv += ["--barrier", "hocbf"]
    code = cli.main([str(a) for a in [*argv, "--out", out, "--no-progress"]])
    assert code == 0
    assert (out / "alpha_table.md").read_text() == (out / "hocbf" / "alpha_table.md").read_text()
    return out / "hocbf"


def _median(rows: list[dict], key: str) -> float:
    values = [r[f"se.{key}"] for r in rows if r[f"se.{key}"] is not None]
    assert values, f"no trial has a {key} estimate"
    return float(np.median(values))


def test_small_run_ours_beats_regression_and_nbf_without_cms(table):
    rows = read_rows(table / "trials")
    assert [r["index"] for r in rows] == list(range(TRIALS))
    assert all(r["status"] == "ok" for r in rows), [r.get("error") for r in rows]
    med = {k: _median(rows, k) for k in alpha_table.METHOD_KEYS.values()}
    assert med["ours_cms"] < med["parametric_cbf"], med
    assert med["ours_cms"] < med["nbf_no_cms"], med
    # the target really interacts, and the ego's CMS selects something in most trials
    assert sum(r["truth_active_samples"] > 0 for r in rows) >= TRIALS - 1
    assert sum(r["causal_samples"] > 0 for r in rows) >= TRIALS - 1
    for r in rows:  # true α in the documented range
        for i, (lo, hi) in enumerate(alpha_table.LAYOUT.alpha_range):
            assert lo <= r[f"alpha_true.{i}"] <= hi


def test_report_has_the_papers_columns_beside_ours(table):
    doc = json.loads((table / "alpha_table.json").read_text())
    heads = [c["header"] for c in doc["columns"]]
    for stat in ("average MSE (all)", "std MSE (all)", "average MSE (best 95 %)",
                 "std MSE (best 95 %)"):  # fmt: skip
        assert any(h.startswith(stat) for h in heads), (stat, heads)
    names = [r["method"] for r in doc["rows"]]
    assert names[:4] == list(alpha_table.METHOD_KEYS)
    for r in doc["rows"][:4]:
        paper = alpha_table.PAPER[r["method"]]
        for i, stat in enumerate(alpha_table.STATS):
            assert r[f"paper_{stat}"] == paper[i]
            assert math.isclose(
                r[f"rel_{stat}"], 100 * (r[stat] - paper[i]) / paper[i], rel_tol=1e-3, abs_tol=1e-3
            )  # fmt: skip (JSON: 6 digits)
        assert r["mse_best_mean"] <= r["mse_all_mean"] + 1e-12
    md = (table / "alpha_table.md").read_text()
    assert "average MSE (best 95 %) (paper)" in md and "rel. err." in md
    csv_head = (table / "alpha_table.csv").read_text().splitlines()[0]
    assert "mse_best_mean" in csv_head and "paper_mse_best_mean" in csv_head
    pngs = sorted(p.name for p in (table / "figures").glob("*.png"))
    assert any(p.startswith("alpha_plane_") for p in pngs)
    assert any(p.startswith("alpha_time_") for p in pngs)


def test_rerun_resumes_and_gives_the_same_table(table):
    before = json.loads((table / "alpha_table.json").read_text())["rows"]
    lines = (table / "trials" / "results.jsonl").read_text()
    options = BatchOptions(trials=TRIALS, seed=0, workers=1, progress=False)
    paths = alpha_table.reproduce_alpha_table(
        table.parent, options, figures=False, forms=("hocbf",)
    )
    assert (table / "trials" / "results.jsonl").read_text() == lines  # nothing re-run
    assert json.loads(paths["hocbf_json"].read_text())["rows"] == before


def test_the_ego_controller_receives_alpha_during_the_run(table):
    rows = read_rows(table / "trials")
    got = [r for r in rows if r["controller_ticks_with_alpha"] > 0]
    assert got, "the ego's controller never had a learned ᾱ"
    row = got[0]
    assert row["controller_first_alpha_t"] < row["sim_time"]
    base = scenario.with_barrier(alpha_table.table_scenario(), "hocbf")
    res = alpha_table.run_trial(base, row["trial_seed"])
    assert {k: v for k, v in res.row.items()} == {
        k: v for k, v in row.items() if k not in ("index", "trial_seed", "status")
    }  # same seed, same row (figures re-run trials)
    rec = res.recorder
    published = {rec.tick_of(p["t"]): p for p in rec.published}
    with_alpha = [c for c in rec.controller if c["samples"] > 0]
    assert len(with_alpha) == row["controller_ticks_with_alpha"]
    for c in with_alpha:
        k = rec.tick_of(c["t"])
        assert published[k - 1]["samples"] == c["samples"]
        np.testing.assert_allclose(c["alpha"], published[k - 1]["alpha"])
        np.testing.assert_allclose(c["used"], c["alpha"])  # ImpactAware uses ᾱ, not the prior


def test_no_estimate_is_reported_not_invented_and_left_out_of_the_table():
    def row(i: int, se: dict[str, float | None]) -> dict:
        r = {"index": i, "status": "ok", "no_causal_interval": se["ours_cms"] is None}
        r |= {f"se.{k}": v for k, v in se.items()}
        return r

    keys = list(alpha_table.METHOD_KEYS.values())
    rows = [row(i, dict.fromkeys(keys, 0.01 * (i + 1)) | {"online": None, "oracle": 0.5})
            for i in range(20)]  # fmt: skip
    rows.append(row(20, {"ours_cms": None, "nbf_cms": None, "parametric_cbf": 9.0,
                         "nbf_no_cms": 9.0, "online": None, "oracle": None}))  # fmt: skip
    report, counts = alpha_table.table_rows(rows)
    by = {r["method"]: r for r in report}
    assert counts["common"] == 20 and counts["no_causal_interval"] == 1
    assert by["Ours w/CMS"]["no_estimate"] == 1 and by["Parametric-CBF"]["no_estimate"] == 0
    for name in alpha_table.METHOD_KEYS:  # the trial without data is left out for all
        assert by[name]["trials"] == 20
        assert math.isclose(by[name]["mse_all_mean"], np.mean(0.01 * np.arange(1, 21)))
        assert math.isclose(by[name]["mse_best_mean"], np.mean(0.01 * np.arange(1, 20)))
        assert math.isclose(by[name]["mse_best_std"], np.std(0.01 * np.arange(1, 20), ddof=1))
    online = by[alpha_table.REFERENCE_KEYS["online"]]
    assert online["trials"] == 0 and online["mse_all_mean"] is None


def test_no_causal_data_gives_no_alpha():
    n = 50
    h = np.linspace(3.0, 0.5, n)
    series = {
        "k": {
            "h": h,
            "h_dot": np.gradient(h, 0.05),
            "causal": np.zeros(n, bool),
            "truth": np.zeros(n, bool),
        }
    }
    est, counts = alpha_table.estimate_all(series, {})
    assert est["ours_cms"] is None and est["nbf_cms"] is None and est["oracle"] is None
    assert est["parametric_cbf"] is not None and est["nbf_no_cms"] is not None
    assert counts["accepted"] == 0


def test_plot_fig2_writes_fig2_for_a_trial(table, tmp_path, capsys):
    out = tmp_path / "figs"
    code = cli.main(["plot", str(table), "--fig2", "--trial", "1", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "runs the controllers" in printed and "alpha_plane_trial1.png" in printed
    for stem in ("alpha_plane_trial1.png", "alpha_time_trial1.png", "alpha_trace_trial1.csv"):
        assert (out / stem).stat().st_size > 1000, stem
    trace = (out / "alpha_trace_trial1.csv").read_text().splitlines()
    assert trace[0].startswith("t,causal_neighbours,truth_active_neighbours")
    assert len(trace) == 1 + round(read_rows(table / "trials")[1]["sim_time"] / 0.05)


def test_trial_seed_and_draws_are_deterministic():
    a, b = alpha_table.draw(trial_seed(0, 3)), alpha_table.draw(trial_seed(0, 3))
    assert a == b
    assert alpha_table.draw(trial_seed(0, 4))["alpha"] != a["alpha"]
    speeds = a["speeds"][1::2]
    assert all(alpha_table.LAYOUT.pace_slow[0] <= s <= alpha_table.LAYOUT.pace_slow[1]
               for s in speeds)  # fmt: skip


def test_an_undefined_statistic_is_a_dash_not_zero(tmp_path):
    """With one trial (or one in the best 95 %) a std does not exist: "–", not 0.0000 and
    a "−100 %" relative error."""
    from bullet_cbf.experiments.report import write_table

    keys = [*alpha_table.METHOD_KEYS.values(), *alpha_table.REFERENCE_KEYS]
    rows = [{"index": 0, "status": "ok"} | {f"se.{k}": 0.04 for k in keys}]
    report, _ = alpha_table.table_rows(rows)
    for r in report:
        assert r["mse_all_mean"] == pytest.approx(0.04)
        assert r["mse_all_std"] is None and r["mse_best_std"] is None
        assert r["rel_mse_all_std"] is None and r["rel_mse_best_std"] is None
    paths = write_table(tmp_path, "t", "title", alpha_table._columns(), report)
    ours = next(ln for ln in paths["md"].read_text().splitlines() if ln.startswith("| Ours w/CMS"))
    cells = [c.strip() for c in ours.strip("|").split("|")]
    # mean, paper, rel | std, paper, rel | best mean, paper, rel | best std, paper, rel
    assert cells[4] == "–" and cells[6] == "–" and cells[10] == "–" and cells[12] == "–"
    assert "0.0000" not in ours and "-100" not in ours


def test_the_plane_figure_keeps_every_sample_inside_and_its_legend_outside(tmp_path, monkeypatch):
    """Fig. 2a: no sample clipped by the axes' limits; the legend below the panels, not
    on top of the data."""
    import matplotlib.pyplot as plt

    from bullet_cbf.experiments.alpha_table import figures as alpha_figures

    rng = np.random.default_rng(0)
    n = 300
    h = rng.uniform(0.0, 4.0, n)
    h_dot = -(1.2 * h + 0.05 * h**3) + rng.normal(0, 1.5, n)
    h_dot[:3] = [-12.0, 6.0, -9.0]  # outliers beyond any percentile-based range
    res = alpha_table.TrialResult(
        row={"target": "s5"},
        recorder=None,
        series={"s1": {"h": h, "h_dot": h_dot, "causal": rng.uniform(size=n) < 0.3}},
        estimates={"ours_cms": np.array([1.1, 0.04])},
        alpha_true=np.array([1.2, 0.05]),
        perf={},
    )
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    alpha_figures.plot_plane(res, tmp_path / "plane.png")
    (fig,) = figures
    ax3d, ax2 = fig.axes
    assert ax3d.get_legend() is None and ax2.get_legend() is None
    assert len(fig.legends) == 1
    legend_top = fig.legends[0].get_window_extent().transformed(fig.transFigure.inverted()).y1
    for ax in (ax3d, ax2):
        assert legend_top <= ax.get_position().y0 + 0.02  # below the panels
    lo, hi = ax2.get_ylim()
    assert lo < h_dot.min() and h_dot.max() < hi
    zlo, zhi = ax3d.get_zlim()
    assert zlo < h_dot.min() and h_dot.max() < zhi
    x = -(basis(h, 2) @ res.estimates["ours_cms"])
    assert ax2.get_xlim()[0] < x.min() and x.max() < ax2.get_xlim()[1]
    monkeypatch.undo()
    plt.close(fig)
