"""The skew core: density estimators, p^alpha weights, CDF sampling, input validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from skewfit_jax import skew


def test_logmeanexp_estimator_is_log_of_mean_weight():
    log_w = jnp.log(jnp.array([[1.0, 2.0, 3.0, 6.0]]))
    np.testing.assert_allclose(skew.importance_log_density(log_w), np.log([3.0]), rtol=1e-6)


def test_release_estimator_is_mean_of_log_weights_and_paper_estimator_is_log_mean_exp():
    log_w = np.asarray(jax.random.normal(jax.random.key(0), (50, 10)) * 2.0, np.float64)
    release = skew.importance_log_density(jnp.asarray(log_w, jnp.float32), "mean_log_weight")
    paper = skew.importance_log_density(jnp.asarray(log_w, jnp.float32), "logmeanexp")
    np.testing.assert_allclose(release, log_w.mean(-1), rtol=1e-5)
    np.testing.assert_allclose(paper, np.log(np.exp(log_w).mean(-1)), rtol=1e-5)


def test_unknown_estimator_is_rejected():
    with pytest.raises(ValueError, match="estimator='median'"):
        skew.importance_log_density(jnp.zeros((2, 3)), "median")


def test_weights_are_proportional_to_density_power_alpha():
    log_density = jnp.array([-1.0, -2.0, -4.0, 0.5])
    alpha = -0.7
    log_w = skew.skew_log_weights(log_density, alpha, jnp.ones(4, bool))
    w = np.exp(np.asarray(log_w, np.float64))
    expected = np.exp(alpha * np.asarray(log_density, np.float64))
    np.testing.assert_allclose(w, expected / expected.sum(), rtol=1e-5)
    np.testing.assert_allclose(w.sum(), 1.0, rtol=1e-6)


def test_alpha_zero_gives_exactly_uniform_weights_and_uniform_samples():
    log_density = jax.random.normal(jax.random.key(1), (1000,)) * 30.0
    log_w = skew.skew_log_weights(log_density, 0.0, jnp.ones(1000, bool))
    assert np.unique(np.asarray(log_w)).size == 1  # bit-identical weights
    counts = np.bincount(np.asarray(skew.sample_indices(jax.random.key(2), skew.skew_cdf(log_w), 200_000)), minlength=1000)
    # Chi-square against uniform: 999 dof, mean 999, sd ~45; 1200 is > 4 sd.
    chi2 = np.sum((counts - 200.0) ** 2 / 200.0)
    assert chi2 < 1200, chi2


def test_invalid_slots_get_zero_weight_and_are_never_sampled():
    log_density = jnp.array([jnp.nan, -1.0, 7.0, -3.0, jnp.inf])  # garbage only in invalid slots
    mask = jnp.array([False, True, False, True, False])
    log_w = skew.skew_log_weights(log_density, -1.0, mask)
    assert np.all(np.isneginf(np.asarray(log_w)[~np.asarray(mask)]))
    idx = np.asarray(skew.sample_indices(jax.random.key(3), skew.skew_cdf(log_w), 50_000))
    assert set(np.unique(idx)) == {1, 3}
    # p(1)/p(3) = exp(-1 * (-1)) / exp(-1 * (-3)) = e^-2
    ratio = np.mean(idx == 1) / np.mean(idx == 3)
    assert abs(ratio - np.exp(-2.0)) < 0.01


def test_sampled_frequencies_match_weights():
    rng = jax.random.key(4)
    log_density = jax.random.normal(rng, (64,)) * 2.0
    log_w = skew.skew_log_weights(log_density, -0.5, jnp.ones(64, bool))
    counts = np.bincount(np.asarray(skew.sample_indices(jax.random.key(5), skew.skew_cdf(log_w), 400_000)), minlength=64)
    np.testing.assert_allclose(counts / 400_000, np.exp(np.asarray(log_w)), atol=3e-3)


def test_sampler_is_jittable_and_vmappable_over_alpha():
    log_density = jnp.linspace(-5.0, 0.0, 100)
    mask = jnp.ones(100, bool)

    @jax.jit
    def sample(alpha, key):
        return skew.skewed_sample(key, log_density, alpha, mask, 4096)

    alphas = jnp.array([0.0, -1.0])
    idx = jax.vmap(sample)(alphas, jax.random.split(jax.random.key(6), 2))
    assert idx.shape == (2, 4096) and idx.dtype == jnp.int32
    # alpha = -1 favours low-density slots (low index), alpha = 0 is uniform.
    assert float(jnp.mean(idx[1])) < float(jnp.mean(idx[0])) - 10


@pytest.mark.parametrize("alpha", [0.1, -1.5, float("nan")])
def test_alpha_outside_range_is_rejected(alpha):
    with pytest.raises(ValueError, match=r"alpha=.*\[-1, 0\]"):
        skew.skew_log_weights(jnp.zeros(3), alpha, jnp.ones(3, bool))


@pytest.mark.parametrize("batch_size", [0, -3, 2.5])
def test_non_positive_batch_size_is_rejected(batch_size):
    with pytest.raises(ValueError, match="batch_size"):
        skew.sample_indices(jax.random.key(0), jnp.ones(3), batch_size)


def test_mask_without_valid_slot_is_rejected():
    with pytest.raises(ValueError, match="valid_mask has no valid slot"):
        skew.skew_log_weights(jnp.zeros(3), -0.5, jnp.zeros(3, bool))


def test_non_finite_log_density_in_a_valid_slot_is_rejected_with_its_index():
    with pytest.raises(ValueError, match=r"log_density\[2\]=nan"):
        skew.skew_log_weights(jnp.array([0.0, 1.0, jnp.nan]), -0.5, jnp.ones(3, bool))
    assert int(skew.count_nonfinite(jnp.array([0.0, jnp.inf, jnp.nan]), jnp.array([True, True, False]))) == 1


# ----------------------------------------------------------------------------- extreme inputs

from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

# Buffer sizes the properties are drawn at: edge cases and large ones, a fixed set so the eager
# ops compile once per size instead of once per example.
SLOT_COUNTS = [1, 2, 3, 7, 64, 1000, 3000, 5000]


@pytest.mark.parametrize("scale, alpha", [(1.0, -0.5), (0.1, -1.0)])
def test_cdf_never_decreases_and_zero_weight_slots_are_never_drawn_at_100k_slots(scale, alpha):
    # Near-uniform weights over 100K slots: a plain float32 cumsum steps down ~200 times
    # here and gives ~450 invalid slots a sliver of probability.
    num_slots = 100_000
    log_density = jax.random.normal(jax.random.key(0), (num_slots,)) * scale
    valid = np.asarray(jax.random.uniform(jax.random.key(1), (num_slots,)) > 0.3)
    cdf = np.asarray(jax.jit(skew.skew_cdf)(skew.skew_log_weights(log_density, alpha, valid)))
    increments = np.diff(cdf, prepend=0.0)
    assert np.all(increments >= 0.0)
    assert np.all(increments[~valid] == 0.0)
    draws = np.asarray(jax.jit(lambda key: skew.sample_indices(key, jnp.asarray(cdf), 2_000_000))(jax.random.key(2)))
    assert valid[draws].all()


def test_a_uniform_that_rounds_up_to_the_total_goes_to_the_last_positive_slot():
    # The CDF ends on zero-weight slots; u * total == total must not land on slot N-1.
    cdf = skew.monotone_cdf(jnp.array([0.0, 1.0, 2.0, 0.0, 0.0]))
    targets = jnp.array([0.0, 0.5, 1.0, 2.9, 3.0])  # 3.0 = the total
    np.testing.assert_array_equal(skew.slots_at(cdf, targets), [1, 1, 2, 2, 2])
    draws = np.asarray(skew.sample_indices(jax.random.key(0), cdf, 10_000))
    assert set(np.unique(draws)) == {1, 2}


@settings(max_examples=30, deadline=None)
@given(magnitude=st.floats(1e5, 1e30), sign=st.sampled_from([-1.0, 1.0]), num_slots=st.sampled_from(SLOT_COUNTS),
       alpha=st.floats(-1.0, -1e-3))
def test_tied_log_densities_of_any_magnitude_give_exactly_uniform_weights(magnitude, sign, num_slots, alpha):
    log_w = skew.skew_log_weights(jnp.full((num_slots,), sign * magnitude, jnp.float32), alpha,
                                  jnp.ones(num_slots, bool))
    weights = np.exp(np.asarray(log_w, np.float64))
    assert abs(weights.sum() - 1.0) < 1e-5
    np.testing.assert_allclose(weights, 1.0 / num_slots, rtol=1e-5)


finite_float32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=40, deadline=None)
@given(log_density=hnp.arrays(np.float32, st.sampled_from(SLOT_COUNTS), elements=finite_float32),
       alpha=st.floats(-1.0, 0.0), data=st.data())
def test_weights_sum_to_one_for_any_finite_float32_input(log_density, alpha, data):
    valid = data.draw(hnp.arrays(bool, log_density.shape, elements=st.booleans()))
    valid[data.draw(st.integers(0, log_density.size - 1))] = True
    weights = np.exp(np.asarray(skew.skew_log_weights(log_density, alpha, valid), np.float64))
    assert np.all(np.isfinite(weights))
    assert abs(weights.sum() - 1.0) < 1e-5
    assert np.all(weights[~valid] == 0.0)


def test_float64_input_that_overflows_float32_is_rejected():
    with pytest.raises(ValueError, match=r"log_density\[0\]=-inf \(as float32\) is not finite"):
        skew.skew_log_weights(np.array([-1e39, 0.0]), -0.5, np.ones(2, bool))


def test_no_valid_slot_under_jit_gives_zero_weights_not_nan_and_is_detectable():
    log_weights = jax.jit(lambda ld, v: skew.skew_log_weights(ld, -0.5, v))(jnp.zeros(6), jnp.zeros(6, bool))
    assert np.all(np.isneginf(np.asarray(log_weights)))
    assert int(jax.jit(skew.num_valid_slots)(jnp.zeros(6, bool))) == 0
    cdf = skew.skew_cdf(log_weights)
    assert np.all(np.asarray(cdf) == 0.0)
    assert np.all(np.asarray(skew.sample_indices(jax.random.key(0), cdf, 8)) == 0)


def test_index_blocks_equal_one_search_per_key():
    cdf = skew.skew_cdf(skew.skew_log_weights(jax.random.normal(jax.random.key(0), (5000,)), -1.0,
                                              jnp.arange(5000) % 7 != 0))
    keys = jax.random.split(jax.random.key(1), 40)
    blocks = np.asarray(jax.jit(lambda k: skew.sample_index_blocks(k, cdf, 64))(keys))
    one_by_one = np.stack([np.asarray(skew.sample_indices(key, cdf, 64)) for key in keys])
    # Two programs, compared exactly: a draw is integer work (threefry bits, a uniform made
    # from them by bit operations, one multiply by the total, comparisons), every step of
    # which is exactly rounded in any program.
    np.testing.assert_array_equal(blocks, one_by_one)
