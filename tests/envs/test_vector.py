"""Claims about the vector-env helpers (:mod:`bullet_cbf.envs.vector`).

* a worker's env factory limits that process's BLAS / OpenMP pools to one thread;
* the async vector env's workers run the trials gymnasium seeds them with (worker i:
  seed + i), the same observations as one env made in this process;
* a bad worker count names the keyword.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import bullet_cbf  # noqa: F401
from bullet_cbf.envs.vector import async_vector_env, single_threaded

RAMP = "bullet_cbf/RampMerge-v0"


def test_the_factory_limits_the_thread_pools_to_one():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    with threadpoolctl.threadpool_limits(None):  # restored after the test
        env = single_threaded(RAMP, duration=1.0)()
        pools = threadpoolctl.threadpool_info()
        assert pools and all(p["num_threads"] == 1 for p in pools)
        assert env.unwrapped.sim is None and env.spec.kwargs["duration"] == 1.0
        env.close()


def test_bad_worker_counts_name_the_keyword():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            async_vector_env(RAMP, bad)


@pytest.mark.slow
def test_async_workers_run_the_seeded_trials_of_one_env():
    vec = async_vector_env(RAMP, 2)
    obs, _ = vec.reset(seed=5)
    action = np.array([[0.2], [0.2]], dtype=np.float32)
    stepped = [vec.step(action)[0] for _ in range(20)]
    vec.close()
    for i in range(2):
        env = gym.make(RAMP)
        first, _ = env.reset(seed=5 + i)
        assert np.array_equal(first, obs[i])
        for k in range(20):
            o, *_ = env.step(action[i])
            assert np.array_equal(o, stepped[k][i])
        env.close()
