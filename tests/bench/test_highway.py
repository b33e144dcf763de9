"""The bench's HighwayEnv reference is optional: without it the bench says what to install."""

from __future__ import annotations

import sys

from bullet_cbf.bench import highway


def test_missing_highway_env_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "highway_env", None)  # import highway_env → ImportError
    out = highway.bench(seconds=1.0)
    assert set(out) == {"missing"}
    assert "pip install 'bullet-cbf[bench]'" in out["missing"]
