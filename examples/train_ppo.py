"""PPO (Stable-Baselines3, default hyperparameters) on RampMerge-v0, with and without the filter.

    pip install 'bullet-cbf[rl]'           # stable-baselines3 and torch
    python examples/train_ppo.py           # 20k steps each, ≈ 6–7 min per agent on 2 cores
    python examples/train_ppo.py --steps 50000 --out runs/ppo.json

Trains one PPO agent on ``bullet_cbf/RampMerge-v0`` through
:class:`~bullet_cbf.envs.CbfSafetyFilter` and one on the bare env, with SB3's defaults
(``MlpPolicy``, n_steps 2048, batch 64, 10 epochs, lr 3e-4) and the env's defaults
(``speed`` action, normalised observation), then evaluates each deterministic
policy on 10 held-out seeds, both with and without the filter.  It uses the
``"progress"`` reward preset (``reward="progress"``, ``--reward``), with which its
numbers in ``docs/rl.md`` were measured; ``bullet-cbf reproduce rl`` is the benchmark
with the ``"time"`` reward, the cost and the baselines.  It prints the
learning curve (per PPO rollout: training episodes, the share that reached the goal,
collisions) and the evaluation table, and writes them as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

import bullet_cbf  # noqa: F401  (registers the ids)
from bullet_cbf.envs import CbfSafetyFilter

ENV_ID = "bullet_cbf/RampMerge-v0"
EVAL_SEEDS = range(10_000, 10_010)
"""Trials never used in training (training draws its trials from the env's np_random)."""


REWARD = "progress"
"""The reward preset of this example (the one its numbers in docs/rl.md were measured with)."""


def make_env(filtered: bool, seed: int | None = None, reward: str = REWARD) -> gym.Env:
    env = gym.make(ENV_ID, reward=reward)
    if filtered:
        env = CbfSafetyFilter(env)
    if seed is not None:
        env.reset(seed=seed)
    return env


def episode_record(info: dict[str, Any], ret: float, steps: int) -> dict[str, Any]:
    return {
        "success": bool(info["is_success"]),
        "collision": info["collision"]["count"] > 0,
        "off_road": bool(info["off_road"]),
        "completion_time": info["completion_time"],
        "return": ret,
        "steps": steps,
    }


def summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(episodes)
    times = [e["completion_time"] for e in episodes if e["completion_time"] is not None]
    return {
        "episodes": n,
        "success_rate": sum(e["success"] for e in episodes) / n if n else None,
        "collisions": sum(e["collision"] for e in episodes),
        "off_road": sum(e["off_road"] for e in episodes),
        "mean_return": float(np.mean([e["return"] for e in episodes])) if n else None,
        "mean_completion_time": float(np.mean(times)) if times else None,
    }


def train(filtered: bool, steps: int, seed: int = 0) -> tuple[Any, list[dict[str, Any]]]:
    """A PPO model trained for ``steps`` env steps, and its learning curve."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)

    class Curve(BaseCallback):
        """Per PPO rollout: the training episodes that ended in it."""

        def __init__(self) -> None:
            super().__init__()
            self.rows: list[dict[str, Any]] = []
            self.episodes: list[dict[str, Any]] = []
            self.ret, self.len = 0.0, 0

        def _on_step(self) -> bool:
            self.ret += float(self.locals["rewards"][0])
            self.len += 1
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                self.episodes.append(episode_record(info, self.ret, self.len))
                self.ret, self.len = 0.0, 0
            return True

        def _on_rollout_end(self) -> None:
            self.rows.append({"timesteps": self.num_timesteps, **summarise(self.episodes)})
            self.episodes = []

    env = make_env(filtered)
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    curve = Curve()
    model.learn(total_timesteps=steps, callback=curve)
    env.close()
    return model, curve.rows


def evaluate(model: Any, filtered: bool, seeds=EVAL_SEEDS) -> dict[str, Any]:
    """The deterministic policy on held-out trials."""
    episodes = []
    env = make_env(filtered)
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        ret, n = 0.0, 0
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += reward
            n += 1
            if terminated or truncated:
                break
        episodes.append(episode_record(info, ret, n))
    env.close()
    return summarise(episodes)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20_000, help="training env steps per agent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the results as JSON here")
    ap.add_argument("--only", choices=["filter", "none"], help="train one agent only")
    args = ap.parse_args(argv)
    results: dict[str, Any] = {"env": ENV_ID, "steps": args.steps, "seed": args.seed}
    for trained in ("filter", "none"):
        if args.only and trained != args.only:
            continue
        t0 = time.perf_counter()
        model, curve = train(trained == "filter", args.steps, args.seed)
        wall = time.perf_counter() - t0
        print(f"\nPPO trained {'with' if trained == 'filter' else 'without'} the filter "
              f"({args.steps} steps, {wall:.0f} s)")  # fmt: skip
        print(" timesteps  episodes  goal  collisions  off-road  mean return")
        for row in curve:
            rate = row["success_rate"]
            print(
                f" {row['timesteps']:9d}  {row['episodes']:8d}  "
                f"{'  –' if rate is None else f'{rate:4.0%}'}  {row['collisions']:10d}  "
                f"{row['off_road']:8d}  {row['mean_return'] or 0.0:11.1f}"
            )
        evals = {f"eval_{m}": evaluate(model, m == "filter") for m in ("filter", "none")}
        for mode, ev in evals.items():
            print(
                f" {mode:12s} goal {ev['success_rate']:.0%} of {ev['episodes']}, "
                f"collisions {ev['collisions']}, off-road {ev['off_road']}, "
                f"mean return {ev['mean_return']:.1f}, mean completion "
                f"{ev['mean_completion_time'] or float('nan'):.2f} s"
            )
        results[f"trained_{trained}"] = {"wall_s": wall, "curve": curve, **evals}
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2)
    return results


if __name__ == "__main__":
    main()
