"""The ego's online learning loop: CMS causality per pair, then Algorithm 2 on causal moments.

Every control tick, from the observer's (the ego's) *estimates* only:

* u_j = |v̂_j|, the target's estimated speed, and h_jk for every neighbour k of the
  target (the ego's own state is exact to itself) go into a
  :class:`~bullet_cbf.causality.CausalityMonitor` (Algorithm 1 over a sliding window);
* one tick behind, the sample (h_jk(t−1), ḣ_jk(t−1)) with the forward difference
  ḣ(t−1) = (h(t) − h(t−1))/dt — aligned with the control the target applied after
  t−1 (DESIGN.md: a causal rate describes the interval *before* t, which biased α
  badly) — goes into Algorithm 2 (:class:`~bullet_cbf.learning.TargetAlphaLearner`)
  marked causal when the CMS index at t−1 exceeded the threshold ε_R;
* ᾱ_j and the indices are published into the ego's observation.

Ground truth (the target's QP knows which constraints bind) is recorded next to the
indices, for scoring only; it never reaches the learner.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bullet_cbf.causality import CausalityMonitor
from bullet_cbf.cbf import barrier
from bullet_cbf.learning import TargetAlphaLearner
from bullet_cbf.observation import Estimate, LearnedAlpha


class LearningSpec(BaseModel):
    """The scenario's ``[learning]`` section (all optional)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    target: str | None = None
    """Vehicle whose α the ego learns (None: no online learning)."""
    observer: str | None = None
    """Vehicle that learns (default: the first vehicle, the ego)."""
    window: Annotated[int, Field(ge=6, le=1000)] = 30
    """CMS sliding window T [ticks] (1.5 s at 20 Hz)."""
    threshold: Annotated[float, Field(ge=0, le=1)] = 0.5
    """ε_R: a pair is causal while its CMS index exceeds this [-]."""
    embedding: Annotated[int, Field(ge=2, le=10)] = 3
    """Delay-embedding length E [ticks]."""
    ridge: Annotated[float, Field(ge=0)] = 1e-2
    """Algorithm 2 ridge r [-]."""
    delta_c: Annotated[float, Field(gt=0)] = 1.0
    """Constraint-satisfaction gate δ_c [1/s]."""
    delta_f: Annotated[float, Field(gt=0)] = 0.3
    """Interaction gate: |f̂| ≤ δ_f counts as f̂ ≈ 0 [1/s]."""
    delta_rmse: Annotated[float, Field(gt=0)] = 0.02
    """Temporal-consistency gate δ_rmse [1/s]."""


class OnlineLearning:
    """CMS monitor and α learner of one observer about one target."""

    def __init__(
        self,
        spec: LearningSpec,
        observer: str,
        target: str,
        vehicles: list[str],
        dt: float,
        radius: float,
        prior: np.ndarray,
    ) -> None:
        self.spec = spec
        self.observer = observer
        self.target = target
        self.neighbours = [v for v in vehicles if v != target]
        self.dt = dt
        self.radius = radius
        """The target's safety radius R_safe [m] (known, as the paper assumes)."""
        self.prior = np.asarray(prior, dtype=float)
        self.monitor = CausalityMonitor(
            target, self.neighbours, spec.window, spec.threshold, embedding=spec.embedding
        )
        self.learner = TargetAlphaLearner(
            target,
            q=len(self.prior),
            ridge=spec.ridge,
            delta_c=spec.delta_c,
            delta_f=spec.delta_f,
            delta_rmse=spec.delta_rmse,
        )
        self._prev: dict[str, tuple[float, float]] = {}  # k -> (h, index) at t − dt
        self.records: list[dict[str, Any]] = []
        """One row per tick and neighbour: t, target, neighbour, h, index, causal, truth."""

    def update(
        self,
        t: float,
        own_position: np.ndarray,
        estimates: dict[str, Estimate],
        truth_active: set[str],
    ) -> tuple[dict[str, LearnedAlpha], dict[tuple[str, str], float]]:
        """Fold in one tick; return what is published (learned α, CMS indices)."""
        est_j = estimates.get(self.target)
        h_now: dict[str, float | None] = {}
        u = None
        if est_j is not None:
            u = est_j.speed
            for k in self.neighbours:
                if k == self.observer:
                    p_k = own_position
                elif k in estimates:
                    p_k = estimates[k].position
                else:
                    h_now[k] = None
                    continue
                h_now[k] = float(barrier(est_j.position, p_k, self.radius))
        else:
            h_now = dict.fromkeys(self.neighbours)
        index = self.monitor.update(t, u, h_now)
        thr = self.spec.threshold
        for k in self.neighbours:
            h = h_now.get(k)
            prev = self._prev.get(k)
            if prev is not None and h is not None:
                h_prev, idx_prev = prev
                self.learner.update(k, h_prev, (h - h_prev) / self.dt, idx_prev > thr)
            self._prev[k] = (h, index[k]) if h is not None else None
            self.records.append(
                {
                    "t": t,
                    "target": self.target,
                    "neighbour": k,
                    "h": h,
                    "index": index[k],
                    "causal": int(index[k] > thr),
                    "truth_active": int(k in truth_active),
                }
            )
        return self.published(), {(self.target, k): index[k] for k in self.neighbours}

    def published(self) -> dict[str, LearnedAlpha]:
        est = self.learner.estimate
        conf = self.learner.confidence
        if est is None:
            return {self.target: LearnedAlpha(alpha=self.prior, samples=0)}
        return {
            self.target: LearnedAlpha(alpha=np.asarray(est), samples=conf.n_accepted, std=conf.std)
        }

    def summary(self) -> dict[str, Any]:
        est = self.learner.estimate
        conf = self.learner.confidence
        return {
            "target": self.target,
            "observer": self.observer,
            "alpha_estimate": None if est is None else [float(x) for x in est],
            "accepted_estimates": conf.n_accepted,
            "causal_ticks": int(sum(r["causal"] for r in self.records)),
            "truth_active_ticks": int(sum(r["truth_active"] for r in self.records)),
            "intervals": {
                k: [[round(a, 3), round(b, 3)] for a, b in v]
                for k, v in self.monitor.intervals().items()
                if v
            },
        }


def alpha_mse(estimate: list[float] | None, truth: np.ndarray) -> float:
    """Mean squared error of an α estimate [1/s²] (NaN when there is none)."""
    if estimate is None:
        return math.nan
    return float(np.mean((np.asarray(estimate) - truth) ** 2))
