"""Property tests of the paper's lemmas (appendix C) on random discrete distributions.

Lemma C.2: H(normalise(p^a)) >= H(p) for a in [0, 1), equality iff p is uniform.
Lemma C.3: iterating p <- normalise(p^a) increases entropy monotonically toward uniform.
Lemma C.4: if Cov_p[log p, log q] > 0, a small negative alpha raises H(normalise(p q^alpha)).
And the same monotonicity through the project's own `skew_log_weights` on buffers of
states with their model densities. Each property is also run against deliberately
inverted weights and must then fail, so the properties can fail.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from skewfit_jax import skew

probability_vectors = st.lists(st.floats(1e-3, 1.0), min_size=2, max_size=40).map(
    lambda xs: np.asarray(xs, np.float64) / np.sum(xs)
)
exponents = st.floats(0.0, 0.95)


def entropy(p: np.ndarray) -> float:
    p = p[p > 0]
    return float(-np.sum(p * np.log(p)))


def normalise(p: np.ndarray) -> np.ndarray:
    return p / p.sum()


def power_map(p: np.ndarray, a: float) -> np.ndarray:
    return normalise(p**a)


def inverted_power_map(p: np.ndarray, a: float) -> np.ndarray:
    """The wrong way round: p^(2 - a) sharpens instead of flattening."""
    return normalise(p ** (2.0 - a))


def is_uniform(p: np.ndarray) -> bool:
    return float(np.max(p) / np.min(p)) < 1.0 + 1e-9


def check_lemma_c2(p, a, skew_map=power_map):
    skewed = skew_map(p, a)
    gain = entropy(skewed) - entropy(p)
    if is_uniform(p):
        assert abs(gain) < 1e-9
    else:
        assert gain >= -1e-12
        if np.var(np.log(p)) > 1e-4:  # strictly non-uniform: strictly higher entropy
            assert gain > 0.0


@settings(max_examples=300, deadline=None)
@given(probability_vectors, exponents)
def test_lemma_c2_skewing_never_lowers_entropy(p, a):
    check_lemma_c2(p, a)


@given(st.integers(2, 50), exponents)
def test_lemma_c2_equality_for_uniform(n, a):
    p = np.full(n, 1.0 / n)
    assert abs(entropy(power_map(p, a)) - np.log(n)) < 1e-9


def check_lemma_c3(p, a, skew_map=power_map, steps=30):
    entropies = [entropy(p)]
    for _ in range(steps):
        p = skew_map(p, a)
        entropies.append(entropy(p))
    assert np.all(np.diff(entropies) >= -1e-12), entropies
    # Converges toward uniform: the gap to log n shrinks by at least the contraction a^steps (log p scales by a).
    gap0, gap = np.log(len(p)) - entropies[0], np.log(len(p)) - entropies[-1]
    assert gap <= gap0 + 1e-12
    if not is_uniform(p) and np.var(np.log(p)) > 1e-4:
        assert gap < gap0


@settings(max_examples=200, deadline=None)
@given(probability_vectors, st.floats(0.05, 0.9))
def test_lemma_c3_iterated_skewing_increases_entropy_toward_uniform(p, a):
    check_lemma_c3(p, a)
    p_final = p
    for _ in range(300):
        p_final = power_map(p_final, a)
    assert np.log(len(p)) - entropy(p_final) < 1e-6 + 0.9**300


def check_lemma_c4(p, q, skew_sign=-1.0):
    log_p, log_q = np.log(p), np.log(q)
    cov = np.sum(p * (log_p - np.sum(p * log_p)) * (log_q - np.sum(p * log_q)))
    assume(cov > 1e-4)
    h0 = entropy(p)
    # First order the gain is eps * cov; the second-order term can dominate down to eps ~ cov / C
    # with C up to ~1e3 here (logs of 1e-3-scale masses), so the ladder reaches 1e-8, where the
    # gain (~1e-12 for cov = 1e-4) is still far above float64 rounding of the entropies (~1e-15).
    gains = [entropy(normalise(p * q ** (skew_sign * eps))) - h0 for eps in 10.0 ** -np.arange(1, 9)]
    assert max(gains) > 0.0, (cov, gains)


@settings(max_examples=300, deadline=None)
@given(probability_vectors.flatmap(lambda p: st.tuples(st.just(p), st.lists(st.floats(1e-3, 1.0), min_size=len(p), max_size=len(p)))))
def test_lemma_c4_small_negative_alpha_raises_entropy_when_covariance_positive(pq):
    p, q_raw = pq
    check_lemma_c4(p, normalise(np.asarray(q_raw)))


# ---- the same monotonicity through the project's own skew weights on state buffers ----

def buffer_from_counts(counts: np.ndarray, num_invalid: int):
    """A replay-like buffer: cell c holds counts[c] states; the model density of a state is its cell's frequency.

    Returns (cell id per slot [N], log_density per slot [N], valid mask [N]); the last
    `num_invalid` slots are empty (garbage density, masked out).
    """
    cells = np.repeat(np.arange(len(counts)), counts)
    log_density = np.log(counts[cells] / counts.sum())
    cells = np.concatenate([cells, np.zeros(num_invalid, int)])
    log_density = np.concatenate([log_density, np.full(num_invalid, 50.0)])
    valid = np.concatenate([np.ones(counts.sum(), bool), np.zeros(num_invalid, bool)])
    return cells, log_density, valid


def skewed_cell_distribution(counts, alpha, num_invalid=3, weight_fn=skew.skew_log_weights):
    cells, log_density, valid = buffer_from_counts(counts, num_invalid)
    weights = np.exp(np.asarray(weight_fn(jnp.asarray(log_density, jnp.float32), alpha, jnp.asarray(valid)), np.float64))
    return np.bincount(cells, weights=weights, minlength=len(counts))


def check_buffer_skew_monotone(counts, alpha, weight_fn=skew.skew_log_weights, steps=5):
    empirical = counts / counts.sum()
    h = [entropy(empirical)]
    dist = empirical
    for _ in range(steps):
        # The skewed distribution becomes the next model; the buffer is resampled to its proportions.
        next_counts = np.maximum(np.round(skewed_cell_distribution(counts, alpha, weight_fn=weight_fn) * 1000), 1).astype(int)
        dist = next_counts / next_counts.sum()
        h.append(entropy(dist))
        counts = next_counts
    assert np.all(np.diff(h) >= -2e-3), h  # tolerance: float32 weights and rounding to integer counts
    if np.var(np.log(empirical)) > 0.05:
        assert h[-1] > h[0] + 1e-3, h


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 60), min_size=2, max_size=25).map(np.asarray), st.floats(-1.0, -0.1))
def test_project_skew_weights_raise_buffer_entropy_monotonically(counts, alpha):
    check_buffer_skew_monotone(counts, alpha)


def test_project_skew_weights_with_alpha_minus_one_make_a_buffer_uniform_over_cells():
    counts = np.array([1, 5, 20, 200])
    dist = skewed_cell_distribution(counts, -1.0)
    np.testing.assert_allclose(dist, 0.25, atol=1e-5)


# ---- the properties can fail: inverted weights must be caught ----

def inverted_project_weights(log_density, alpha, valid_mask):
    """The wrong sign: p^(-alpha), which sharpens the buffer's distribution."""
    unnormalised = jnp.where(valid_mask, -alpha * log_density, -jnp.inf)
    return unnormalised - jax.nn.logsumexp(unnormalised)


def _run_property(check, *strategies_):
    """Run `check` as a hypothesis property over the strategies (raises on a counterexample)."""

    @settings(max_examples=200, deadline=None, database=None)
    @given(st.tuples(*strategies_))
    def prop(args):
        check(*args)

    prop()


def test_lemma_c2_check_fails_for_inverted_weights():
    with pytest.raises(AssertionError):
        _run_property(lambda p, a: check_lemma_c2(p, a, inverted_power_map), probability_vectors, exponents)


def test_lemma_c3_check_fails_for_inverted_weights():
    with pytest.raises(AssertionError):
        _run_property(lambda p, a: check_lemma_c3(p, a, inverted_power_map), probability_vectors, st.floats(0.05, 0.9))


def test_lemma_c4_check_fails_for_inverted_sign():
    strategy = probability_vectors.flatmap(
        lambda p: st.tuples(st.just(p), st.lists(st.floats(1e-3, 1.0), min_size=len(p), max_size=len(p)))
    )
    with pytest.raises(AssertionError):
        _run_property(lambda pq: check_lemma_c4(pq[0], normalise(np.asarray(pq[1])), skew_sign=+1.0), strategy)


def test_buffer_check_fails_for_inverted_project_weights():
    with pytest.raises(AssertionError):
        _run_property(
            lambda counts, alpha: check_buffer_skew_monotone(counts, alpha, weight_fn=inverted_project_weights),
            st.lists(st.integers(1, 60), min_size=2, max_size=25).map(np.asarray),
            st.floats(-1.0, -0.1),
        )
