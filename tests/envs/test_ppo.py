"""PPO learns on RampMerge-v0 (slow; needs ``pip install 'bullet-cbf[rl]'``).

Stable-Baselines3's PPO with its default hyperparameters and the env's default action
type (``speed``), 20k steps through :class:`~bullet_cbf.envs.CbfSafetyFilter`: the
deterministic policy reaches the goal in at least half of 10 held-out trials.  It is
``examples/train_ppo.py``'s training and evaluation, run as a test.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "train_ppo.py"


def _example():
    spec = importlib.util.spec_from_file_location("train_ppo", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_ppo_with_default_hyperparameters_reaches_the_goal_with_the_filter():
    pytest.importorskip("stable_baselines3")
    example = _example()
    model, curve = example.train(filtered=True, steps=20_000, seed=0)
    for row in curve:
        print(row)
    assert curve[-1]["timesteps"] <= 20_480  # one 2048-step rollout past 20k at most
    result = example.evaluate(model, filtered=True)
    print("evaluation with the filter:", result)
    assert result["episodes"] == 10
    assert result["success_rate"] >= 0.5
    assert result["collisions"] == 0
