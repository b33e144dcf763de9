"""Vector environments whose workers do not fight over the cores.

An env step is a few hundred small operations (4×4 Kalman updates, 8-car kernels, one
pybullet step): nothing in it gains from a second BLAS or OpenMP thread, while a worker
that starts with the library defaults sizes its pools to the machine's cores, so that
several workers (and a learner beside them) could oversubscribe the cores.
:func:`single_threaded` limits a worker's pools to one thread before it builds its env;
:func:`async_vector_env` is gymnasium's ``AsyncVectorEnv`` over such workers.  (Measured
on the shipped envs, ``bullet-cbf bench``: no difference beyond the noise, as their
4×4 algebra runs on one thread anyway; the limit guards a controller or a wrapper that
does larger linear algebra in the workers.)  ::

    from bullet_cbf.envs.vector import async_vector_env

    vec = async_vector_env("bullet_cbf/RampMerge-v0", workers=2)
    obs, infos = vec.reset(seed=0)          # worker i runs trial 0 + i, as gymnasium seeds
    obs, rewards, terminated, truncated, infos = vec.step(vec.action_space.sample())

Workers are spawned (``context="spawn"``: no forked pybullet or numba state) and
import the simulator once each; ``bullet-cbf bench`` reports that start-up apart from
the steady-state steps/s (:mod:`bullet_cbf.bench.envs`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The environment variables that size BLAS / OpenMP pools at import."""


def _make_single_threaded(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    from threadpoolctl import threadpool_limits

    import bullet_cbf  # noqa: F401  (registers the ids)

    threadpool_limits(1)  # the worker's BLAS and OpenMP pools (this process only)
    return gym.make(env_id, **kwargs)


def single_threaded(env_id: str, **kwargs: Any) -> Callable[[], gym.Env]:
    """A picklable env factory (``gymnasium.make(env_id, **kwargs)``) that first limits the
    calling process's BLAS and OpenMP pools to one thread (``threadpoolctl``)."""
    return functools.partial(_make_single_threaded, env_id, kwargs)


def async_vector_env(
    env_id: str, workers: int = 2, *, context: str = "spawn", **kwargs: Any
) -> gym.vector.AsyncVectorEnv:
    """gymnasium's ``AsyncVectorEnv`` of ``workers`` single-threaded processes, each
    ``gymnasium.make(env_id, **kwargs)``."""
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers: must be a whole number >= 1 (got {workers!r})")
    fns = [single_threaded(env_id, **kwargs) for _ in range(workers)]
    return gym.vector.AsyncVectorEnv(fns, context=context)
