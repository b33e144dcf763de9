"""The trial's surrogate safety measures: PET and TTC folded tick by tick equal the
whole-trial numpy computation they replaced (kept here as the reference), whatever
the chunking; and PET means what it says on two cars whose gap is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bullet_cbf import metrics
from bullet_cbf.metrics import PET_CELL, TrialMetrics, footprint_corners, time_to_collision

LENGTH, WIDTH, DT = 4.5, 1.9, 0.05


def reference_cell_ticks(corners, length, width, cell):
    """Distinct (cell x, cell y, tick) rows one car's rectangles cover (the old code)."""
    nu = max(2, math.ceil(2 * length / cell) + 1)
    nv = max(2, math.ceil(2 * width / cell) + 1)
    u = np.linspace(0.0, 1.0, nu)[None, :, None, None]
    v = np.linspace(0.0, 1.0, nv)[None, None, :, None]
    o = corners[:, None, None, 0]
    eu = (corners[:, 1] - corners[:, 0])[:, None, None]
    ev = (corners[:, 3] - corners[:, 0])[:, None, None]
    pts = (o + u * eu + v * ev).reshape(len(corners), -1, 2)
    cells = np.floor(pts / cell).astype(np.int64)
    ticks = np.broadcast_to(np.arange(len(corners))[:, None, None], (*cells.shape[:2], 1))
    return np.unique(np.concatenate([cells, ticks], axis=2).reshape(-1, 3), axis=0)


def reference_pet(corners, dt, length, width, cell=PET_CELL):
    """PET [s] per pair by sorting every (cell, tick) visit of two cars (the old code)."""
    n_c = corners.shape[1]
    keys = [reference_cell_ticks(corners[:, c], length, width, cell) for c in range(n_c)]
    out = np.full((n_c, n_c), np.inf)
    for i in range(n_c):
        for j in range(i + 1, n_c):
            both = np.concatenate([keys[i], keys[j]])
            owner = np.repeat([0, 1], [len(keys[i]), len(keys[j])])
            order = np.lexsort((both[:, 2], both[:, 1], both[:, 0]))
            b, o = both[order], owner[order]
            same = (b[1:, 0] == b[:-1, 0]) & (b[1:, 1] == b[:-1, 1]) & (o[1:] != o[:-1])
            if same.any():
                out[i, j] = out[j, i] = float(np.min(np.abs(b[1:, 2] - b[:-1, 2])[same])) * dt
    return out


def crossing_cars(rng, ticks, n):
    """(ticks, cars, 9) states of n cars on straight lines through a common area."""
    s = np.zeros((ticks, n, 9))
    t = np.arange(ticks) * DT
    for c in range(n):
        heading = rng.uniform(-np.pi, np.pi)
        speed = rng.uniform(3.0, 15.0)
        start = rng.uniform(-10, 10, 2) - speed * t[ticks // 2] * np.array(
            [math.cos(heading), math.sin(heading)]
        )
        s[:, c, 0] = start[0] + speed * t * math.cos(heading)
        s[:, c, 1] = start[1] + speed * t * math.sin(heading)
        s[:, c, 2] = heading
        s[:, c, 3] = speed * math.cos(heading)
        s[:, c, 4] = speed * math.sin(heading)
    return s


def folded(states, summary_every):
    """Run ``states`` through a TrialMetrics, summarising every ``summary_every`` ticks."""
    ticks, n, _ = states.shape
    m = TrialMetrics([f"c{k}" for k in range(n)], [True] * n, [5.0] * n, DT, LENGTH, WIDTH)
    out = None
    for k in range(ticks):
        m.record((k + 1) * DT, states[k], np.zeros(n, dtype=bool))
        if (k + 1) % summary_every == 0 or k == ticks - 1:
            out = m.summary(None)
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("summary_every", [1, 37, 10_000])
def test_folded_pet_and_ttc_equal_the_whole_trial_reference(seed, summary_every, monkeypatch):
    monkeypatch.setattr(metrics, "SSM_CHUNK", 50)  # several chunks in a short run
    rng = np.random.default_rng(seed)
    states = crossing_cars(rng, 160, 4)
    out = folded(states, summary_every)
    corners = footprint_corners(states[..., 0], states[..., 1], states[..., 2], LENGTH, WIDTH)
    pet = reference_pet(corners, DT, LENGTH, WIDTH)
    i, j = np.triu_indices(4, 1)
    ttc = time_to_collision(
        corners[:, i], corners[:, j], states[:, i, 3:5], states[:, j, 3:5], metrics.TTC_HORIZON
    ).min(axis=0)
    for k, (a, b) in enumerate(zip(i, j, strict=True)):
        key = f"c{a}-c{b}"
        want_pet = None if math.isinf(pet[a, b]) else pet[a, b]
        want_ttc = None if math.isinf(ttc[k]) else float(ttc[k])
        assert out["pet_min"][key] == want_pet
        assert out["ttc_min"][key] == want_ttc
    assert any(v is not None for v in out["pet_min"].values())  # the cars do cross


def test_pet_of_a_follower_is_its_time_gap():
    """Two cars on one line 20 m apart (centres) at 10 m/s: each cell the leader's rear
    leaves is reached by the follower's front (20 − length) / 10 = 1.55 s later."""
    ticks = 200
    t = np.arange(ticks) * DT
    s = np.zeros((ticks, 2, 9))
    s[:, 0, 0] = 20.0 + 10.0 * t
    s[:, 1, 0] = 10.0 * t
    s[:, :, 3] = 10.0
    out = folded(s, ticks)
    gap = (20.0 - LENGTH) / 10.0
    assert out["pet_min"]["c0-c1"] == pytest.approx(gap, abs=PET_CELL / 10.0 + DT)
    assert out["ttc_min"]["c0-c1"] is None  # same speed: never closing


def test_drac_of_a_car_closing_on_a_stopped_one():
    """A car at 10 m/s towards a stopped one whose rear is 20.5 m, then 20 m, ahead of
    its front: DRAC = v²/(2 gap), largest at the nearer tick, 100/40 m/s²."""
    s = np.zeros((2, 2, 9))
    s[:, 0, 0] = [0.0, 0.5]
    s[:, 1, 0] = 25.0  # centres 25 m apart: gap 25 − 4.5 = 20.5 m
    s[:, 0, 3] = 10.0
    out = folded(s, 2)
    assert out["drac_max"]["c0-c1"] == pytest.approx(10.0**2 / (2 * 20.0), rel=1e-9)


def test_hard_brakes_count_onsets_in_the_forms_reading_of_the_command():
    """Commands 0.3 m/s below the speed: 6 m/s² in the paper reading (1/Δt) — a hard
    brake — and 0.6 m/s² as a speed-loop target (k_v = 2) — not one.  Two separate
    episodes are two onsets; an emergency tick (infeasible flag) is a hard brake."""
    s = np.zeros((8, 2, 9))
    s[:, :, 5] = 10.0
    s[:, :, 6] = 10.0
    s[[1, 2, 5], :, 6] = 9.7
    s[7, 1, 8] = 1.0
    m = TrialMetrics(["p", "h"], [True, True], [5.0] * 2, DT, LENGTH, WIDTH, [1 / DT, 2.0])
    for k in range(len(s)):
        m.record((k + 1) * DT, s[k], np.zeros(2, dtype=bool))
    out = m.summary(None)
    assert out["hard_brakes"] == {"p": 2, "h": 1}
    assert out["infeasible_share"] == pytest.approx(1 / 16)
