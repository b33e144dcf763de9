"""Where batch trials run: a local process pool (default) or a Ray cluster.

A backend takes a task (a module-level function, picklable by name: by default
:func:`bullet_cbf.batch.trial.run_task`) and picklable trial specs, and yields each
trial's result (``{"row": ..., "perf": ...}``) as it finishes, in completion order.
The specs are pulled lazily, at most ``workers`` ahead of the finished ones, so that
a caller can make the next spec from the results so far (a falsification search asks
its optimiser for the next point after it has told it the last result).
Both call the same task on the same specs, so the rows are the same whichever backend
runs them.

* :class:`LocalBackend` — ``concurrent.futures.ProcessPoolExecutor`` with the
  ``spawn`` start method: every worker is a fresh interpreter with its own pybullet
  (no state forked from the parent), and BLAS is single-threaded
  (``OPENBLAS_NUM_THREADS=1``: one trial per core, no oversubscription).  A worker
  that dies (killed, out of memory, a crash in C) breaks the pool; the pool is
  rebuilt and the unfinished trials are submitted again.  After
  :data:`MAX_POOL_BREAKS` breaks the rest run one at a time, each in its own
  process, so that a trial which kills its worker every time is found and
  recorded as failed instead of stalling the batch.
* :class:`RayBackend` — connects to an existing cluster (``address``) or starts a
  local one; at most ``workers`` trials are in flight (default: the cluster's
  CPUs).  An address that does not answer fails within :data:`CONNECT_TIMEOUT`
  seconds.  Workers of an existing cluster must have ``bullet-cbf`` installed.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import resource
import socket
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from bullet_cbf.batch.store import BatchError

MAX_POOL_BREAKS = 3
"""Pool rebuilds before the remaining trials run one process each."""

WORKER_EXIT = 10.0
"""Seconds a worker may take to exit when the pool closes [s]; then it is terminated."""

CONNECT_TIMEOUT = 3.0
"""Seconds to wait for a Ray address to accept a TCP connection [s]."""

WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""Environment of every worker: single-threaded BLAS (trials are the parallelism)."""

Task = Callable[[dict[str, Any]], dict[str, Any]]
"""A worker entry point: one trial spec → ``{"row": ..., "perf": ...}``."""


class Backend(Protocol):
    name: str
    workers: int

    def map_unordered(
        self, specs: Iterable[dict[str, Any]], task: Task
    ) -> Iterator[dict[str, Any]]: ...

    def close(self) -> None: ...


def make_backend(kind: str, workers: int | None = None, address: str | None = None) -> Backend:
    """A backend by name: ``"local"`` or ``"ray"`` (``address`` only for Ray)."""
    if workers is not None and workers < 1:
        raise BatchError(f"--workers: must be >= 1 (got {workers})")
    if kind == "local":
        if address:
            raise BatchError("--ray-address: only with --backend ray")
        return LocalBackend(workers)
    if kind == "ray":
        return RayBackend(workers, address)
    raise BatchError(f"--backend: unknown backend '{kind}' (local, ray)")


def failed_row(index: int, seed: int, error: str, traceback: str = "") -> dict[str, Any]:
    """The row of a trial that did not finish: it raised, or its worker died."""
    return {
        "index": int(index),
        "trial_seed": int(seed),
        "status": "failed",
        "error": error,
        "traceback": traceback,
    }


def died(spec: dict[str, Any], why: str) -> dict[str, Any]:
    """The result of a trial whose worker died: a failed row."""
    row = failed_row(spec["index"], spec["trial_seed"], why)
    return {"row": row, "perf": {"index": spec["index"], "pid": None, "wall_s": 0.0}}


def worker_perf(index: int, t0: float) -> dict[str, Any]:
    """A worker's (non-row) perf data for trial ``index`` begun at ``perf_counter()`` t0:
    wall time [s] and memory [MB]."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "index": index,
        "pid": os.getpid(),
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mb": usage.ru_maxrss / 1024.0,  # ru_maxrss is in KiB on Linux
        "rss_mb": _current_rss_mb(),
    }


def _current_rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def _worker_env() -> Iterator[None]:
    """Set :data:`WORKER_ENV` while workers are spawned (they inherit os.environ)."""
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker() -> None:
    import signal

    # Ctrl-C goes to the whole process group: let the parent stop the pool cleanly
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # pybullet prints its build time on stderr at import: once per worker would
    # clutter the progress bar
    from bullet_cbf import import_pybullet

    import_pybullet()


class LocalBackend:
    """A pool of ``workers`` spawned processes on this machine (default: all CPUs)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None

    def _get_pool(self, size: int | None = None) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                size or self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
            )
        return self._pool

    def _discard_pool(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # a broken or interrupted pool: stop its processes now, not after their trials
        for proc in list(getattr(pool, "_processes", {}).values()):
            with contextlib.suppress(Exception):
                proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    def map_unordered(
        self, specs: Iterable[dict[str, Any]], task: Task
    ) -> Iterator[dict[str, Any]]:
        source = iter(specs)
        pending: dict[int, dict[str, Any]] = {}  # pulled from ``source``, not finished

        def pull() -> Iterator[dict[str, Any]]:
            # lazily, at most ``workers`` in flight: a spec may depend on earlier results
            while len(pending) < self.workers:
                spec = next(source, None)
                if spec is None:
                    return
                pending[spec["index"]] = spec
                yield spec

        breaks = 0
        with _worker_env():
            try:
                while breaks <= MAX_POOL_BREAKS:
                    pool = self._get_pool()
                    futures: dict[Future, int] = {
                        pool.submit(task, s): i for i, s in pending.items()
                    }
                    futures |= {pool.submit(task, s): s["index"] for s in pull()}
                    if not futures:
                        break
                    try:
                        while futures:
                            done, _ = wait(futures, return_when=FIRST_COMPLETED)
                            for fut in done:
                                i = futures.pop(fut)
                                result = fut.result()  # BrokenProcessPool propagates
                                del pending[i]
                                yield result
                            futures |= {pool.submit(task, s): s["index"] for s in pull()}
                    except BrokenProcessPool:
                        breaks += 1
                        print(
                            f"warning: a worker process died; restarting the pool and "
                            f"re-running {len(pending)} unfinished trial(s)",
                            file=sys.stderr,
                        )
                        self._discard_pool()
                # isolation: one process per trial, the unfinished ones and the rest
                for spec in itertools.chain(list(pending.values()), source):
                    pool = self._get_pool(1)
                    try:
                        result = pool.submit(task, spec).result()
                    except BrokenProcessPool:
                        result = died(spec, "WorkerDied: the worker process died in this trial")
                        self._discard_pool()
                    pending.pop(spec["index"], None)
                    yield result
                if breaks > MAX_POOL_BREAKS:
                    self._discard_pool()  # the one-process pool is not the batch's size
            except BaseException:
                self._discard_pool()
                raise

    def close(self) -> None:
        """Stop the workers; one that does not exit within :data:`WORKER_EXIT` seconds (a
        controller left a thread running in it, which the worker would wait for forever)
        is terminated, its trials' rows being written already."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False)
        deadline = time.monotonic() + WORKER_EXIT
        stuck = 0
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                stuck += 1
                proc.terminate()
        if stuck:
            print(
                f"warning: {stuck} worker process(es) did not exit (a thread left running by "
                "a controller?); terminated them",
                file=sys.stderr,
            )
        pool.shutdown(wait=True)


def _check_reachable(address: str) -> None:
    """Fail fast (BatchError) when ``host:port`` does not accept a TCP connection."""
    target = address.removeprefix("ray://")
    host, sep, port = target.rpartition(":")
    if not sep or not port.isdigit():
        raise BatchError(f"--ray-address {address}: expected HOST:PORT (or 'auto')")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise BatchError(
            f"--ray-address {address}: no Ray cluster answers there "
            f"({exc.strerror or exc}); start one with 'ray start --head' or leave out "
            f"--ray-address to start a local one"
        ) from None


class RayBackend:
    """Trials as Ray tasks (one CPU each) on an existing cluster or a local one."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        if address not in (None, "", "local", "auto"):
            _check_reachable(address)  # first: seconds, not Ray's minute of retries
        try:
            import ray
        except ImportError:
            raise BatchError(
                "--backend ray: Ray is not installed (pip install 'bullet-cbf[ray]')"
            ) from None
        self._ray = ray
        env = dict(WORKER_ENV)
        if address in (None, "", "local"):
            address = None
            # a local cluster's workers import bullet_cbf from where this process does
            root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            env["PYTHONPATH"] = os.pathsep.join(
                p for p in (root, os.environ.get("PYTHONPATH")) if p
            )
        kwargs: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": "ERROR",
            "runtime_env": {"env_vars": env},
        }
        if address is None:
            kwargs["num_cpus"] = workers or os.cpu_count() or 1
        try:
            ray.init(address=address, **kwargs)
        except Exception as exc:  # ConnectionError, RuntimeError, ValueError by version
            raise BatchError(
                f"--ray-address {address}: cannot connect to Ray: {type(exc).__name__}: {exc}"
            ) from None
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = workers or max(cpus, 1)
        self._remotes: dict[Task, Any] = {}

    def map_unordered(
        self, specs: Iterable[dict[str, Any]], task: Task
    ) -> Iterator[dict[str, Any]]:
        ray = self._ray
        if task not in self._remotes:
            self._remotes[task] = ray.remote(num_cpus=1, max_retries=2)(task)
        remote = self._remotes[task]
        source = iter(specs)
        inflight: dict[Any, dict[str, Any]] = {}
        try:
            while True:
                while len(inflight) < self.workers:
                    spec = next(source, None)
                    if spec is None:
                        break
                    inflight[remote.remote(spec)] = spec
                if not inflight:
                    break
                ready, _ = ray.wait(list(inflight), num_returns=1)
                spec = inflight.pop(ready[0])
                try:
                    result = ray.get(ready[0])
                except Exception as exc:  # the worker died (trial errors are rows already)
                    result = died(spec, f"WorkerDied: {type(exc).__name__}: {exc}")
                yield result
        except BaseException:
            for ref in inflight:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise

    def close(self) -> None:
        self._ray.shutdown()
