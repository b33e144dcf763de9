"""How a batch runs: :class:`BatchOptions`, the options every batch-running command takes
(``bullet-cbf batch`` and ``reproduce``), built once by the CLI and handed to
:func:`bullet_cbf.batch.run_batch` (as its keywords), to the efficiency grid and to the
α table; each option is checked here, once, and a bad one is a :class:`BatchError`
naming it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from bullet_cbf.batch.store import BatchError

MAX_WORKERS = 1024
"""The most parallel trials (processes or Ray tasks in flight)."""
MAX_TRIALS = 100_000
"""The most trials one batch may have (each is a row and, while it runs, a spec in
memory: checked before anything is allocated)."""


@dataclass(frozen=True)
class BatchOptions:
    """The trials, their seeds and where they run.

    ``trials``: how many (None: the experiment's own default, :meth:`with_trials`);
    ``seed``: the batch seed (trial ``i`` runs with ``trial_seed(seed, i)``);
    ``workers``: parallel trials (None: all CPUs, or the Ray cluster's);
    ``backend``: ``"local"`` or ``"ray"`` (``ray_address``: a running cluster);
    ``duration``: simulated time per trial [s] (None: the scenario's);
    ``retry_failed``: run the failed trials of the folder again; ``progress``: a bar.
    """

    trials: int | None = None
    seed: int = 0
    workers: int | None = None
    backend: str = "local"
    ray_address: str | None = None
    duration: float | None = None
    retry_failed: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        from bullet_cbf import scenario

        t = self.trials
        if t is not None and (not isinstance(t, int) or isinstance(t, bool) or t < 1):
            raise BatchError(f"--trials: must be a whole number >= 1 (got {t})")
        if t is not None and t > MAX_TRIALS:
            raise BatchError(f"--trials: at most {MAX_TRIALS} trials per batch (got {t})")
        if self.workers is not None and not 1 <= self.workers <= MAX_WORKERS:
            raise BatchError(f"--workers: must be >= 1 and <= {MAX_WORKERS} (got {self.workers})")
        if self.seed < 0:
            raise BatchError(f"--seed: must be >= 0 (got {self.seed})")
        try:
            scenario.check_seconds(self.duration)
        except scenario.ScenarioError as exc:
            raise BatchError(str(exc)) from None

    def with_trials(self, default: int) -> BatchOptions:
        """These options with ``trials`` set to ``default`` when it is None."""
        return self if self.trials is not None else dataclasses.replace(self, trials=default)

    def run_kwargs(self) -> dict[str, Any]:
        """The keywords of :func:`~bullet_cbf.batch.run_batch` (all but ``trials``, which
        is its positional argument)."""
        kwargs = dataclasses.asdict(self)
        del kwargs["trials"]
        return kwargs
