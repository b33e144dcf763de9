"""PPO learns on RampMerge-v0 (slow; needs ``pip install 'bullet-cbf[rl]'``).

Stable-Baselines3's PPO with its default hyperparameters and the env's default action
type (``speed``), 20k steps through :class:`~bullet_cbf.envs.CbfSafetyFilter`: the
deterministic policy reaches the goal in at least half of 10 held-out trials.  It is
``examples/train_ppo.py``'s training and evaluation, run as a test (its reward is the
``"progress"`` one it was measured with).  The RL benchmark's bar (issue 28): a trained
policy beats the best constant speed on held-out trials of the cautious ramp, an
untrained one does not — met by SAC, missed by PPO (xfail, with the measured numbers).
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


@pytest.mark.slow
@pytest.mark.xfail(
    reason="issue 28, measured (bullet-cbf reproduce rl, 30k steps, brake-form cautious car, "
    "2026-12-22): seed 0's deterministic policy scores -13.6 with 1 collision in 20 held-out "
    "trials against the constant 20 m/s (-3.9, 0 collisions); seeds 1 and 2: -8.8 (0) and "
    "-41.2 (8). PPO's clipped Gaussian saturates (24 % of its actions); SAC passes (below)",
    strict=False,
)
def test_trained_ppo_beats_the_best_constant_and_an_untrained_policy_does_not():
    """The RL benchmark's bar (``bullet_cbf.experiments.rl``, issue 28) on
    RampMergeCautious-v0 with the ``"time"`` reward: on the held-out trials, PPO trained
    with SB3's defaults for the benchmark's budget (seed 0) has a higher mean return than
    the best constant speed (the sweep's best on the development trials: 20 m/s, −3.9 and
    0 collisions on the held-out ones) with no more collisions; the same network untrained
    (its mean action, ≈ 12.5 m/s) does not pass that bar."""
    pytest.importorskip("stable_baselines3")
    from bullet_cbf.experiments import rl

    best_speed = rl.sweep_constants()["best"]
    best = rl.summarise(rl.evaluate_policy(rl.constant_policy(best_speed), False))
    untrained, _, _ = rl.train_ppo(False, steps=0, seed=0)
    before = rl.summarise(rl.evaluate_policy(rl.ppo_policy(untrained), False))
    print("best constant", best_speed, best["return"], best["collisions"])
    print("untrained", before["return"], before["collisions"])
    assert not rl.beats_constant(before, best)
    model, _, _ = rl.train_ppo(False, rl.STEPS, seed=0)
    after = rl.summarise(rl.evaluate_policy(rl.ppo_policy(model), False))
    print("trained", after["return"], after["collisions"], after["completion_time"])
    assert rl.beats_constant(after, best)


@pytest.mark.slow
def test_trained_sac_beats_the_best_constant_and_an_untrained_policy_does_not(tmp_path):
    """The same bar for SAC (SB3 defaults, tanh-squashed policy), as the benchmark states
    it: its row pools the three training seeds (30k steps each, ≈ 11 min per seed on one
    core), deterministic policies on the 20 held-out trials: a higher mean return than
    the development best constant with no more collisions per episode, 0 collisions and
    zero cost, and faster than the impact-aware ego (measured: 16.4 against −3.9, 0 of 60
    collisions, 4.59 against 6.07 s).  The untrained network (steps = 0) fails the bar."""
    pytest.importorskip("stable_baselines3")
    from bullet_cbf.experiments import rl, rl_report

    results = rl_report.run_benchmark(tmp_path, learners=["SAC"])
    sac, best = results["held_out"]["SAC"], results["held_out"]["best constant"]
    print({k: results["held_out"][k]["return"] for k in ("SAC", "best constant")})
    assert results["beats_best_constant"]["SAC vs best constant"]
    assert sac["episodes"] == 60 and sac["collisions"] == 0 and sac["cost"]["mean"] == 0.0
    faster = results["held_out"]["impact_aware"]["completion_time"]["mean"]
    assert sac["completion_time"]["mean"] < faster
    untrained, _, _ = rl.train_agent("SAC", False, steps=0, seed=0)
    before = rl.summarise(rl.evaluate_policy(rl.ppo_policy(untrained), False))
    print("untrained", before["return"], before["collisions"])
    assert not rl.beats_constant(before, best)
