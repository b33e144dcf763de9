"""The RL benchmark (issue 28): learned policies beside the constant and CBF drivers.

``bullet-cbf reproduce rl --out DIR`` (or :func:`reproduce_rl`) on
``bullet_cbf/RampMergeCautious-v0`` (the cautious ramp, the efficiency env), with the
env's default reward (``"time"``, :mod:`bullet_cbf.envs.seats`) and its cost signal:

1. **Best constant** — every speed of :data:`CONSTANTS` held for the whole episode, on the
   development trials :data:`DEV_SEEDS`; the one with the highest mean return is the
   baseline (chosen there, reported on the held-out trials) and the bar of
   :func:`beats_constant`.  The same sweep on the held-out trials gives the best constant
   in hindsight (an oracle), reported beside it.
2. **cbf_qp**, **impact_aware** — the scenario's drivers in the ego's seat (its own
   barrier form), measured by the env's reward and cost.  The comfort term of a
   driver's episode is its command change one tick late (the env's action is the
   command the driver applied the tick before); its sum differs from the command's own
   by at most the last tick.
3. **PPO** — Stable-Baselines3's PPO with its default hyperparameters (``MlpPolicy``,
   n_steps 2048, batch 64, 10 epochs, lr 3e-4, γ 0.99), :data:`STEPS` env steps per
   training seed (:data:`TRAIN_SEEDS`), on trials drawn from the env's ``np_random``
   (never a development or held-out trial: checked).
4. **PPO with CbfSafetyFilter** — the same, trained and evaluated through
   :class:`~bullet_cbf.envs.CbfSafetyFilter` in the ``brake`` form (the braking-distance
   certificate of :mod:`bullet_cbf.backup`, never infeasible).

Every policy is evaluated deterministically on the held-out trials :data:`HELD_OUT`
(seeds nobody looked at while choosing the reward weights or the budget).  Reported per
method: mean return ± std, success rate, episodes with a collision, mean episode cost,
completion time ± std (successful episodes), and the filter's interventions per episode
(ticks at which it changed the action; overrides of the behaviour rows among them).
The learning curves (mean training-episode return and cost per PPO rollout, mean and
min–max over the training seeds) are ``learning_curves.png``.

Outputs in ``DIR`` (:mod:`.rl_report` writes the first three): ``rl.json`` (everything,
per episode), ``rl.md`` (the tables), ``learning_curves.png``, and ``stages/`` (each
finished stage and the trained models: a rerun into the same folder resumes).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

ENV_ID = "bullet_cbf/RampMergeCautious-v0"
"""The efficiency env: the cautious ramp (``ramp_merge_cautious``)."""
CONSTANTS = (10.0, 12.5, 15.0, 17.5, 20.0, 22.5, 25.0)
"""Constant desired speeds swept for the best-constant baseline [m/s] (25 = speed_max)."""
DEV_SEEDS = range(100, 120)
"""Development trials: the constant sweep, and where the reward weight was chosen."""
HELD_OUT = range(10_000, 10_020)
"""Held-out trials: every number of the table."""
TRAIN_SEEDS = (0, 1, 2)
"""PPO seeds (network initialisation, exploration and the training trials)."""
STEPS = 30_000
"""Env steps per PPO training run (15 rollouts of 2048; ≈ 250–400 episodes; ≈ 5 min on
one core of the 2-core reference machine)."""
FILTER_OPTIONS: dict[str, Any] = {"barrier": "brake"}
"""The :class:`~bullet_cbf.envs.CbfSafetyFilter` of the filtered PPO."""
DRIVERS = ("cbf_qp", "impact_aware")
"""Controllers measured in the ego's seat."""
LAYOUT = {"rl.json", "rl.md", "learning_curves.png", "stages"}
"""What ``reproduce rl`` writes into its folder."""


def make_env(filtered: bool = False, **kwargs: Any):
    """The benchmark's env (``kwargs`` to ``gymnasium.make``), through the brake-form
    filter when ``filtered``."""
    import gymnasium as gym

    import bullet_cbf  # noqa: F401  (registers the ids)
    from bullet_cbf.envs import CbfSafetyFilter

    env = gym.make(ENV_ID, **kwargs)
    return CbfSafetyFilter(env, **FILTER_OPTIONS) if filtered else env


def _driver(env, spec: str):
    """Hand the ego of the just-reset env to the controller ``spec`` for the episode."""
    from bullet_cbf import control
    from bullet_cbf.envs.seats import fallback_controller

    base = env.unwrapped
    d, ego = base.driven, base.ego
    if spec == d.episode_original.resolve(d.episode_original.vehicle(ego), "controller"):
        ctrl = fallback_controller(base.sim, d.episode_original, ego)
    else:
        ctrl = control.create(spec, {}, d.episode_original.controller_base(ego))
        ctrl = control.start(ctrl, ego, base.sim.seed)
    base.seat.release(ctrl)


Policy = Callable[[Any, Any], Any]
"""(observation, env) → action."""


def episode(env, seed: int, policy: Policy | None = None, driver: str | None = None) -> dict:
    """One episode of trial ``seed`` with ``policy`` (or the controller ``driver`` in the
    ego's seat): its return, success, collision, cost, completion time, interventions."""
    obs, info = env.reset(seed=seed)
    if driver is not None:
        _driver(env, driver)
    ego = env.unwrapped.sim.agents[env.unwrapped.ego]
    ret, steps, interventions, overrides, saturated = 0.0, 0, 0, 0, 0
    while True:
        if driver is not None:  # the command the driver applied last tick (comfort term)
            action = env.unwrapped.speed_to_action(ego.cmd)
        else:
            action = policy(obs, env)
            saturated += abs(getattr(policy, "mean", 0.0)) >= 1.0
        obs, reward, terminated, truncated, info = env.step(action)
        ret += float(reward)
        steps += 1
        report = info.get("safety_filter")
        if report is not None:
            interventions += bool(report["modified"])
            overrides += report["reason"] == "override"
        if terminated or truncated:
            break
    return {
        "seed": seed,
        "return": ret,
        "success": bool(info["is_success"]),
        "collision": info["collision"]["count"] > 0,
        "off_road": bool(info["off_road"]),
        "cost": float(info["episode_cost"]),
        "completion_time": info["completion_time"],
        "steps": steps,
        "interventions": interventions,
        "overrides": overrides,
        "saturated_share": saturated / steps,
    }


def _stat(values: Iterable[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "n": int(v.size)}  # fmt: skip


def summarise(episodes: list[dict]) -> dict[str, Any]:
    """The table's columns over ``episodes``."""
    n = len(episodes)
    return {
        "episodes": n,
        "return": _stat(e["return"] for e in episodes),
        "success_rate": sum(e["success"] for e in episodes) / n,
        "collisions": sum(e["collision"] for e in episodes),
        "off_road": sum(e["off_road"] for e in episodes),
        "cost": _stat(e["cost"] for e in episodes),
        "completion_time": _stat(e["completion_time"] for e in episodes),
        "interventions": _stat(e["interventions"] for e in episodes),
        "overrides": _stat(e["overrides"] for e in episodes),
        "saturated_share": _stat(e.get("saturated_share") for e in episodes),
    }


def constant_policy(speed: float) -> Policy:
    return lambda obs, env: env.unwrapped.speed_to_action(speed)


def sweep_constants(
    seeds: Iterable[int] = DEV_SEEDS, speeds=CONSTANTS, **env_kwargs: Any
) -> dict[str, Any]:
    """Every constant speed on ``seeds``: {speed: summary}, and the best (highest mean
    return; ties: fewer collisions).  ``env_kwargs``: to ``gymnasium.make`` (a reward
    weight, e.g. ``collision_penalty``)."""
    env = make_env(**env_kwargs)
    out = {}
    for v in speeds:
        out[str(v)] = summarise([episode(env, s, constant_policy(v)) for s in seeds])
    env.close()
    best = max(speeds, key=lambda v: (out[str(v)]["return"]["mean"], -out[str(v)]["collisions"]))
    return {"by_speed": out, "best": best}


def evaluate_policy(
    policy: Policy, filtered: bool, seeds: Iterable[int] = HELD_OUT, **env_kwargs: Any
) -> list:
    env = make_env(filtered, **env_kwargs)
    eps = [episode(env, s, policy) for s in seeds]
    env.close()
    return eps


def evaluate_driver(spec: str, seeds: Iterable[int] = HELD_OUT) -> list:
    env = make_env()
    eps = [episode(env, s, driver=spec) for s in seeds]
    env.close()
    return eps


class PpoPolicy:
    """A PPO model as a :data:`Policy`; ``mean`` is the Gaussian's mean action of the last
    call before SB3 clips it to [−1, 1] (|mean| ≥ 1: the action is saturated)."""

    def __init__(self, model, deterministic: bool = True) -> None:
        self.model, self.deterministic, self.mean = model, deterministic, 0.0

    def __call__(self, obs, env):
        import torch

        with torch.no_grad():
            t = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
            self.mean = float(self.model.policy.get_distribution(t).distribution.mean[0, 0])
        return self.model.predict(obs, deterministic=self.deterministic)[0]


def ppo_policy(model, deterministic: bool = True) -> Policy:
    return PpoPolicy(model, deterministic)


def train_ppo(
    filtered: bool,
    steps: int = STEPS,
    seed: int = 0,
    save: Path | None = None,
    **env_kwargs: Any,
) -> tuple[Any, list, list]:
    """(model, learning curve per rollout, training trial seeds) of one PPO run;
    ``env_kwargs``: to ``gymnasium.make``."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rows: list[dict] = []
            self.trials: list[int] = []
            self._eps: list[dict] = []
            self._ret = 0.0

        def _on_step(self) -> bool:
            self._ret += float(self.locals["rewards"][0])
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                self.trials.append(int(info["seed"]))
                self._eps.append({
                    "return": self._ret, "cost": float(info["episode_cost"]),
                    "success": bool(info["is_success"]),
                    "collision": info["collision"]["count"] > 0,
                })  # fmt: skip
                self._ret = 0.0
            return True

        def _on_rollout_end(self) -> None:
            eps = self._eps
            self.rows.append({
                "timesteps": self.num_timesteps, "episodes": len(eps),
                "return": float(np.mean([e["return"] for e in eps])) if eps else None,
                "cost": float(np.mean([e["cost"] for e in eps])) if eps else None,
                "success_rate": float(np.mean([e["success"] for e in eps])) if eps else None,
                "collisions": int(sum(e["collision"] for e in eps)),
            })  # fmt: skip
            self._eps = []

    env = make_env(filtered, **env_kwargs)
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    curve = Curve()
    if steps > 0:
        model.learn(total_timesteps=steps, callback=curve)
    env.close()
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        model.save(save)
    return model, curve.rows, curve.trials


def beats_constant(ppo: dict, constant: dict) -> bool:
    """The issue's bar: a higher mean held-out return with no more collisions (per episode:
    the PPO rows pool the training seeds, so they hold more episodes than a baseline's)."""
    rate = ppo["collisions"] / ppo.get("episodes", 1)
    return ppo["return"]["mean"] > constant["return"]["mean"] and (
        rate <= constant["collisions"] / constant.get("episodes", 1)
    )


def _stage(out: Path, name: str, run: Callable[[], Any]) -> Any:
    """A stage's result, from ``out/stages/name.json`` if a run already wrote it."""
    path = out / "stages" / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    value = run()
    print(f"[rl] {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=1))
    tmp.replace(path)
    return value


def run_benchmark(
    out: Path,
    *,
    steps: int = STEPS,
    train_seeds: Iterable[int] = TRAIN_SEEDS,
    held_out: Iterable[int] = HELD_OUT,
    dev_seeds: Iterable[int] = DEV_SEEDS,
) -> dict[str, Any]:
    """Every stage (resumed from ``out/stages``), the table and the figure."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    held_out, dev_seeds, train_seeds = list(held_out), list(dev_seeds), list(train_seeds)
    results: dict[str, Any] = {
        "env": ENV_ID,
        "reward": "time",
        "budget": {"steps": steps, "train_seeds": train_seeds, "algorithm": "SB3 PPO defaults"},
        "dev_seeds": dev_seeds,
        "held_out_seeds": held_out,
        "held_out": {},
        "episodes": {},
        "training": {},
    }
    sweep = _stage(out, "constants", lambda: sweep_constants(dev_seeds))
    results["constants"] = sweep
    best = sweep["best"]
    # the same sweep on the held-out trials: the best constant in hindsight (an oracle,
    # beside the development choice, which is the baseline)
    oracle = _stage(out, "constants_held_out", lambda: sweep_constants(held_out))
    results["constants_held_out"] = oracle
    results["held_out"]["best constant, chosen on the held-out trials"] = oracle["by_speed"][
        str(oracle["best"])
    ]
    evals = {
        "best constant": lambda: evaluate_policy(constant_policy(best), False, held_out),
        **{d: (lambda d=d: evaluate_driver(d, held_out)) for d in DRIVERS},
    }
    for name, run in evals.items():
        results["episodes"][name] = _stage(out, name.replace(" ", "_"), run)
    for name, filtered in (("PPO", False), ("PPO + CbfSafetyFilter (brake)", True)):
        runs, eps = [], []
        for seed in train_seeds:
            key = f"{'ppo_filter' if filtered else 'ppo'}_seed{seed}"

            def run(filtered=filtered, seed=seed, key=key) -> dict:
                t0 = time.perf_counter()
                model, curve, trials = train_ppo(
                    filtered, steps, seed, save=out / "stages" / f"{key}.zip"
                )
                wall = time.perf_counter() - t0
                leaked = sorted(set(trials) & (set(held_out) | set(dev_seeds)))
                if leaked:
                    raise RuntimeError(f"training drew held-out or development trials {leaked}")
                deterministic = evaluate_policy(ppo_policy(model), filtered, held_out)
                model.set_random_seed(seed)  # the stochastic evaluation's draws
                sampled = evaluate_policy(ppo_policy(model, False), filtered, held_out)
                return {"seed": seed, "wall_s": wall, "curve": curve, "training_episodes":
                        len(trials), "held_out": deterministic,
                        "held_out_stochastic": sampled}  # fmt: skip

            r = _stage(out, key, run)
            runs.append(r)
            eps += r["held_out"]
        results["training"][name] = [
            {k: v for k, v in r.items() if not k.startswith("held_out")} for r in runs
        ]
        results["episodes"][name] = eps
        sampled = [e for r in runs for e in r.get("held_out_stochastic", [])]
        if sampled:
            results["episodes"][f"{name}, stochastic policy"] = sampled
        results["per_seed"] = results.get("per_seed", {})
        results["per_seed"][name] = [summarise(r["held_out"]) for r in runs]
    for name, eps in results["episodes"].items():
        results["held_out"][name] = summarise(eps)
    bars = ("best constant", "best constant, chosen on the held-out trials")
    results["ppo_beats_best_constant"] = {
        f"{name} vs {bar}": beats_constant(results["held_out"][name], results["held_out"][bar])
        for name in ("PPO", "PPO + CbfSafetyFilter (brake)")
        for bar in bars
    }
    return results
