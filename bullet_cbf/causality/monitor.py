"""The ego's online causality: :class:`CausalityMonitor` scores a target car against its
neighbours every tick (sliding windows, one factorisation per tick) and keeps the
intervals each pair was causal; :func:`roc_auc` scores indices against a ground-truth
label."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from bullet_cbf.causality.cms import cms_rows, make_options


class CausalityMonitor:
    """Online CMS indices of one target car against its neighbours (Algorithm 2, lines 1-6).

    Each tick appends u_j [m/s] and h_jk [-] to sliding windows of ``window``
    ticks and scores every neighbour with :func:`cms_index_batch` (one shared
    factorisation per tick).  Windows that are not yet full, or that contain a
    missing (absent, None or non-finite) h_jk, score 0.0 for that pair; a missing
    u_j scores 0.0 for every pair while it is in the window.  Indices are never NaN.
    """

    def __init__(
        self,
        target: str,
        neighbours: list[str],
        window: int = 30,
        threshold: float = 0.5,
        **options: Any,
    ) -> None:
        self.target = target
        self.neighbours = list(neighbours)
        if len(set(self.neighbours)) != len(self.neighbours) or target in self.neighbours:
            raise ValueError(f"neighbours must be distinct and exclude {target!r}")
        self.options = make_options(**options)
        if window < self.options.min_window:
            raise ValueError(
                f"window={window} ticks is too short: E={self.options.embedding}, "
                f"τ={self.options.delay} need at least {self.options.min_window}"
            )
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {threshold}")
        self.window = int(window)
        self.threshold = float(threshold)
        """ε_R: a pair is causal (active) while its index exceeds this [-]."""
        self._u = np.full(self.window, np.nan)
        self._h = np.full((len(self.neighbours), self.window), np.nan)
        self._names = frozenset(self.neighbours)
        self._ticks = 0
        self._last_t = -np.inf
        self._index = dict.fromkeys(self.neighbours, 0.0)
        self._open: dict[str, list[float] | None] = dict.fromkeys(self.neighbours)
        self._closed: dict[str, list[tuple[float, float]]] = {k: [] for k in self.neighbours}

    def update(
        self, t: float, u_target: float | None, h_by_neighbour: Mapping[str, float | None]
    ) -> dict[str, float]:
        """Add tick t [s] (speed u_target [m/s], h per neighbour) and return the indices."""
        if not t > self._last_t:
            raise ValueError(f"time must increase: got t={t} after t={self._last_t}")
        unknown = h_by_neighbour.keys() - self._names
        if unknown:
            raise ValueError(f"unknown neighbour(s) {sorted(unknown)} for target {self.target!r}")
        self._last_t = float(t)
        self._u[:-1] = self._u[1:]
        self._u[-1] = _sample(u_target)
        self._h[:, :-1] = self._h[:, 1:]
        self._h[:, -1] = [_sample(h_by_neighbour.get(k)) for k in self.neighbours]
        self._ticks += 1

        scores = np.zeros(len(self.neighbours))
        if self._ticks >= self.window and np.all(np.isfinite(self._u)):
            ok = np.all(np.isfinite(self._h), axis=1)
            if ok.any():
                scores[ok] = cms_rows(self._h[ok], self._u, self.options)
        self._index = dict(zip(self.neighbours, scores.tolist(), strict=True))
        for k, r in self._index.items():
            self._track(k, r > self.threshold, float(t))
        return dict(self._index)

    def _track(self, k: str, on: bool, t: float) -> None:
        span = self._open[k]
        if on:
            self._open[k] = [t, t] if span is None else [span[0], t]
        elif span is not None:
            self._closed[k].append((span[0], span[1]))
            self._open[k] = None

    def index(self, neighbour: str) -> float:
        """Latest CMS index of ``neighbour`` driving the target [-]."""
        return self._index[neighbour]

    def active(self, neighbour: str) -> bool:
        """True while the latest index of ``neighbour`` exceeds the threshold."""
        return self._index[neighbour] > self.threshold

    def intervals(self) -> dict[str, list[tuple[float, float]]]:
        """Per neighbour, [(t_first, t_last)] [s] of consecutive ticks with index > threshold.

        t is the end time of the scored window; a still-open interval ends at the
        latest active tick.
        """
        out = {}
        for k in self.neighbours:
            span = self._open[k]
            out[k] = list(self._closed[k]) + ([(span[0], span[1])] if span is not None else [])
        return out


def _sample(value: float | None) -> float:
    """One observation as float; None (missing, e.g. out of sensor range) becomes NaN."""
    return np.nan if value is None else float(value)


def roc_auc(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the ROC curve, Mann–Whitney form: P(score_pos > score_neg), ties ½.

    labels are truthy for positives (e.g. ground-truth active constraint).
    Raises ValueError when only one class is present (AUC undefined).
    """
    s = np.asarray(scores, dtype=float).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"scores ({s.size}) and labels ({y.size}) differ in length")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores contain NaN or inf")
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    if n_pos == 0 or n_neg == 0:
        raise ValueError("ROC AUC needs both positive and negative labels")
    from scipy.stats import rankdata  # here: scipy.stats costs ≈ 0.8 s to import

    ranks = rankdata(s)  # average ranks give ties half a win
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))
