"""One seed tree: every random draw of a trial comes from a named child of its seed."""

from __future__ import annotations

import numpy as np
import pytest

from bullet_cbf import scenario, seeds


def test_streams_are_deterministic_and_distinct():
    draws = {s: seeds.rng(7, s).random(4) for s in seeds.STREAMS}
    for s in seeds.STREAMS:
        np.testing.assert_array_equal(seeds.rng(7, s).random(4), draws[s])
        assert not np.array_equal(seeds.rng(8, s).random(4), draws[s])
    assert len({tuple(d) for d in draws.values()}) == len(seeds.STREAMS)


def test_unknown_stream_is_named():
    with pytest.raises(ValueError, match="unknown random stream 'noise'"):
        seeds.rng(0, "noise")


def test_start_positions_come_from_the_starts_stream():
    sc = scenario.load("ramp_merge")
    starts = sc.starts(11)
    rng = seeds.rng(11, "starts")
    for v in sc.spec.vehicles:
        if v.start.s is None:
            lo, hi = v.start.distance_to_merge
            assert starts[v.id] == sc.track.route(v.route).merge_s - rng.uniform(lo, hi)
    assert sc.trial_seed() == sc.spec.seed and sc.trial_seed(4) == 4
