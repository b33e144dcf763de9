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
5. **SAC** — Stable-Baselines3's SAC with its default hyperparameters (``MlpPolicy``
   256×256, buffer 10⁶, batch 256, lr 3e-4, one gradient step per env step, learning
   from step 100, automatic entropy), the same steps and seeds, unfiltered.  Its policy
   is a tanh-squashed Gaussian, so its mean action cannot leave the action box; PPO's
   Gaussian is clipped by SB3 instead, and with these rewards its mean runs past the end
   of the box (full speed), where the clipped samples carry no gradient back (the
   "saturated actions" column; ``docs/rl.md``).

Every policy is evaluated deterministically on the held-out trials :data:`HELD_OUT`
(seeds nobody looked at while choosing the reward weights or the budget).  Reported per
method: mean return ± std, success rate, episodes with a collision, mean episode cost,
completion time ± std (successful episodes), and the filter's interventions per episode
(ticks at which it changed the action; overrides of the behaviour rows among them).
The learning curves (mean training-episode return and cost per 2048 env steps, mean and
min–max over the training seeds) are ``learning_curves.png``.

Outputs in ``DIR`` (:mod:`.rl_report` runs the stages and writes them): ``rl.json`` (everything,
per episode), ``rl.md`` (the tables), ``learning_curves.png``, and ``stages/`` (each
finished stage and the trained models: a rerun into the same folder resumes).
"""

from __future__ import annotations

import math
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
"""Training seeds of every learned row (network initialisation, exploration and the
training trials)."""
STEPS = 30_000
"""Env steps per training run (PPO: 15 rollouts of 2048; ≈ 250–400 episodes; ≈ 5 min on
one core of the 2-core reference machine; SAC, one gradient step per env step: ≈ 11 min)."""
CURVE_STEPS = 2048
"""A learning-curve row per this many env steps (PPO's rollout length; SAC's last
30 000 − 14·2048 = 1328 steps fall in no row)."""
LEARNERS: dict[str, tuple[str, bool]] = {
    "PPO": ("PPO", False),
    "PPO + CbfSafetyFilter (brake)": ("PPO", True),
    "SAC": ("SAC", False),
}
"""The learned rows of the table: name → (SB3 algorithm, trained and evaluated through
the filter)."""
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


class LearnedPolicy:
    """An SB3 model as a :data:`Policy`; ``mean`` is the policy's mean action of the last
    call: PPO's Gaussian mean before SB3 clips it to [−1, 1] (|mean| ≥ 1: the action is
    saturated), SAC's squashed mean tanh(μ) (inside the box)."""

    def __init__(self, model, deterministic: bool = True) -> None:
        self.model, self.deterministic, self.mean = model, deterministic, 0.0

    def __call__(self, obs, env):
        import torch

        with torch.no_grad():
            t = torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
            policy = self.model.policy
            if hasattr(policy, "get_distribution"):  # PPO: a clipped Gaussian
                self.mean = float(policy.get_distribution(t).distribution.mean[0, 0])
            else:  # SAC: the actor's deterministic action is the squashed mean
                self.mean = float(policy.actor(t, deterministic=True)[0, 0])
        return self.model.predict(obs, deterministic=self.deterministic)[0]


def ppo_policy(model, deterministic: bool = True) -> Policy:
    """The :data:`Policy` of a trained SB3 model (PPO or SAC)."""
    return LearnedPolicy(model, deterministic)


def train_ppo(
    filtered: bool,
    steps: int = STEPS,
    seed: int = 0,
    save: Path | None = None,
    **env_kwargs: Any,
) -> tuple[Any, list, list]:
    """:func:`train_agent` with PPO."""
    return train_agent("PPO", filtered, steps, seed, save, **env_kwargs)


def train_agent(
    algorithm: str,
    filtered: bool,
    steps: int = STEPS,
    seed: int = 0,
    save: Path | None = None,
    **env_kwargs: Any,
) -> tuple[Any, list, list]:
    """(model, learning curve per :data:`CURVE_STEPS` env steps, training trial seeds) of
    one run of SB3's ``algorithm`` (``"PPO"`` or ``"SAC"``) with its default
    hyperparameters; ``env_kwargs``: to ``gymnasium.make``."""
    import stable_baselines3
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    if algorithm not in ("PPO", "SAC"):
        raise ValueError(f"algorithm: 'PPO' or 'SAC', got {algorithm!r}")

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
            if self.num_timesteps % CURVE_STEPS == 0:
                self._row()
            return True

        def _row(self) -> None:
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
    model = getattr(stable_baselines3, algorithm)(
        "MlpPolicy", env, seed=seed, device="cpu", verbose=0
    )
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
