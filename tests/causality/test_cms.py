"""CMS causality (paper Sec. III-B, Algorithm 1, :mod:`bullet_cbf.causality.cms`): identities,
known systems, bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from bullet_cbf.causality import (
    CausalityMonitor,
    cms_index,
    cms_index_batch,
    cms_index_bruteforce,
    delay_embed,
)

WINDOW = 30
"""Samples per CMS window, the monitor's default (1.5 s at 20 Hz)."""
THRESHOLD = 0.5
"""Index above which a pair counts as causal (exp(−Δ) > 0.5 ⇔ Δ < 0.69)."""


def coupled_logistic(
    steps: int, b_xy: float = 0.02, b_yx: float = 0.1, transient: int = 300
) -> tuple[np.ndarray, np.ndarray]:
    """Coupled logistic maps of Sugihara et al. (2012), x0 = 0.4, y0 = 0.2:

    x(t+1) = x(3.8 − 3.8x − b_xy·y),  y(t+1) = y(3.5 − 3.5y − b_yx·x).
    With b_yx = 0.1 > b_xy = 0.02, x drives y more strongly than y drives x.
    """
    x, y = 0.4, 0.2
    out = np.empty((2, steps + transient))
    for t in range(steps + transient):
        x, y = x * (3.8 - 3.8 * x - b_xy * y), y * (3.5 - 3.5 * y - b_yx * x)
        out[:, t] = x, y
    return out[0, transient:], out[1, transient:]


def car_like(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, u): a barrier [-] that dips towards 0 and a speed [m/s] that brakes near it."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)
    h = 0.15 + 4.0 * (t - 0.6) ** 2
    u = 20.0 - 12.0 * np.clip(1.0 - h, 0.0, None) ** 2 + rng.normal(0.0, 0.05, n)
    return h, u


# --- closed-form leave-one-out equals retraining --------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("n", [8, 25, 60])
@pytest.mark.parametrize("centres", [None, 5])
def test_closed_form_equals_bruteforce_random(seed: int, n: int, centres: int | None) -> None:
    rng = np.random.default_rng(seed)
    source, target = rng.normal(size=(2, n))
    closed = cms_index(source, target, centres=centres)
    brute = cms_index_bruteforce(source, target, centres=centres)
    assert 0.0 < closed <= 1.0
    assert closed == pytest.approx(brute, rel=1e-8)


@pytest.mark.parametrize(("n", "seed"), [(100, 0), (250, 1)])
def test_closed_form_equals_bruteforce_long_windows(n: int, seed: int) -> None:
    """Windows far longer than the monitor's: the kernel's fused factor and inverse (above
    ``FUSED_ABOVE`` points) and its sampled median (above 141 points)."""
    from bullet_cbf.causality.rippa import FUSED_ABOVE

    assert n > FUSED_ABOVE
    rng = np.random.default_rng(seed)
    t = n + 2  # n delay vectors with E = 3
    sources = np.vstack([rng.normal(size=t).cumsum(), rng.normal(size=t)])
    sources = sources[: 2 if n < 200 else 1]  # retraining: n solves of size n − 1 per row
    target = rng.normal(size=t) if seed % 2 == 0 else rng.normal(size=t).cumsum()
    closed = cms_index_batch(sources, target)
    brute = [cms_index_bruteforce(s, target) for s in sources]
    np.testing.assert_allclose(closed, brute, rtol=1e-8, atol=0.0)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"centres": 8},
        {"embedding": 2, "delay": 2},
        {"width": 0.7, "ridge": 1e-2},
        {"standardize": False, "sigma": 0.5},
    ],
)
@pytest.mark.parametrize("seed", [0, 1])
def test_closed_form_equals_bruteforce_car_like(options: dict, seed: int) -> None:
    h, u = car_like(40, seed)
    closed = cms_index(h, u, **options)
    brute = cms_index_bruteforce(h, u, **options)
    assert closed == pytest.approx(brute, rel=1e-8)
    assert closed > THRESHOLD  # the braking speed is a smooth function of h


def test_centres_at_least_n_means_every_point() -> None:
    rng = np.random.default_rng(4)
    source, target = rng.normal(size=(2, 20))
    n = 20 - 2  # delay vectors for E = 3, τ = 1
    assert cms_index(source, target, centres=n) == cms_index(source, target)


def test_delay_embedding_is_reverse_chronological() -> None:
    emb = delay_embed(np.arange(6.0), embedding=3, delay=2)
    np.testing.assert_array_equal(emb, [[4.0, 2.0, 0.0], [5.0, 3.0, 1.0]])


def test_index_is_scale_and_offset_free() -> None:
    h, u = car_like(30, 0)
    ref = cms_index(h, u)
    assert cms_index(25.0 * h - 3.0, 3.6 * u + 1.0) == pytest.approx(ref, rel=1e-10)


# --- known systems ---------------------------------------------------------------------


def windowed_indices(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R(x drives y), R(y drives x)) over consecutive, non-overlapping windows."""
    pairs = list(zip(x.reshape(-1, WINDOW), y.reshape(-1, WINDOW), strict=True))
    return (
        np.array([cms_index(a, b) for a, b in pairs]),
        np.array([cms_index(b, a) for a, b in pairs]),
    )


def test_coupled_logistic_true_direction_wins() -> None:
    """CMS(source=x, target=y) cross-maps M_y → M_x; x drives y, so it must win."""
    x_drives_y, y_drives_x = windowed_indices(*coupled_logistic(200 * WINDOW))
    assert np.mean(x_drives_y > y_drives_x) >= 0.95
    assert np.mean(x_drives_y) > np.mean(y_drives_x)


def test_uncoupled_logistic_scores_low_both_ways() -> None:
    """Without coupling neither direction passes the threshold in most windows."""
    strong, _ = windowed_indices(*coupled_logistic(200 * WINDOW))
    for r in windowed_indices(*coupled_logistic(200 * WINDOW, b_xy=0.0, b_yx=0.0)):
        assert np.mean(r) < THRESHOLD
        assert np.mean(r < THRESHOLD) >= 0.9
        assert np.mean(r) < np.mean(strong)


def test_independent_noise_scores_low() -> None:
    rng = np.random.default_rng(7)
    r = [cms_index(*rng.normal(size=(2, WINDOW))) for _ in range(100)]
    assert max(r) < THRESHOLD


# --- bad input -------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["source", "target", "both"])
def test_constant_series_scores_zero_without_warnings(which: str) -> None:
    rng = np.random.default_rng(0)
    source, target = rng.normal(size=(2, WINDOW))
    if which in ("source", "both"):
        source = np.full(WINDOW, 3.0)
    if which in ("target", "both"):
        target = np.full(WINDOW, 20.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            assert cms_index(source, target) == 0.0
            assert cms_index_bruteforce(source, target) == 0.0
            assert cms_index(source, target, standardize=False) == 0.0


def test_short_window_raises_with_needed_length() -> None:
    with pytest.raises(ValueError, match="need at least 6"):
        cms_index(np.arange(5.0), np.arange(5.0) ** 2)
    with pytest.raises(ValueError, match="need at least 11"):
        cms_index(np.arange(10.0), np.arange(10.0) ** 2, embedding=4, delay=2)
    with pytest.raises(ValueError, match="need at least"):
        CausalityMonitor("j", ["k"], window=5)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_raises(bad: float) -> None:
    h, u = car_like(WINDOW, 0)
    h[3] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        cms_index(h, u)
    with pytest.raises(ValueError, match="NaN or inf"):
        cms_index_bruteforce(u, h)
    with pytest.raises(ValueError, match="NaN or inf"):
        cms_index_batch(np.vstack([u, h]), u)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"embeding": 3}, "unknown CMS option"),
        ({"embedding": 0}, "'embedding'"),
        ({"ridge": 0.0}, "'ridge'"),
        ({"width": "mean"}, "'width'"),
        ({"centres": 0}, "'centres'"),
    ],
)
def test_bad_options_raise(options: dict, match: str) -> None:
    h, u = car_like(WINDOW, 0)
    with pytest.raises(ValueError, match=match):
        cms_index(h, u, **options)


# --- batch ---------------------------------------------------------------------------


@pytest.mark.parametrize("options", [{}, {"centres": 10}])
def test_batch_equals_individual_calls(options: dict) -> None:
    rng = np.random.default_rng(3)
    h, u = car_like(WINDOW, 1)
    sources = np.vstack([h, rng.normal(size=(5, WINDOW)), np.full(WINDOW, 2.0)])
    batch = cms_index_batch(sources, u, **options)
    single = [cms_index(s, u, **options) for s in sources]
    np.testing.assert_allclose(batch, single, rtol=1e-12, atol=0.0)
    assert batch[-1] == 0.0


# --- the numba kernel equals the LAPACK reference --------------------------------------------


@pytest.mark.parametrize(
    "options",
    [{}, {"embedding": 2, "delay": 2}, {"width": 0.7, "ridge": 1e-2}, {"standardize": False}],
)
def test_kernel_equals_numpy_path_on_random_windows(options: dict) -> None:
    from cms_reference import rippa_rows

    from bullet_cbf.causality.cms import cms_rows, make_options

    opts = make_options(**options)
    for seed in range(40):
        rng = np.random.default_rng(seed)
        p, t = int(rng.integers(1, 8)), int(rng.integers(opts.min_window, 60))
        sources = rng.normal(size=(p, t)).cumsum(axis=1) if seed % 2 else rng.normal(size=(p, t))
        target = rng.normal(size=t).cumsum()
        sources[0] = 3.0 if seed % 5 == 0 else sources[0]  # a constant row scores 0
        fast = cms_rows(sources, target, opts)
        np.testing.assert_allclose(fast, rippa_rows(sources, target, opts), rtol=1e-10)
        assert fast.tobytes() == cms_rows(sources, target, opts).tobytes()  # deterministic


@pytest.mark.parametrize(
    "target", [np.zeros(30), np.tile([0.0, 1.0], 15), np.tile([1.0, 2.0, 2.0], 10)]
)
def test_kernel_special_windows_match_the_reference(target: np.ndarray) -> None:
    """Constant target, and embeddings with repeated points (the median's special cases)."""
    from cms_reference import rippa_rows

    from bullet_cbf.causality.cms import cms_rows, make_options

    opts = make_options()
    sources = np.random.default_rng(3).normal(size=(3, 30))
    np.testing.assert_allclose(
        cms_rows(sources, target, opts), rippa_rows(sources, target, opts), rtol=1e-10
    )


def _sample_misses(m: int) -> np.ndarray:
    """Squared distances whose evenly spaced sample (the kernel's bracket) is one value."""
    d2 = np.random.default_rng(m).exponential(size=m)
    d2[:: m // 1024] = 9.0
    return d2


@pytest.mark.parametrize("m", [10001, 19900, 31125, 79800])
@pytest.mark.parametrize(
    "make",
    [
        lambda m: np.random.default_rng(m).exponential(size=m),
        lambda m: np.round(np.random.default_rng(m).exponential(size=m), 1),  # ties
        lambda m: np.where(np.arange(m) % 4 == 0, 1.5, 0.0),  # mostly zeros
        lambda m: np.sort(np.random.default_rng(m).exponential(size=m)),
        _sample_misses,
    ],
)
def test_kernel_median_equals_numpy_on_long_windows(m: int, make) -> None:
    """The kernel brackets the median of many distances by a sample; it must stay exact."""
    from bullet_cbf.causality import kernels
    from bullet_cbf.causality.cms import _median_distance

    d2 = make(m)
    assert kernels._median_distance(d2.copy()) == _median_distance(d2.copy())


@pytest.mark.parametrize("repeats", [8, 40])  # 30 and 158 delay vectors: unfused, fused
def test_singular_gram_matrix_raises_linalg_error_on_both_paths(repeats: int) -> None:
    from cms_reference import rippa_rows

    from bullet_cbf.causality.cms import cms_rows, make_options

    opts = make_options(ridge=1e-20)
    target = np.tile([0.0, 1.0, 2.0, 5.0], repeats)  # delay vectors repeat: Φ is singular
    sources = np.random.default_rng(0).normal(size=(2, 4 * repeats))
    for path in (cms_rows, rippa_rows):
        with pytest.raises(np.linalg.LinAlgError, match="not positive definite; raise 'ridge'"):
            path(sources, target, opts)
