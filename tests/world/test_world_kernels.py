"""The world's numba kernel is the Python it stands for, bit for bit
(:mod:`bullet_cbf.world.kernels`): where a car is on its route."""

from __future__ import annotations

import numpy as np
import pytest

from bullet_cbf.world.lowlevel import LowLevel, LowLevelParams
from bullet_cbf.world.track import RampHighway, Roundabout
from bullet_cbf.world.vehicle import CarParams


def routes():
    for track in (Roundabout(), RampHighway()):
        yield from track.routes.values()


@pytest.mark.parametrize("route", list(routes()), ids=lambda r: r.name)
def test_follow_is_locate_sample_and_speed_limit(route):
    """``LowLevel.follow`` == ``Path.locate`` + ``Path.sample`` + ``speed_limit``, exactly,
    for cars on and beside the route, hints off by metres, and both ends."""
    path = route.path
    low = LowLevel(path, CarParams(), LowLevelParams(), 0.05, 10.0)
    rng = np.random.default_rng(7)
    s_true = np.concatenate([rng.uniform(-5.0, path.length + 5.0, 400), [0.0, path.length]])
    for s in s_true.tolist():
        q = path.sample(s)
        off = rng.normal(scale=2.0)
        x = q.x - off * np.sin(q.heading) + rng.normal(scale=0.3)
        y = q.y + off * np.cos(q.heading) + rng.normal(scale=0.3)
        hint = s + rng.normal(scale=2.5)
        ref_s, ref_lat = path.locate((x, y), hint)
        got_s, got_lat, got_sample, got_limit = low.follow(x, y, hint)
        assert (got_s, got_lat) == (ref_s, ref_lat)
        assert got_sample == path.sample(ref_s)
        assert got_limit == low.speed_limit(ref_s)
