"""The ego's CMS monitor on the simulated roundabout: layout, ROC AUC, alignment, figure.

Measured with acceleration-level drivers (``barrier = "hocbf"``, lag 15, gate h ≤ 17.5),
seeds 0-2: s5 constrained in 3/3 trials (by s4 and s6), AUC 0.955 over all pair-ticks,
0.938 (ring, 19 positives) and 0.911 (merging, 75 positives), no collision, 90
infeasible ticks (s5 56, s4 26, s6 8: the acceleration-level condition mostly acts
through short infeasible episodes whose fallback brakes, see
docs/barriers-and-safety.md); the unaligned, ungated index scored 0.53.  The lag was
chosen on development seeds 1000-1005 (AUC 0.962 at 15 against 0.948 at 25).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bullet_cbf import cli, scenario
from bullet_cbf.experiments import causality_eval as ce
from bullet_cbf.observation import Estimate
from bullet_cbf.sim.online import LearningSpec, OnlineLearning, gate_h_max

FAST_SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def fast_trials() -> list[dict]:
    return ce.run_trials("roundabout", FAST_SEEDS, workers=2)


def test_layout_constrains_the_target_and_the_auc_is_high(fast_trials: list[dict]) -> None:
    rep = ce.evaluate("roundabout", FAST_SEEDS, trials=fast_trials)
    assert rep["target"] == "s5" and rep["n_trials"] == len(FAST_SEEDS)
    # s5 is constrained in every trial, by at least two different neighbours overall
    assert rep["trials_active"] == len(FAST_SEEDS)
    assert len(rep["active_trials"]) >= 2, rep["active_trials"]
    assert rep["collisions"] == 0
    # the drivers' interventions: short infeasible episodes (≈ 1.5 s per trial), not standoffs
    assert sum(rep["infeasible_ticks"].values()) <= 40 * len(FAST_SEEDS)
    # the monitor's labels rank the truly constrained pair-ticks first
    assert rep["auc"] >= 0.9, rep["auc"]
    assert rep["positives"]["merging"] > 0 and rep["auc_by_type"]["merging"] >= 0.85
    # alignment and gate are what make it: the window-end index alone is far worse
    raw = rep["variants"]["lag 0, no gate"]["all"]
    assert raw is not None and rep["auc"] >= raw + 0.1, (raw, rep["auc"])
    # bookkeeping is consistent
    assert rep["positives"]["all"] == sum(rep["active_ticks"].values())
    assert 0.0 < rep["causal_fraction"] < 0.5
    assert rep["recall"] > 0.8


def test_records_are_the_aligned_and_gated_raw_index(fast_trials: list[dict]) -> None:
    tr = fast_trials[0]
    assert tr["lag"] == 15 and math.isfinite(tr["h_max"])
    rescored = ce.rescore(tr, tr["lag"], tr["h_max"])
    per = ce._series(tr)
    for k, d in per.items():
        got = np.array([r["index"] for r in tr["records"] if r["neighbour"] == k])
        np.testing.assert_allclose(got, rescored[k], atol=0, rtol=0)
        assert np.all(got[d["h"] > tr["h_max"]] == 0.0)
    n_ticks = {r["t"] for r in tr["records"]}
    assert len(tr["records"]) == len(n_ticks) * len(per)


def _est(name: str, x: float, y: float, vx: float, vy: float) -> Estimate:
    return Estimate(name, np.array([x, y]), np.array([vx, vy]), np.eye(4))


def test_online_lag_and_gate_on_synthetic_tracks() -> None:
    """Tick s is labelled with the index of the window ending at s + lag; beyond h_max
    the label is 0; lag 0 without gate keeps the window-end index (old behaviour)."""
    dt, n = 0.05, 60
    runs = {}
    for lag, gate in ((0, None), (7, 20.0)):
        spec = LearningSpec(target="j", window=12, lag=lag, gate_closing_speed=gate)
        ol = OnlineLearning(spec, "ego", "j", ["ego", "j", "near", "far"], dt, 6.0, np.ones(2))
        rng = np.random.default_rng(0)
        for i in range(n):
            t = i * dt
            v = 8.0 + 2.0 * np.sin(0.4 * i) + 0.1 * rng.standard_normal()
            est = {
                "j": _est("j", 10.0 * t, 0.0, v, 0.0),
                "near": _est("near", 10.0 * t + 9.0 + np.cos(0.4 * i), 0.0, 10.0, 0.0),
                "far": _est("far", 10.0 * t + 60.0 + np.cos(0.4 * i), 0.0, 10.0, 0.0),
            }
            ol.update(t, np.array([-50.0, 0.0]), est, {"near"} if 20 <= i < 30 else set())
        runs[lag] = ol
    old, new = runs[0], runs[7]
    for ol in (old, new):
        assert len(ol.records) == n * 3
        assert sum(r["truth_active"] for r in ol.records) == 10
    for r in old.records:
        assert r["index"] == r["raw_index"]
    assert math.isinf(old.h_max) and new.h_max == pytest.approx(gate_h_max(20.0, (0.1, 0.005), 6.0))
    by = {(round(r["t"] / dt), r["neighbour"]): r for r in new.records}
    for s in range(n):
        for k in ("ego", "near", "far"):
            r = by[(s, k)]
            later = by[(min(s + 7, n - 1), k)]["raw_index"]
            expected = later if r["h"] is not None and r["h"] <= new.h_max else 0.0
            assert r["index"] == expected and r["causal"] == int(expected > 0.5)
    assert all(by[(s, "far")]["index"] == 0.0 for s in range(n))  # 60 m away: h ≈ 99
    assert any(by[(s, "near")]["index"] > 0.5 for s in range(n))
    summary = new.summary()
    assert summary["lag"] == 7 and summary["threshold"] == 0.5
    assert summary["causal_ticks"] == sum(r["causal"] for r in new.records)


def assert_png(path: Path) -> None:
    assert path.exists(), path
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        dpi = im.info.get("dpi", (0, 0))[0]
        a = np.asarray(im.convert("RGB"), dtype=float)
    assert w >= 900 and h >= 500, (w, h)
    assert round(dpi) == 150, dpi
    assert a.std() > 5, "blank image"
    assert np.mean(a.min(axis=2) < 200) > 0.01, "almost nothing drawn"
    # several colours: the per-neighbour lines and shading, not only black on white
    sat = a.max(axis=2) - a.min(axis=2)
    assert np.mean(sat > 60) > 0.002


def test_figure_from_records_and_from_a_run_folder(
    fast_trials: list[dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = ce.figure_cms(fast_trials[0]["records"], tmp_path / "from_records.png", threshold=0.5)
    assert_png(png)
    run = tmp_path / "run"
    code = cli.main(
        ["run", "roundabout", "--seed", "1", "--duration", "8", "--no-progress", "--out", str(run)]
    )
    assert code == 0 and (run / "causality.csv").exists()
    capsys.readouterr()
    assert cli.main(["plot", str(run)]) == 0
    assert "causality.png" in capsys.readouterr().out
    assert_png(run / "figures" / "causality.png")


def test_the_backends_give_the_trials_of_one_process() -> None:
    """run_trials on a batch backend (2 workers) returns what it returns in-process (as
    JSON text: an α MSE may be NaN, which equals nothing)."""
    seeds = [4, 5]
    here = ce.run_trials("roundabout", seeds, workers=1, duration=3.0)
    there = ce.run_trials("roundabout", seeds, workers=2, duration=3.0)
    assert json.dumps(there, sort_keys=True) == json.dumps(here, sort_keys=True)
    assert [t["seed"] for t in here] == seeds and here[0]["records"]


def test_reproduce_causality_writes_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bullet_cbf.batch import trial_seed

    out = tmp_path / "cms"
    argv = ["reproduce", "causality", "--trials", "2", "--duration", "3", "--workers", "2"]
    assert cli.main([*argv, "--no-progress", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "ROC AUC" in printed and "causality.json" in printed
    doc = json.loads((out / "causality.json").read_text())
    assert [r["type"] for r in doc["rows"]] == ["all", *ce.PAIR_TYPES]
    seeds = [trial_seed(0, i) for i in range(2)]
    assert doc["meta"]["seeds"] == seeds
    trials = ce.run_trials("roundabout", seeds, duration=3.0)
    rep = ce.evaluate("roundabout", seeds, trials=trials)
    assert doc["meta"]["pair_ticks"] == rep["pair_ticks"]
    assert doc["meta"]["positives"] == rep["positives"]


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["causality", "--barrier", "hocbf"], "--barrier"),
        (["efficiency", "--scenario", "roundabout"], "--scenario"),
        (["causality", "--retry-failed"], "--retry-failed"),
        (["causality", "--scenario", "no_such_scenario"], "no_such_scenario"),
    ],
)
def test_bad_reproduce_options_exit_2_naming_the_option(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], option: str
) -> None:
    out = tmp_path / "never"
    assert cli.main(["reproduce", *args, "--trials", "1", "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and option in err[0], err
    assert not out.exists()


def test_snapshot_figure(tmp_path: Path) -> None:
    png = ce.figure_snapshot(scenario.load("roundabout"), 0, 2.5, tmp_path / "snap.png")
    with Image.open(png) as im:
        a = np.asarray(im.convert("RGB"), dtype=float)
    assert a.std() > 5 and im.size[0] >= 800


@pytest.mark.slow
def test_twenty_seeds_auc_per_pair_type() -> None:
    rep = ce.evaluate("roundabout", range(20), workers=2)
    assert rep["trials_active"] >= 16, rep["trials_active"]
    assert len(rep["active_trials"]) >= 2
    assert rep["collisions"] == 0
    assert rep["auc"] >= 0.85, rep["auc"]
    scored = [ty for ty in ce.PAIR_TYPES if rep["positives"][ty] > 0]
    assert "merging" in scored and "ring" in scored
    for ty in scored:
        assert rep["auc_by_type"][ty] >= 0.85, (ty, rep["auc_by_type"])


def test_closed_form_equals_bruteforce_on_simulator_data() -> None:
    """Issue claim: closed-form leave-one-out == retraining (1e-8 relative) on the
    ego's own estimates of a roundabout run: u = |v̂_s5| and h_s5,k from the trackers."""
    from bullet_cbf.causality import cms_index, cms_index_bruteforce
    from bullet_cbf.cbf import barrier_h
    from bullet_cbf.sim import Simulation

    sc = scenario.load("roundabout")
    rows: list[dict[str, float]] = []

    def hook(sim: Simulation, tick: object) -> None:
        est = sim.estimates[sim.observer]
        if "s5" in est:
            row = {"u": est["s5"].speed}
            for k, e in est.items():
                if k != "s5":
                    row[k] = float(barrier_h(est["s5"].position, e.position, 6.0))
            rows.append(row)

    with Simulation(sc, seed=1, duration=8.0) as sim:
        sim.hooks.append(hook)
        sim.run()
    u = np.array([r["u"] for r in rows])
    checked = 0
    for k in ("s3", "s4", "s7"):
        h = np.array([r.get(k, math.nan) for r in rows])
        for start in range(0, len(u) - 30, 15):
            w = slice(start, start + 30)
            if not np.isfinite(h[w]).all():
                continue
            fast, slow = cms_index(h[w], u[w]), cms_index_bruteforce(h[w], u[w])
            assert fast == pytest.approx(slow, rel=1e-8, abs=1e-12)
            checked += 1
    assert checked >= 10
