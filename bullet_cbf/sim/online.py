"""The ego's online learning loop: CMS causality per pair, then Algorithm 2 on causal moments.

Every control tick, from the observer's (the ego's) *estimates* only:

* u_j = |v̂_j|, the target's estimated speed, and h_jk for every neighbour k of the
  target (the ego's own state is exact to itself) go into a
  :class:`~bullet_cbf.causality.CausalityMonitor` (Algorithm 1 over a sliding window);
* the causal label of tick s is the CMS index of the window that ends ``lag`` ticks
  *later*, at s + lag (see "Alignment" below), times the proximity gate of tick s;
* one tick behind the labelled tick, the sample (h_jk(s−1), ḣ_jk(s−1)) with the forward
  difference ḣ(s−1) = (h(s) − h(s−1))/dt — aligned with the control the target
  applied after s−1 (a causal rate describes the interval *before* t, which biased α
  badly: :func:`bullet_cbf.learning.forward_difference_rate`) — goes into Algorithm 2
  (:class:`~bullet_cbf.learning.TargetAlphaLearner`) marked causal when the label of
  s−1 exceeded the threshold ε_R; the learner thus runs ``lag`` + 1 ticks behind the
  present (the paper separates learning from control);
* ᾱ_j and the *current* indices (window ending now, gated by the current h) are
  published into the ego's observation.

Alignment (``lag``).  The ground truth at tick s says which CBF row bound the control
the target applied at s; its effect on u_j (a speed dip and its recovery) shows up
over the following second (low-level lag, then the recovery), so a window that ends
at s has barely seen it.  Scored against the truth of s on the shipped roundabout
with the paper's form (20 seeds), the index of the window ending at s + lag gave ROC
AUC 0.72 (lag 0), 0.86 (15), 0.89 (20), 0.91 (25); with acceleration-level drivers,
which react sooner, the best lag is 15 (development seeds 1000-1005, with the gate
below: 0.948 at 10, 0.962 at 15, 0.959 at 20, 0.948 at 25).  At an infeasible tick
the truth is the set of rows the target could not meet (they drive its braking).

Proximity gate (``gate_closing_speed``, ``gate_alpha_min``).  A row of the target's
CBF-QP binds only if ḣ_jk = −α·H(h_jk) at its chosen speed, and |ḣ_jk| ≤ 2 d v_rel / R²
(d = R√(1+h) the distance, v_rel the relative speed).  So a binding row needs
α·H(h) ≤ 2 v_rel √(1+h)/R: for any α ≥ α_min (elementwise) and v_rel ≤ v_c this
holds only for h ≤ h_max, the root of α_min·H(h) = 2 v_c √(1+h)/R.  Beyond h_max the
label is 0 whatever the index says.  This removes the known weakness of CMS on short
windows (:mod:`bullet_cbf.causality`: while u_j dips, *every* neighbour whose h_jk
is smooth in time cross-maps well); on the roundabout it raised the AUC from 0.91 to
0.98 (paper form, lag 25).  With v_c = 20 m/s, α_min = [0.1, 0.005] 1/s and R = 6 m, h_max ≈ 17.5
(d ≈ 26 m).  ``gate_closing_speed = None`` (the default) disables the gate.

Ground truth (the target's QP knows which constraints bind) is recorded next to the
indices, for scoring only; it never reaches the learner.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from bullet_cbf.causality import CausalityMonitor
from bullet_cbf.cbf import barrier_h, kappa
from bullet_cbf.learning.algorithm2 import TargetAlphaLearner
from bullet_cbf.observation import Estimate, LearnedAlpha
from bullet_cbf.scenario.spec import LearningSpec


def gate_h_max(closing_speed: float | None, alpha_min: Any, radius: float) -> float:
    """h_max [-] of the proximity gate: the root of α_min·H(h) = 2 v_c √(1+h)/R.

    Above it no CBF row with α ≥ α_min can bind at a relative speed ≤ v_c [m/s]
    (R [m] the safety radius).  inf when the gate is off or α_min is all zero.
    """
    alpha = np.asarray(alpha_min, dtype=float)
    if closing_speed is None or not np.any(alpha > 0):
        return math.inf

    def excess(h: float) -> float:
        return float(kappa(h, alpha)) - 2.0 * closing_speed * math.sqrt(1.0 + h) / radius

    lo, hi = 0.0, 1.0
    while excess(hi) < 0.0:  # excess(0) < 0; α·H grows at least linearly, √(1+h) slower
        lo, hi = hi, 2.0 * hi
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) < 0.0 else (lo, mid)
    return 0.5 * (lo + hi)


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
        self.lag = int(spec.lag)
        self.h_max = gate_h_max(spec.gate_closing_speed, spec.gate_alpha_min, radius)
        """Proximity gate [-]: a pair with h_jk above this is never labelled causal."""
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
        # Ticks waiting for the index of the window ending ``lag`` ticks later:
        # (t, h by neighbour, raw index at t, truth set).
        self._pending: deque[tuple[float, dict[str, float | None], dict[str, float], set]] = deque()
        self._last_index: dict[str, float] = dict.fromkeys(self.neighbours, 0.0)
        self._prev: tuple[dict[str, float | None], dict[str, bool]] | None = None
        """(h, causal) by neighbour of the last labelled tick (for the learner's ḣ)."""
        self._records: list[dict[str, Any]] = []
        self.alpha_log: list[dict[str, Any]] = []
        """Per tick: the ᾱ of the target published to the ego's controller (``learning.csv``)."""

    @property
    def records(self) -> list[dict[str, Any]]:
        """One row per tick and neighbour: t, target, neighbour, h, index, causal, truth.

        ``index`` is the aligned, gated label score of tick t (see the module doc) and
        ``raw_index`` the index of the window ending at t.  The last ``lag`` ticks of a
        run have no window ending ``lag`` ticks later: they carry the latest index.
        """
        tail = [
            row
            for t, h, raw, truth in self._pending
            for row in self._rows(t, h, raw, truth, self._last_index)
        ]
        return self._records + tail

    def _score(self, h: float | None, index: float) -> float:
        return index if h is not None and h <= self.h_max else 0.0

    def _rows(self, t, h, raw, truth, index) -> list[dict[str, Any]]:
        thr = self.spec.threshold
        rows = []
        for k in self.neighbours:
            score = self._score(h.get(k), index[k])
            rows.append(
                {
                    "t": t,
                    "target": self.target,
                    "neighbour": k,
                    "h": h.get(k),
                    "index": score,
                    "raw_index": raw[k],
                    "causal": int(score > thr),
                    "truth_active": int(k in truth),
                }
            )
        return rows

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
            seen = [k for k in self.neighbours if k == self.observer or k in estimates]
            if seen:  # one barrier call for all (row by row the same sums)
                p_k = [own_position if k == self.observer else estimates[k].position for k in seen]
                h = barrier_h(est_j.position, p_k, self.radius).tolist()
                h_seen = dict(zip(seen, h, strict=True))
            else:
                h_seen = {}
            h_now = {k: h_seen.get(k) for k in self.neighbours}
        else:
            h_now = dict.fromkeys(self.neighbours)
        index = self.monitor.update(t, u, h_now)
        self._last_index = index
        self._pending.append((t, h_now, index, set(truth_active)))
        if len(self._pending) > self.lag:
            self._label(*self._pending.popleft(), index)
        published = {(self.target, k): self._score(h_now.get(k), index[k]) for k in self.neighbours}
        learned = self.published()
        alpha = learned[self.target]
        self.alpha_log.append(
            {
                "t": t,
                "target": self.target,
                **{f"alpha_{i + 1}": float(a) for i, a in enumerate(alpha.alpha)},
                "samples": alpha.samples,
                "source": "learned" if alpha.samples > 0 else "prior",
            }
        )
        return learned, published

    def _label(self, t, h, raw, truth, index) -> None:
        """Label tick t with ``index`` (the window ending ``lag`` ticks later); learn."""
        rows = self._rows(t, h, raw, truth, index)
        self._records.extend(rows)
        causal = {r["neighbour"]: bool(r["causal"]) for r in rows}
        if self._prev is not None:
            h_prev, causal_prev = self._prev
            for k in self.neighbours:
                a, b = h_prev.get(k), h.get(k)
                if a is not None and b is not None:
                    self.learner.update(k, a, (b - a) / self.dt, causal_prev[k])
        self._prev = (h, causal)

    def published(self) -> dict[str, LearnedAlpha]:
        est, std, n = self.learner.pooled()
        if est is None:
            return {self.target: LearnedAlpha(alpha=self.prior, samples=0)}
        return {self.target: LearnedAlpha(alpha=np.asarray(est), samples=n, std=std)}

    def intervals(self) -> dict[str, list[tuple[float, float]]]:
        """Per neighbour, [(t_first, t_last)] [s] of consecutive ticks labelled causal."""
        out: dict[str, list[list[float]]] = {k: [] for k in self.neighbours}
        last: dict[str, float] = {}
        for r in self.records:
            if not r["causal"]:
                continue
            k, t = r["neighbour"], r["t"]
            spans = out[k]
            if spans and t - last[k] <= 1.5 * self.dt:
                spans[-1][1] = t
            else:
                spans.append([t, t])
            last[k] = t
        return {k: [(a, b) for a, b in v] for k, v in out.items()}

    def summary(self) -> dict[str, Any]:
        est = self.learner.estimate
        conf = self.learner.confidence
        records = self.records
        return {
            "target": self.target,
            "observer": self.observer,
            "alpha_estimate": None if est is None else [float(x) for x in est],
            "accepted_estimates": conf.n_accepted,
            "causal_ticks": int(sum(r["causal"] for r in records)),
            "truth_active_ticks": int(sum(r["truth_active"] for r in records)),
            "threshold": self.spec.threshold,
            "lag": self.lag,
            "gate_h_max": None if math.isinf(self.h_max) else round(self.h_max, 4),
            "intervals": {
                k: [[round(a, 3), round(b, 3)] for a, b in v]
                for k, v in self.intervals().items()
                if v
            },
        }
