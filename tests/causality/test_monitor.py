"""The ego's online CMS monitor and its score (:mod:`bullet_cbf.causality.monitor`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bullet_cbf.causality import CausalityMonitor, roc_auc

WINDOW = 30
"""Samples per CMS window, the monitor's default (1.5 s at 20 Hz)."""
THRESHOLD = 0.5
"""Index above which a pair counts as causal (exp(−Δ) > 0.5 ⇔ Δ < 0.69)."""


def test_monitor_finds_the_braking_interaction() -> None:
    """Neighbour a approaches (h → 0.1 at t = 10 s) and the target brakes for it."""
    dt = 0.05  # [s], 20 Hz
    t = np.arange(400) * dt
    rng = np.random.default_rng(5)
    h_a = 0.1 + 0.4 * (t - 10.0) ** 2
    u = 20.0 - 12.0 * np.clip(1.0 - h_a, 0.0, None) ** 2 + rng.normal(0.0, 0.05, t.size)
    h_noise = 3.0 + rng.normal(0.0, 1.0, t.size)  # a neighbour the target ignores
    mon = CausalityMonitor("j", ["a", "noise", "gappy"], window=WINDOW, threshold=THRESHOLD)
    history = []
    for k in range(t.size):
        h = {"a": h_a[k], "noise": h_noise[k], "gappy": h_a[k]}
        if 150 <= k < 300:
            h["gappy"] = None if k % 2 else math.nan  # out of sensor range
        history.append(mon.update(t[k], u[k], h))
    assert all(np.isfinite(list(r.values())).all() for r in history)
    assert all(v == 0.0 for r in history[: WINDOW - 1] for v in r.values())
    assert all(history[k]["gappy"] == 0.0 for k in range(150, 300 + WINDOW - 1))

    spans = mon.intervals()
    assert spans["noise"] == []
    assert spans["gappy"] == []  # its braking ticks all fell into the gap
    (start, end) = spans["a"][0]
    assert len(spans["a"]) == 1
    # h_a < 1 (braking) for |t − 10| < 1.58 s; a window sees it up to 1.5 s later.
    assert 8.4 <= start <= 10.0 <= end <= 11.6 + WINDOW * dt
    assert not mon.active("a")  # long after the encounter
    assert mon.index("noise") < THRESHOLD


def test_monitor_rejects_unknown_neighbour_and_time_going_back() -> None:
    mon = CausalityMonitor("j", ["a"])
    mon.update(0.0, 20.0, {"a": 1.0})
    with pytest.raises(ValueError, match="unknown neighbour"):
        mon.update(0.05, 20.0, {"b": 1.0})
    with pytest.raises(ValueError, match="time must increase"):
        mon.update(0.0, 20.0, {"a": 1.0})


# --- scoring ---------------------------------------------------------------------------


def test_roc_auc_known_values() -> None:
    assert roc_auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert roc_auc([0.1, 0.2, 0.9, 0.95], [0, 0, 1, 1]) == 1.0
    assert roc_auc([0.9, 0.95, 0.1, 0.2], [0, 0, 1, 1]) == 0.0
    assert roc_auc([0.5, 0.5, 0.5], [0, 1, 1]) == 0.5  # all ties count half
    assert roc_auc([1.0, 1.0, 2.0], [False, True, True]) == pytest.approx(0.75)
    with pytest.raises(ValueError, match="both positive and negative"):
        roc_auc([0.1, 0.2], [1, 1])
