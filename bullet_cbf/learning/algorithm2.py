"""Algorithm 2: learning a target driver's safety behaviour vector α online, one (h, ḣ)
pair per tick.

Units follow :mod:`bullet_cbf.cbf`: h scaled by R² [-], ḣ [1/s], H(h) = [h, h³, …] [-],
so α [1/s], the constraint value f = ḣ + α·H [1/s] and the ridge weight r [-].

A target j running a parametric CBF-QP keeps f = ḣ_jk + α·H(h_jk) ≥ 0 towards every
neighbour k, with equality while the constraint is *active*. Only active samples say
what α is (ḣ = −α·H, a linear regression); inactive ones only say ḣ > −α·H.

- :class:`SequentialAlphaEstimator`: Algorithm 2 for one pair (j, k), one sample per
  tick together with the causality (CMS) verdict; :class:`TargetAlphaLearner`: one per
  neighbour, pooled ᾱ_j.
- :func:`mse` scores an estimate; :func:`forward_difference_rate` gives the ḣ aligned
  with the control applied at each tick.  The batch fits over whole series (Algorithm 2
  and the baselines of Table I) are :mod:`bullet_cbf.learning.fits`.

A method that saw no usable data returns None: it never invents an α.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Hashable
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bullet_cbf.cbf import DEFAULT_Q, basis, constraint_value


@dataclass(frozen=True)
class LearningDefaults:
    """Algorithm 2's thresholds and the ridge weight (the paper gives none of them).

    Tuned on the synthetic CBF-QP driver of ``tests/learning/test_learning.py`` (α ∈ [0.5, 2] ×
    [0, 0.1] 1/s, 20 Hz, ḣ noise 0–0.4 1/s, exact and dilated masks): at or near the
    best median MSE for σ = 0.05–0.2 1/s, the noise expected from smoothed positions.
    """

    q: int = DEFAULT_Q
    """Number of basis terms, H = [h, h³, …, h^(2q−1)] [-]."""
    ridge: float = 1e-2
    """Ridge weight r [-] in Σ(ḣ + α·H)² + r|α|²; it decides where A is nearly rank one
    (a run's first samples). Bias ≈ −r·A⁻¹α: noise-free MSE ~2e-5 (6e-7 at r = 1e-3),
    but at σ = 0.1–0.2 1/s 0.6–0.7× the median and ≤ 0.5× the mean MSE of r = 1e-3
    (fewer wild early-run estimates); r = 1e-6 explodes."""
    delta_c: float = 1.0
    """Constraint-satisfaction gate [1/s]: |f̂| > δ_c resets the sums. ≥ 5σ, so one
    noisy sample does not cut a good run; catches mislabels (f ≫ 0) and outliers."""
    delta_f: float = 0.3
    """Interaction gate [1/s]: α_new is stored only if |f̂| ≤ δ_f ("f̂ ≈ 0")."""
    delta_rmse: float = 0.02
    """Temporal-consistency gate [1/s]: stored only if rmse(α_new, α_old) < δ_rmse:
    successive valid estimates agree to 1–4 % of α₁ (0.05 gave 1.4–1.6× the MSE)."""
    min_samples: int | None = None
    """Samples a run sums before it estimates [-]; None → q (A can have full rank)."""

    def __post_init__(self) -> None:
        if self.q < 1 or not self.ridge >= 0.0:
            raise ValueError(f"need q ≥ 1 and ridge ≥ 0, got q={self.q}, ridge={self.ridge}")
        for name in ("delta_c", "delta_f", "delta_rmse"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0 [1/s], got {getattr(self, name)}")
        if self.delta_f > self.delta_c:
            raise ValueError(f"delta_f ({self.delta_f}) must be ≤ delta_c ({self.delta_c})")
        if self.min_samples is not None and self.min_samples < 1:
            raise ValueError(f"min_samples must be ≥ 1, got {self.min_samples}")

    @property
    def warmup(self) -> int:
        """Effective min_samples [-]."""
        return self.q if self.min_samples is None else self.min_samples


DEFAULTS = LearningDefaults()


class UpdateStatus(enum.StrEnum):
    """What Algorithm 2 did with one sample."""

    SKIPPED_NONCAUSAL = "skipped_noncausal"  # outside a causal interval; closes the run
    SKIPPED_NONFINITE = "skipped_nonfinite"  # NaN/inf h or ḣ (dropout, last tick); closes
    WARMING_UP = "warming_up"  # summed, but the run has < min_samples samples
    RESET = "reset"  # min α_new < 0 and/or |f̂| > δ_c: sums ← this sample's terms
    REJECTED = "rejected"  # valid, but |f̂| > δ_f and/or rmse ≥ δ_rmse
    ACCEPTED = "accepted"  # appended to D_jk


@dataclass(frozen=True)
class AlphaUpdate:
    """Outcome of one :meth:`SequentialAlphaEstimator.update`."""

    status: UpdateStatus
    alpha: NDArray | None = None
    """α_new [1/s] (read-only; also given for resets and rejections)."""
    f_hat: float = math.nan
    """f̂ = ḣ + α_new·H(h) on this sample [1/s]."""
    rmse: float = math.nan
    """rmse(α_new, α_old) [1/s]; inf while there is no α_old."""
    failed: tuple[str, ...] = ()
    """Gates tripped: "monotonicity", "constraint" (reset); "interaction", "temporal"."""

    @property
    def accepted(self) -> bool:
        return self.status is UpdateStatus.ACCEPTED


@dataclass
class GateCounts:
    """Counters of one estimator; one sample may trip two gates."""

    samples: int = 0
    skipped_noncausal: int = 0
    skipped_nonfinite: int = 0
    runs: int = 0  # causal runs started with A = B = 0
    warming_up: int = 0
    resets: int = 0  # samples that reset the sums, for any reason
    reset_monotonicity: int = 0  # min α_new < 0
    reset_constraint: int = 0  # |f̂| > δ_c
    rejected_interaction: int = 0  # δ_f < |f̂| ≤ δ_c
    rejected_temporal: int = 0  # rmse ≥ δ_rmse (includes the first valid estimate)
    accepted: int = 0

    @property
    def causal(self) -> int:
        """Samples that entered the sums."""
        return self.samples - self.skipped_noncausal - self.skipped_nonfinite

    def __add__(self, other: GateCounts) -> GateCounts:
        # field by field (dataclasses.astuple deep-copies: 10× slower, and this runs every tick)
        return GateCounts(**{k: getattr(self, k) + getattr(other, k) for k in _COUNT_FIELDS})


_COUNT_FIELDS = tuple(f.name for f in fields(GateCounts))


@dataclass(frozen=True)
class AlphaConfidence:
    """How far to trust an estimate."""

    n_accepted: int
    """|D|; consecutive entries are strongly correlated (overlapping sums)."""
    std: NDArray | None
    """Per-component standard deviation of D [1/s]; None when D is empty."""
    counts: GateCounts = field(repr=False)


_SKIPPED_NONCAUSAL = AlphaUpdate(UpdateStatus.SKIPPED_NONCAUSAL)


def _mean_std(dataset: list[NDArray]) -> tuple[NDArray | None, NDArray | None]:
    if not dataset:
        return None, None
    stack = np.vstack(dataset)
    return stack.mean(axis=0), stack.std(axis=0)


def ridge_solve(a: NDArray, b: NDArray, ridge: float) -> NDArray:
    """α = −(A + rI)⁻¹B; minimum-norm least squares if singular (possible at r = 0)."""
    m = a + ridge * np.eye(a.shape[0])
    try:
        return -np.linalg.solve(m, b)
    except np.linalg.LinAlgError:
        return -np.linalg.lstsq(m, b, rcond=None)[0]


class SequentialAlphaEstimator:
    """Algorithm 2 for one pair (j, k): causality-embedded sequential estimate of α.

    Per causal sample: A += HHᵀ, B += Hḣ, α_new = −(A + rI)⁻¹B, f̂ = ḣ + α_new·H on
    this sample. Then

    - min α_new < 0 (monotonicity) or |f̂| > δ_c (constraint satisfaction; two-sided
      as in the pseudo-code, the text's f̂ + δ_c ≥ 0 is one-sided): the estimate is
      invalid, A, B ← this sample's HHᵀ, Hḣ;
    - else α_new is valid; it joins D_jk if |f̂| ≤ δ_f (interaction, "f̂ ≈ 0") and
      rmse(α_new, α_old) < δ_rmse (temporal consistency).

    The pseudo-code's braces leave open where ``α_old ← α_new`` sits. Here it follows
    every *valid* estimate, stored or not, so consistency means successive valid
    estimates agree (the run has settled); after invalid ones it would compare with
    rejected estimates, after stored ones only it would freeze the first stored value
    (and, with no initial α_old, nothing could ever be stored). The first valid
    estimate (rmse = inf) only seeds α_old, which survives resets and runs (α is
    time-invariant).

    A non-causal or non-finite sample closes the run; the next causal sample starts a
    new one from A = B = 0 (the sums are initialised per causal interval T1..T2).
    """

    def __init__(
        self,
        q: int = DEFAULTS.q,
        ridge: float = DEFAULTS.ridge,
        delta_c: float = DEFAULTS.delta_c,
        delta_f: float = DEFAULTS.delta_f,
        delta_rmse: float = DEFAULTS.delta_rmse,
        min_samples: int | None = DEFAULTS.min_samples,
    ) -> None:
        self.params = LearningDefaults(q, ridge, delta_c, delta_f, delta_rmse, min_samples)
        self.version = -1
        """Changes whenever D_jk does (an accepted estimate, a reset): a cache key."""
        self.reset()

    def reset(self) -> None:
        """Forget everything: sums, α_old, D and counters."""
        self._a_sum = np.zeros((self.params.q, self.params.q))
        self._b_sum = np.zeros(self.params.q)
        self._n_run = 0
        self._in_run = False
        self._alpha_old: NDArray | None = None
        self._dataset: list[NDArray] = []
        self.counts = GateCounts()
        self.version += 1

    def update(self, h: float, h_dot: float, causal: bool = True) -> AlphaUpdate:
        """One sample: h [-], ḣ [1/s] aligned with the control applied at this tick (see
        :func:`forward_difference_rate`), and whether CMS marks this tick causal."""
        p, c = self.params, self.counts
        c.samples += 1
        if not causal:
            self._in_run = False
            c.skipped_noncausal += 1
            return _SKIPPED_NONCAUSAL  # most ticks: one shared (frozen) outcome
        h, h_dot = float(h), float(h_dot)
        if not (math.isfinite(h) and math.isfinite(h_dot)):
            self._in_run = False
            c.skipped_nonfinite += 1
            return AlphaUpdate(UpdateStatus.SKIPPED_NONFINITE)
        if not self._in_run:
            self._a_sum, self._b_sum, self._n_run = np.zeros((p.q, p.q)), np.zeros(p.q), 0
            self._in_run = True
            c.runs += 1
        hh = basis(h, p.q)
        a_t, b_t = np.outer(hh, hh), hh * h_dot
        self._a_sum = self._a_sum + a_t
        self._b_sum = self._b_sum + b_t
        self._n_run += 1
        if self._n_run < p.warmup:
            c.warming_up += 1
            return AlphaUpdate(UpdateStatus.WARMING_UP)

        alpha = ridge_solve(self._a_sum, self._b_sum, p.ridge)
        alpha.setflags(write=False)
        f_hat = float(constraint_value(h, h_dot, alpha))
        old = self._alpha_old
        rmse = math.inf if old is None else float(np.sqrt(np.mean((alpha - old) ** 2)))
        failed = ("monotonicity",) * bool(np.min(alpha) < 0.0)
        failed += ("constraint",) * (abs(f_hat) > p.delta_c)
        if failed:
            self._a_sum, self._b_sum, self._n_run = a_t, b_t, 1
            c.resets += 1
            c.reset_monotonicity += "monotonicity" in failed
            c.reset_constraint += "constraint" in failed
            return AlphaUpdate(UpdateStatus.RESET, alpha, f_hat, rmse, failed)
        self._alpha_old = alpha
        failed = ("interaction",) * (abs(f_hat) > p.delta_f)
        failed += ("temporal",) * (not rmse < p.delta_rmse)
        if failed:
            c.rejected_interaction += "interaction" in failed
            c.rejected_temporal += "temporal" in failed
            return AlphaUpdate(UpdateStatus.REJECTED, alpha, f_hat, rmse, failed)
        self._dataset.append(alpha)
        self.version += 1
        c.accepted += 1
        return AlphaUpdate(UpdateStatus.ACCEPTED, alpha, f_hat, rmse)

    @property
    def dataset(self) -> list[NDArray]:
        """D_jk: accepted α estimates [1/s], oldest first (read-only arrays)."""
        return list(self._dataset)

    @property
    def estimate(self) -> NDArray | None:
        """ᾱ = mean of D_jk [1/s], or None when nothing was accepted."""
        return _mean_std(self._dataset)[0]

    @property
    def confidence(self) -> AlphaConfidence:
        return AlphaConfidence(len(self._dataset), _mean_std(self._dataset)[1], self.counts)


class TargetAlphaLearner:
    """One :class:`SequentialAlphaEstimator` per neighbour k of target vehicle j.

    ᾱ_j pools all pairs: the mean over the concatenation of every D_jk (each accepted
    estimate weighs the same), since one driver has one α towards everybody.
    """

    def __init__(self, target: Hashable, q: int = DEFAULTS.q, **params: float | int | None):
        self.target = target
        self.params = LearningDefaults(q=q, **params)  # type: ignore[arg-type]
        self._estimators: dict[Hashable, SequentialAlphaEstimator] = {}
        self._pooled: tuple[tuple, NDArray | None, NDArray | None] = ((), None, None)
        """(key, ᾱ_j, std) of the last :meth:`pooled`; the key is every pair's dataset
        version, so it changes whenever the pool does."""

    def estimator(self, neighbour: Hashable) -> SequentialAlphaEstimator:
        """The estimator of pair (target, neighbour), created on first use."""
        if neighbour == self.target:
            raise ValueError(f"neighbour {neighbour!r} is the target itself")
        if neighbour not in self._estimators:
            self._estimators[neighbour] = SequentialAlphaEstimator(**asdict(self.params))
        return self._estimators[neighbour]

    def update(self, neighbour: Hashable, h: float, h_dot: float, causal: bool) -> AlphaUpdate:
        """Feed pair (target, neighbour) one sample (see SequentialAlphaEstimator.update)."""
        return self.estimator(neighbour).update(h, h_dot, causal)

    @property
    def dataset(self) -> list[NDArray]:
        """Every pair's accepted estimates, pooled [1/s]."""
        return [a for est in self._estimators.values() for a in est.dataset]

    @property
    def estimate(self) -> NDArray | None:
        """Pooled ᾱ_j [1/s], or None when no pair accepted anything."""
        return _mean_std(self.dataset)[0]

    def pair_estimates(self) -> dict[Hashable, NDArray | None]:
        return {k: est.estimate for k, est in self._estimators.items()}

    def pooled(self) -> tuple[NDArray | None, NDArray | None, int]:
        """(ᾱ_j, its per-component std, |D|) of the pooled accepted estimates in one pass
        (:attr:`estimate` and :attr:`confidence` without the gate counts)."""
        key = tuple((k, est.version) for k, est in self._estimators.items())
        if key != self._pooled[0]:
            mean, std = _mean_std(self.dataset)
            for a in (mean, std):
                if a is not None:
                    a.flags.writeable = False  # shared by every tick until the pool changes
            self._pooled = (key, mean, std)
        _, mean, std = self._pooled
        return mean, std, sum(len(est._dataset) for est in self._estimators.values())

    @property
    def confidence(self) -> AlphaConfidence:
        counts = sum((est.counts for est in self._estimators.values()), GateCounts())
        data = self.dataset
        return AlphaConfidence(len(data), _mean_std(data)[1], counts)


def mse(alpha_hat: ArrayLike | None, alpha_true: ArrayLike) -> float:
    """Mean over components of (α̂ − α)² [1/s²]; NaN when there is no estimate.

    A shorter α has zero higher-order terms (α = [γ] is [γ, 0]): both are compared as
    vectors of the longer length.
    """
    if alpha_hat is None:
        return math.nan
    est, tru = np.asarray(alpha_hat, dtype=float), np.asarray(alpha_true, dtype=float)
    n = max(est.size, tru.size)
    err = np.pad(est, (0, n - est.size)) - np.pad(tru, (0, n - tru.size))
    return float(np.mean(err**2))


def forward_difference_rate(h_series: ArrayLike, dt: float) -> NDArray:
    """ḣ(t) = (h(t+1) − h(t))/dt [1/s] along axis 0, aligned with the control at tick t.

    A CBF-QP driver picks its control at t from the state at t, and that control
    shapes h over [t, t+1]: the rate that obeys ḣ = −α·H(h(t)) is the forward
    difference. A causal filter's velocity at t (or a backward difference) describes
    [t−1, t], i.e. the previous control; with that one-tick misalignment even
    correctly labelled active samples gave MSE 5.6 in the kinematic prototype that
    preceded this simulator, 0.08 aligned. So the learner runs one tick behind. The
    last entry is NaN (its future is unknown); every learner here skips non-finite
    samples.
    """
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0 [s], got {dt}")
    h = np.asarray(h_series, dtype=float)
    out = np.full(h.shape, np.nan)
    out[:-1] = np.diff(h, axis=0) / dt
    return out
