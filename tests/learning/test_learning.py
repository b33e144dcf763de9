"""Algorithm 2 and the baselines on data from a 1-D CBF-QP driver.

The driver: at each tick, given h, it applies ḣ = max(ḣ_nominal, −α·H(h)) (the
constraint is active when the nominal rate would violate it) and h integrates that
rate over dt, so (h_t, ḣ_t) is exactly aligned with the control of tick t.
"""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
from scipy.optimize import linprog

from bullet_cbf.cbf import basis, constraint_value, kappa
from bullet_cbf.learning import (
    DEFAULTS,
    METHODS,
    LearningDefaults,
    SequentialAlphaEstimator,
    TargetAlphaLearner,
    UpdateStatus,
    fit_algorithm2,
    fit_nbf,
    fit_parametric_cbf,
    forward_difference_rate,
    mse,
    run_algorithm2,
)

DT = 0.05  # [s], 20 Hz control
ALPHA = np.array([1.5, 0.05])  # [1/s]


def cbf_qp_driver(alpha, h0, nominal, n=100, dt=DT):
    """h [-], ḣ [1/s] applied at each tick, and whether the constraint was active."""
    h, h_dot, active = np.empty(n), np.empty(n), np.empty(n, bool)
    x = h0
    for t in range(n):
        bound = -float(kappa(x, alpha))
        nom = float(nominal(t * dt))
        h[t], h_dot[t], active[t] = x, max(nom, bound), nom < bound
        x += h_dot[t] * dt
    return h, h_dot, active


def mixture(alpha, rng, episodes=4, n=120):
    """Episodes that approach (inactive), get constrained, then separate (inactive)."""
    parts = []
    for _ in range(episodes):
        h0, rate, slope = rng.uniform(2.0, 4.0), rng.uniform(-4.0, -1.5), rng.uniform(0.5, 1.5)
        parts.append(cbf_qp_driver(alpha, h0, lambda t, r=rate, s=slope: r + s * t, n))
    return tuple(np.concatenate(p) for p in zip(*parts, strict=True))


def active_series(alpha=ALPHA, n=100):
    h, h_dot, active = cbf_qp_driver(alpha, 3.0, lambda t: -10.0, n)
    assert active.all()
    return h, h_dot


# ------------------------------------------------------------- Algorithm 2


def test_noise_free_active_constraint_recovers_alpha():
    h, h_dot = active_series()
    est = run_algorithm2(h, h_dot, ridge=0.0)
    assert np.abs(est.estimate - ALPHA).max() < 1e-6
    assert est.counts.resets == 0 and est.counts.runs == 1
    # the first valid estimate only seeds α_old; every later one is stored
    assert est.counts.accepted == len(h) - DEFAULTS.q
    assert np.abs(est.confidence.std).max() < 1e-6
    # the default ridge costs a bias of about r·A⁻¹α, and nothing else
    biased = fit_algorithm2(h, h_dot)
    assert 1e-6 < np.abs(biased - ALPHA).max() < 5e-3


def test_forward_difference_is_aligned_with_the_control():
    h, h_dot = active_series()
    rate = forward_difference_rate(h, DT)
    assert np.isnan(rate[-1])
    np.testing.assert_allclose(rate[:-1], h_dot[:-1], atol=1e-9)
    aligned = fit_algorithm2(h, rate, ridge=0.0)  # the NaN tick is skipped
    assert np.abs(aligned - ALPHA).max() < 1e-6
    # the rate a causal filter reports at t belongs to the control of t−1
    backward = np.concatenate([[np.nan], rate[:-1]])
    lagged = fit_algorithm2(h, backward, ridge=0.0)
    assert mse(lagged, ALPHA) > 1e-3 > 1e9 * mse(aligned, ALPHA)
    with pytest.raises(ValueError, match="dt"):
        forward_difference_rate(h, 0.0)


def test_never_active_gives_no_estimate_and_says_so():
    h, h_dot, active = cbf_qp_driver(ALPHA, 3.0, lambda t: 1.0, 80)  # separating
    assert not active.any()
    est = run_algorithm2(h, h_dot, active)
    assert est.estimate is None and est.dataset == []
    conf = est.confidence
    assert conf.n_accepted == 0 and conf.std is None
    assert conf.counts.skipped_noncausal == len(h) and conf.counts.runs == 0
    assert np.isnan(mse(est.estimate, ALPHA))
    assert METHODS["Ours w/CMS"](h, h_dot, active) is None
    assert METHODS["NBF w/CMS"](h, h_dot, active) is None
    # a causality false positive on the same data: the gates keep D empty
    est = run_algorithm2(h, h_dot, np.ones(len(h), bool))
    assert est.estimate is None
    assert est.counts.resets == est.counts.reset_monotonicity == len(h) - 1


def test_monotonicity_gate_resets_on_negative_alpha():
    est = SequentialAlphaEstimator()
    assert est.update(1.0, 0.5, True).status is UpdateStatus.WARMING_UP
    out = est.update(1.1, 0.6, True)  # ḣ > 0 on the "boundary" needs α < 0
    assert out.status is UpdateStatus.RESET and "monotonicity" in out.failed
    assert out.alpha.min() < 0
    assert est.counts.reset_monotonicity == est.counts.resets == 1


def fed_all_but_the_last(n: int = 60):
    """(estimator, h, ḣ): an estimator fed every active sample but the last."""
    h, h_dot = active_series(n=n)
    est = SequentialAlphaEstimator(ridge=0.0)
    for hi, hdi in zip(h[:-1], h_dot[:-1], strict=True):
        est.update(hi, hdi, True)
    return est, h, h_dot


def test_constraint_gate_resets_on_large_residual():
    est, h, h_dot = fed_all_but_the_last()
    n_before = len(est.dataset)
    out = est.update(h[-1], h_dot[-1] + 3.0 * DEFAULTS.delta_c, True)
    assert out.status is UpdateStatus.RESET and out.failed == ("constraint",)
    assert abs(out.f_hat) > DEFAULTS.delta_c
    assert est.counts.reset_constraint == 1 and len(est.dataset) == n_before
    assert np.abs(est.estimate - ALPHA).max() < 1e-6


def test_interaction_gate_keeps_near_boundary_estimates_only():
    est, h, h_dot = fed_all_but_the_last()
    n_before = len(est.dataset)
    offset = 0.5 * (DEFAULTS.delta_f + DEFAULTS.delta_c)  # valid, but not f̂ ≈ 0
    out = est.update(h[-1], h_dot[-1] + offset, True)
    assert out.status is UpdateStatus.REJECTED and "interaction" in out.failed
    assert DEFAULTS.delta_f < abs(out.f_hat) <= DEFAULTS.delta_c
    assert est.counts.rejected_interaction == 1 and len(est.dataset) == n_before


def test_temporal_gate_and_fresh_sums_per_causal_interval():
    """A run that ends closes its sums; a new run's estimate must agree with α_old."""
    other = ALPHA + np.array([0.3, 0.0])
    h1, hd1 = active_series(ALPHA, 30)
    h2, hd2 = active_series(other, 30)
    est = SequentialAlphaEstimator(ridge=0.0)
    for hi, hdi in zip(h1, hd1, strict=True):
        est.update(hi, hdi, True)
    est.update(np.nan, np.nan, False)  # the causal interval ends
    est.update(h2[0], hd2[0], True)
    out = est.update(h2[1], hd2[1], True)
    # fresh sums: exactly the new α (carried-over sums would mix both), f̂ = 0 ...
    np.testing.assert_allclose(out.alpha, other, atol=1e-6)
    assert abs(out.f_hat) < 1e-9
    # ... but it jumped from the previous valid estimate: not stored
    assert out.status is UpdateStatus.REJECTED and out.failed == ("temporal",)
    assert out.rmse > DEFAULTS.delta_rmse
    # α_old followed that valid estimate, so the run's next estimate is stored
    assert est.update(h2[2], hd2[2], True).accepted
    assert est.counts.runs == 2 and est.counts.skipped_noncausal == 1


# ------------------------------------------------------------- the paper's claim


def test_causal_selection_beats_regression_over_all_data():
    """Table I's ordering on synthetic data: noise N(0, 0.05²) 1/s on ḣ, ≥ 10 seeds."""
    errors = {name: [] for name in METHODS}
    kappa_bias = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        alpha = np.array([rng.uniform(0.5, 2.0), rng.uniform(0.0, 0.1)])
        h, h_dot, active = mixture(alpha, rng)
        assert 0.05 < active.mean() < 0.8
        noisy = h_dot + rng.normal(0.0, 0.05, h_dot.shape)
        for name, method in METHODS.items():
            errors[name].append(mse(method(h, noisy, active), alpha))
        ridge = METHODS["Parametric-CBF"](h, noisy, active)
        kappa_bias.append(np.mean(kappa(h[active], ridge) - kappa(h[active], alpha)))
    median = {name: float(np.median(e)) for name, e in errors.items()}
    assert median["Ours w/CMS"] < 0.01
    assert median["Ours w/CMS"] < median["Parametric-CBF"] / 10
    assert median["Ours w/CMS"] < median["NBF w/o CMS"] / 10
    # the inactive samples (ḣ > −α·H) pull the ridge fit's κ below the truth
    assert median["Parametric-CBF"] > 0.1
    assert max(kappa_bias) < 0


def test_parametric_cbf_is_exact_only_on_active_samples():
    rng = np.random.default_rng(3)
    h, h_dot, active = mixture(ALPHA, rng)
    np.testing.assert_allclose(fit_parametric_cbf(h, h_dot, 0.0, mask=active), ALPHA, atol=1e-9)
    biased = fit_parametric_cbf(h, h_dot, 0.0)
    assert mse(biased, ALPHA) > 0.1
    clipped = fit_parametric_cbf(h, h_dot, 0.0, nonnegative=True)
    assert clipped.min() >= 0.0
    assert fit_algorithm2(h, h_dot, active) is not None
    assert mse(fit_algorithm2(h, h_dot, active), ALPHA) < 1e-3


# ------------------------------------------------------------- NBF


def _nbf_linprog(h, h_dot):
    """The same LP, x = [α, s]: min Σα + Σs, −Hα − s ≤ ḣ, x ≥ 0 (HiGHS via scipy)."""
    n, q = len(h), DEFAULTS.q
    a_ub = -np.hstack([basis(h, q), np.eye(n)])
    res = linprog(np.ones(n + q), A_ub=a_ub, b_ub=h_dot, bounds=(0, None), method="highs")
    assert res.status == 0
    return res.x[:q], res.fun


def _nbf_objective(alpha, h, h_dot):
    return alpha.sum() + np.maximum(0.0, -constraint_value(h, h_dot, alpha)).sum()


def test_nbf_solves_its_lp():
    rng = np.random.default_rng(7)
    h = rng.uniform(0.1, 2.0, 25)
    h_dot = -kappa(h, ALPHA) + rng.normal(0.0, 0.3, h.shape)
    alpha = fit_nbf(h, h_dot)
    ref_alpha, ref_obj = _nbf_linprog(h, h_dot)
    assert _nbf_objective(alpha, h, h_dot) == pytest.approx(ref_obj, abs=1e-7)
    np.testing.assert_allclose(alpha, ref_alpha, atol=1e-6)
    # no feasible direction improves it: a minimum of a convex function
    for d in ([1e-4, 0.0], [0.0, 1e-4], [1e-4, -1e-4], [-1e-4, 1e-4]):
        trial = np.maximum(alpha + d, 0.0)
        assert _nbf_objective(trial, h, h_dot) >= ref_obj - 1e-12


def test_nbf_behaviour_on_scaled_data():
    h, h_dot, _ = cbf_qp_driver(ALPHA, 3.0, lambda t: 1.0, 80)
    np.testing.assert_array_equal(fit_nbf(h, h_dot), 0.0)  # only separating samples
    h, h_dot = active_series()
    np.testing.assert_allclose(fit_nbf(h, h_dot), ALPHA, atol=1e-6)  # noise-free, h ≥ 1
    noisy = h_dot + np.random.default_rng(0).normal(0.0, 0.1, h.shape)
    alpha = fit_nbf(h, noisy)
    # many samples make the hinge an exact penalty: the cover of the noisy samples lies
    # above the truth, and only samples too near h = 0 to be covered stay violated
    f_hat = constraint_value(h, noisy, alpha)
    assert f_hat[h > 0.5].min() > -1e-7 and f_hat.min() < -0.05
    assert np.median(kappa(h[h > 0.5], alpha) - kappa(h[h > 0.5], ALPHA)) > 0.05
    assert fit_nbf(h - 10.0, h_dot) is None  # nothing in D_safe = {h > 0}


# ------------------------------------------------------------- API


def test_target_learner_pools_pairs():
    learner = TargetAlphaLearner("car5", ridge=0.0)
    h1, hd1 = active_series(n=40)
    h2, hd2 = active_series(n=25)
    for hi, hdi in zip(h1, hd1, strict=True):
        learner.update("car1", hi, hdi, True)
        learner.update("car3", hi, 1.0, False)
    for hi, hdi in zip(h2, hd2, strict=True):
        learner.update("car7", hi, hdi, True)
    pairs = learner.pair_estimates()
    assert pairs["car3"] is None and pairs["car1"] is not None
    pooled = np.vstack(learner.estimator("car1").dataset + learner.estimator("car7").dataset)
    np.testing.assert_allclose(learner.estimate, pooled.mean(axis=0))
    conf = learner.confidence
    assert conf.n_accepted == len(pooled) == (40 - 2) + (25 - 2)
    assert conf.counts.skipped_noncausal == 40 and conf.counts.causal == 65
    with pytest.raises(ValueError, match="target"):
        learner.update("car5", 1.0, 0.0, True)
    assert TargetAlphaLearner("car5").estimate is None


def test_pooled_follows_every_accepted_estimate():
    """``pooled`` is recomputed only when the pool grows: after every sample it equals
    the mean and std of the pooled datasets computed afresh, bit for bit."""
    learner = TargetAlphaLearner("car5", ridge=0.0)
    assert learner.pooled() == (None, None, 0)
    h1, hd1 = active_series(n=30)
    for k, (hi, hdi) in enumerate(zip(h1, hd1, strict=True)):
        learner.update("car1" if k % 3 else "car7", hi, hdi, True)
        learner.update("car3", hi, 1.0, False)
        mean, std, n = learner.pooled()
        data = learner.dataset
        assert n == len(data)
        if data:
            np.testing.assert_array_equal(mean, np.vstack(data).mean(axis=0))
            np.testing.assert_array_equal(std, np.vstack(data).std(axis=0))
            assert not mean.flags.writeable
    assert n > 10
    # a pair forgets (reset) and learns again up to the same size: the pool follows
    learner.estimator("car7").reset()
    assert learner.pooled()[2] == len(learner.dataset) < n
    for hi, hdi in zip(h1[:12], hd1[:12], strict=True):
        learner.update("car7", hi, hdi, True)
    mean, std, _ = learner.pooled()
    np.testing.assert_array_equal(mean, np.vstack(learner.dataset).mean(axis=0))
    for est in list(learner._estimators.values()):
        est.reset()
    assert learner.pooled() == (None, None, 0)


def test_defaults_are_frozen_and_validated():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULTS.delta_c = 2.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="delta_f"):
        LearningDefaults(delta_c=0.1, delta_f=0.2)
    with pytest.raises(ValueError, match="ridge"):
        SequentialAlphaEstimator(ridge=-1.0)
    assert DEFAULTS.warmup == DEFAULTS.q


def test_methods_share_one_signature_and_pickle():
    assert list(METHODS) == ["Ours w/CMS", "NBF w/CMS", "Parametric-CBF", "NBF w/o CMS"]
    h, h_dot, active = mixture(ALPHA, np.random.default_rng(1))
    for method in pickle.loads(pickle.dumps(METHODS)).values():
        alpha = method(h, h_dot, active)
        assert alpha.shape == (DEFAULTS.q,)
    with pytest.raises(ValueError, match="mask"):
        fit_algorithm2(h, h_dot, active.astype(int))
    with pytest.raises(ValueError, match="equal length"):
        fit_nbf(h, h_dot[:-1])


def test_mse_pads_a_shorter_alpha_with_zero_terms():
    """α = [γ] is [γ, 0]: an estimate of two terms against a one-term truth is compared
    term by term, never broadcast."""
    from bullet_cbf.learning import mse

    assert mse([1.0, 0.1], np.array([1.0])) == pytest.approx(0.005)
    assert mse([2.0], np.array([1.0, 0.2])) == pytest.approx((1.0 + 0.04) / 2)
    assert math.isnan(mse(None, np.array([1.0])))


def test_the_scenario_learning_section_defaults_are_the_learners() -> None:
    """``[learning]``'s Algorithm 2 entries default to the learner's own."""
    from bullet_cbf.scenario import LearningSpec

    spec, defaults = LearningSpec(), LearningDefaults()
    for name in ("ridge", "delta_c", "delta_f", "delta_rmse"):
        assert getattr(spec, name) == getattr(defaults, name), name
