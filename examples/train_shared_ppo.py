"""One shared PPO policy for several cars of the PettingZoo env, through SuperSuit.

    pip install 'bullet-cbf[rl,marl]'       # stable-baselines3, torch, pettingzoo, supersuit
    python examples/train_shared_ppo.py     # roundabout, cars s1–s7, 2 PPO rollouts
    python examples/train_shared_ppo.py --steps 60000 --out runs/shared.json

:func:`bullet_cbf.envs.parallel_env` with the seven other cars of ``roundabout`` as
agents (the ego keeps its impact-aware driver), turned into an SB3 vector env by
SuperSuit: ``pad_observations_v0`` (the cars' observations differ in length: a route
without a merge point has no ``distance_to_merge``; padded with zeros to the longest),
``black_death_v3`` (an agent that is done keeps a zero observation and reward until the
episode ends, so the vector keeps one slot per car; SuperSuit 3.11's ANDs terminations
and truncations, so that its episodes never end: :class:`BlackDeath` is it with the
OR, as SuperSuit's PR #265 fixes it), ``pettingzoo_env_to_vec_env_v1``
and ``concat_vec_envs_v1`` (one copy, in this process).  Every car's transitions train
one ``MlpPolicy`` with SB3's default hyperparameters (n_steps 2048 *per car*: one rollout
is 2048 env steps, 7 × 2048 samples).  The env's default reward (``"time"``) and cost.

The learning curve is printed per rollout (mean per-car return and cost of the episodes
that ended in it); the deterministic shared policy is then evaluated on held-out trials
beside the scenario's own drivers for the same cars (``cbf_qp``), per car and episode:
return, collisions, cost, the share that reached their goal (cars with one).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np

import bullet_cbf  # noqa: F401
from bullet_cbf.envs import parallel_env

SCENARIO = "roundabout"
AGENTS = ["s1", "s2", "s3", "s4", "s5", "s6", "s7"]
EVAL_SEEDS = range(10_000, 10_005)


def black_death(env):
    """``supersuit.black_death_v3`` with the end of an episode fixed: every live agent
    terminated *or* truncated (SuperSuit 3.11 requires both at once, which never happens)."""
    from supersuit.multiagent_wrappers.black_death import black_death_par

    class BlackDeath(black_death_par):
        def step(self, actions):
            live = list(self.env.agents)
            obs, rewards, terms, truncs, infos = self.env.step({a: actions[a] for a in live})
            done = all(terms[a] or truncs[a] for a in live)
            for a in self.agents:
                if a not in obs:  # done earlier: a zero observation, no reward
                    obs[a] = np.zeros_like(self.observation_space(a).low)
                    rewards[a], infos[a] = 0.0, {}
            dones = dict.fromkeys(self.agents, done)
            if done:
                self.agents = []
            return obs, rewards, dones, dict(dones), infos

    return BlackDeath(env)


def make_vec_env(scenario: str = SCENARIO, agents: list[str] = AGENTS):
    """The PettingZoo env as one SB3 VecEnv with a slot per car."""
    import supersuit as ss

    env = parallel_env(scenario, agents=agents)
    env = ss.pad_observations_v0(env)
    env = black_death(env)
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(venv, 1, num_cpus=0, base_class="stable_baselines3")
    # SB3 seeds its env (PPO(seed=...)) through VecEnv.seed, which SuperSuit 3.11's
    # ConcatVecEnv lacks: seeding it is a reset with that seed
    inner = vec.venv
    if not hasattr(inner, "seed"):
        inner.seed = lambda seed=None: inner.reset(seed=seed)
    return vec


def train(steps: int, seed: int = 0, scenario: str = SCENARIO, agents: list[str] = AGENTS):
    """(model, learning curve): ``steps`` env steps (× len(agents) samples)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    venv = make_vec_env(scenario, agents)
    n = venv.num_envs

    class Curve(BaseCallback):
        """Per rollout: the per-car episodes that ended in it (a car's episode ends at
        its own termination, or at the episode's end for the ones still driving)."""

        def __init__(self) -> None:
            super().__init__()
            self.rows: list[dict[str, Any]] = []
            self.ret = np.zeros(n)
            self.live = np.ones(n, dtype=bool)
            self.eps: list[tuple[float, float, bool]] = []

        def _on_step(self) -> bool:
            rewards, dones, infos = (
                self.locals["rewards"],
                self.locals["dones"],
                self.locals["infos"],
            )
            self.ret += rewards
            for i, info in enumerate(infos):
                # black death: after its own end a car's info is empty until the episode's
                if self.live[i] and "episode_cost" in info and (
                    info["collision"]["step"] or info["off_road"]
                    or info["completion_time"] is not None or dones[i]
                ):  # fmt: skip
                    self.eps.append(
                        (self.ret[i], info["episode_cost"], info["collision"]["count"] > 0)
                    )
                    self.live[i] = False
                if dones[i]:
                    self.ret[i], self.live[i] = 0.0, True
            return True

        def _on_rollout_end(self) -> None:
            e = self.eps
            self.rows.append({
                "timesteps": self.num_timesteps, "car_episodes": len(e),
                "return": float(np.mean([x[0] for x in e])) if e else None,
                "cost": float(np.mean([x[1] for x in e])) if e else None,
                "collisions": int(sum(x[2] for x in e)),
            })  # fmt: skip
            self.eps = []

    model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0)
    curve = Curve()
    model.learn(total_timesteps=steps * n, callback=curve)
    venv.close()
    return model, curve.rows


def evaluate(model: Any | None, seeds=EVAL_SEEDS, scenario: str = SCENARIO,
             agents: list[str] = AGENTS) -> dict[str, Any]:  # fmt: skip
    """The shared policy (deterministic), or with ``model`` None the scenario's own drivers
    for the agents' cars, on held-out trials: per-car episode records, summarised."""
    env = parallel_env(scenario, agents=agents)
    width = max(env.observation_space(a).shape[0] for a in agents)
    cars = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        if model is None:
            for a in agents:
                env.driven.release(a)  # the scenario's controller drives the car
        ret = dict.fromkeys(agents, 0.0)
        final: dict[str, dict] = {}
        while env.agents:
            if model is None:  # the command each driver applied last tick (comfort term)
                actions = {a: env.driven.seats[a].speed_to_action(env.sim.agents[a].cmd)
                           for a in env.agents}  # fmt: skip
            else:
                batch = np.zeros((len(env.agents), width), dtype=np.float32)
                for i, a in enumerate(env.agents):
                    batch[i, : obs[a].shape[0]] = obs[a]
                acts, _ = model.predict(batch, deterministic=True)
                actions = {a: acts[i] for i, a in enumerate(env.agents)}
            obs, rewards, _, _, infos = env.step(actions)
            for a, r in rewards.items():
                ret[a] += r
            final.update(infos)
        for a in agents:
            info = final[a]
            cars.append({
                "seed": seed, "car": a, "return": ret[a],
                "collision": info["collision"]["count"] > 0, "cost": info["episode_cost"],
                "goal": info["completion_time"] is not None, "off_road": bool(info["off_road"]),
            })  # fmt: skip
    env.close()
    return {
        "car_episodes": len(cars),
        "mean_return": float(np.mean([c["return"] for c in cars])),
        "collisions": sum(c["collision"] for c in cars),
        "mean_cost": float(np.mean([c["cost"] for c in cars])),
        "goal_share": float(np.mean([c["goal"] for c in cars])),
        "off_road": sum(c["off_road"] for c in cars),
        "cars": cars,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=4096, help="env steps (× 7 cars' samples)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    model, curve = train(args.steps, args.seed)
    wall = time.perf_counter() - t0
    print(f"shared PPO on {SCENARIO}, cars {', '.join(AGENTS)}: {args.steps} env steps "
          f"({args.steps * len(AGENTS)} samples), {wall:.0f} s")  # fmt: skip
    print(" timesteps  car-episodes  mean return  mean cost  collisions")
    for row in curve:
        ret = "–" if row["return"] is None else f"{row['return']:.1f}"
        cost = "–" if row["cost"] is None else f"{row['cost']:.2f}"
        print(f" {row['timesteps']:9d}  {row['car_episodes']:12d}  {ret:>11s}  {cost:>9s}  "
              f"{row['collisions']:10d}")  # fmt: skip
    results: dict[str, Any] = {"scenario": SCENARIO, "agents": AGENTS, "steps": args.steps,
                               "wall_s": wall, "curve": curve}  # fmt: skip
    for name, m in (("shared PPO", model), ("cbf_qp drivers", None)):
        ev = evaluate(m)
        results[name] = ev
        print(f" {name:15s} {ev['car_episodes']} car-episodes: mean return "
              f"{ev['mean_return']:.1f}, collisions {ev['collisions']}, mean cost "
              f"{ev['mean_cost']:.2f}, off road {ev['off_road']}")  # fmt: skip
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=1)
    return results


if __name__ == "__main__":
    main()
