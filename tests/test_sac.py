"""Behaviour of skewfit_jax.sac: shapes, tanh-Gaussian algebra, Polyak rate, entropy
tuning, vmap/scan equivalences, and learning a toy goal-reaching task."""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

from skewfit_jax.sac import (
    SACBatch,
    SACConfig,
    init_sac,
    make_policy_network,
    make_q_network,
    policy_action,
    policy_actions_mixed,
    sac_update,
    sac_update_block,
    soft_td_target,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
    tanh_log_det_jacobian,
)

SMALL = SACConfig(policy_hidden_sizes=(16, 16), q_hidden_sizes=(16, 16))
OBS_DIM, GOAL_DIM, ACTION_DIM, BATCH = 3, 2, 2, 32
update = jax.jit(sac_update)  # one compile per (config, batch structure), shared by tests


def random_batch(rng, batch_size=BATCH, with_mask=False) -> SACBatch:
    keys = jax.random.split(rng, 6)
    return SACBatch(
        obs=jax.random.normal(keys[0], (batch_size, OBS_DIM)),
        action=jax.random.uniform(keys[1], (batch_size, ACTION_DIM), minval=-1, maxval=1),
        next_obs=jax.random.normal(keys[2], (batch_size, OBS_DIM)),
        goal=jax.random.normal(keys[3], (batch_size, GOAL_DIM)),
        reward=-jax.random.uniform(keys[4], (batch_size,)),
        discount_mask=(jax.random.uniform(keys[5], (batch_size,)) > 0.5).astype(jnp.float32)
        if with_mask
        else None,
    )


def leaves_close(a, b, rtol, atol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


# ------------------------------------------------------------------------ config


def test_paper_defaults():
    config = SACConfig()
    assert config.policy_hidden_sizes == (400, 300) and config.q_hidden_sizes == (400, 300)
    assert (config.discount, config.tau) == (0.99, 1e-3)
    assert config.policy_lr == config.q_lr == config.alpha_lr == 1e-3
    assert (config.log_std_min, config.log_std_max) == (-20.0, 2.0)
    assert config.target_entropy_per_action_dim == -1.0
    assert config.soft_target_entropy is True


@pytest.mark.parametrize(
    "field, value",
    [
        ("discount", 1.5),
        ("discount", -0.1),
        ("tau", 0.0),
        ("tau", 1.1),
        ("policy_lr", 0.0),
        ("q_lr", -1e-3),
        ("alpha_lr", float("nan")),
        ("log_std_max", -20.0),
        ("policy_hidden_sizes", [400, 300]),
        ("q_hidden_sizes", (400, 0)),
        ("q_hidden_sizes", ()),
        ("soft_target_entropy", 1),
        ("target_entropy_per_action_dim", float("inf")),
    ],
)
def test_config_rejects_bad_values_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=re.escape(f"SACConfig.{field}={value!r}")):
        dataclasses.replace(SACConfig(), **{field: value})


# ------------------------------------------------------------------------ shapes


def test_shapes_and_default_architecture():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SACConfig())
    policy = state.policy_params["params"]
    assert policy["Dense_0"]["kernel"].shape == (OBS_DIM + GOAL_DIM, 400)
    assert policy["Dense_1"]["kernel"].shape == (400, 300)
    assert policy["mean"]["kernel"].shape == (300, ACTION_DIM)
    assert policy["log_std"]["kernel"].shape == (300, ACTION_DIM)
    q = state.q_params["params"]
    assert q["twins"]["hidden0"]["kernel"].shape == (2, OBS_DIM + GOAL_DIM + ACTION_DIM, 400)
    assert q["twins"]["hidden1"]["kernel"].shape == (2, 400, 300)
    assert q["twins"]["out"]["kernel"].shape == (2, 300, 1)
    # The twins are initialised independently.
    assert not np.allclose(q["twins"]["hidden0"]["kernel"][0], q["twins"]["hidden0"]["kernel"][1])
    assert state.log_alpha.shape == () and state.num_updates.dtype == jnp.int32


def _twin_q_one_by_one(q_params, obs, goal, action):
    """Reference for the fused twins: each twin's MLP evaluated on its own, layer by layer."""
    twins = q_params["params"]["twins"]
    layers = sorted((name for name in twins if name.startswith("hidden")), key=lambda n: int(n[6:]))
    inputs = jnp.concatenate([obs, goal, action], axis=-1)
    values = []
    for twin in (0, 1):
        hidden = inputs
        for name in layers:
            hidden = jax.nn.relu(hidden @ twins[name]["kernel"][twin] + twins[name]["bias"][twin])
        values.append((hidden @ twins["out"]["kernel"][twin] + twins["out"]["bias"][twin])[..., 0])
    return jnp.stack(values, axis=-1)


def test_fused_twins_equal_two_separate_networks_values_and_gradients():
    config = SACConfig(q_hidden_sizes=(64, 48))
    state = init_sac(jax.random.key(3), OBS_DIM, GOAL_DIM, ACTION_DIM, config)
    batch = random_batch(jax.random.key(4))
    fused = make_q_network(config).apply

    def loss(function, params, action):
        return jnp.sum(jnp.sin(function(params, batch.obs, batch.goal, action)) * jnp.arange(1.0, 3.0))

    values = fused(state.q_params, batch.obs, batch.goal, batch.action)
    reference = _twin_q_one_by_one(state.q_params, batch.obs, batch.goal, batch.action)
    assert values.shape == (BATCH, 2)
    np.testing.assert_allclose(values, reference, rtol=1e-6, atol=1e-7)
    fused_grads = jax.grad(lambda p, a: loss(fused, p, a), argnums=(0, 1))(state.q_params, batch.action)
    reference_grads = jax.grad(lambda p, a: loss(_twin_q_one_by_one, p, a), argnums=(0, 1))(
        state.q_params, batch.action)
    leaves_close(fused_grads, reference_grads, rtol=1e-5, atol=1e-7)
    # A change to twin 1's parameters moves twin 1 only.
    twins = dict(state.q_params["params"]["twins"])
    twins["hidden0"] = dict(twins["hidden0"], bias=twins["hidden0"]["bias"].at[1].add(1.0))
    moved = fused({"params": {"twins": twins}}, batch.obs, batch.goal, batch.action)
    np.testing.assert_array_equal(moved[:, 0], values[:, 0])
    assert np.all(np.abs(moved[:, 1] - values[:, 1]) > 0)


def test_update_shapes_and_counter():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    batch = random_batch(jax.random.key(1))
    new_state, metrics = update(state, batch, jax.random.key(2))
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    for old, new in zip(jax.tree.leaves(state), jax.tree.leaves(new_state), strict=True):
        assert old.shape == new.shape and old.dtype == new.dtype
    assert int(new_state.num_updates) == 1
    assert set(metrics) >= {"q_loss", "policy_loss", "alpha_loss", "alpha", "entropy"}
    for value in metrics.values():
        assert value.shape == () and np.isfinite(value)
    # A plain 5-tuple is the same batch with no discount mask.
    tuple_state, tuple_metrics = update(state, tuple(batch[:5]), jax.random.key(2))
    leaves_close(tuple_state, new_state, 0, 0)
    with pytest.raises(ValueError, match="5 or 6"):
        sac_update(state, tuple(batch[:4]), jax.random.key(2))


def test_policy_action_shapes_and_range():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    obs = 10.0 * jax.random.normal(jax.random.key(1), (7, 5, OBS_DIM))
    goal = jnp.ones((7, 5, GOAL_DIM))
    stochastic = policy_action(state.policy_params, obs, goal, jax.random.key(2), False, SMALL)
    deterministic = policy_action(state.policy_params, obs, goal, None, True, SMALL)
    assert stochastic.shape == deterministic.shape == (7, 5, ACTION_DIM)
    assert jnp.all(jnp.abs(stochastic) <= 1.0) and jnp.all(jnp.abs(deterministic) <= 1.0)
    again = policy_action(state.policy_params, obs, goal, jax.random.key(3), True, SMALL)
    np.testing.assert_array_equal(deterministic, again)
    assert not np.allclose(stochastic, deterministic)
    with pytest.raises(ValueError, match="needs an rng"):
        policy_action(state.policy_params, obs, goal, None, False, SMALL)


def test_mixed_actions_are_the_stochastic_and_the_deterministic_actions_of_their_rows():
    """One policy pass for exploration rows (sampled) and evaluation rows (tanh(mean)): each
    part equals policy_action on those rows alone (the same key, the same noise). Seven rows
    and three are two programs whose matmuls XLA tiles differently, so the actions agree to
    float32 rounding (relative 1e-6), not bit for bit."""
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    obs = jax.random.normal(jax.random.key(1), (7, OBS_DIM))
    goal = jax.random.normal(jax.random.key(4), (7, GOAL_DIM))
    key = jax.random.key(2)
    mixed = jax.jit(policy_actions_mixed, static_argnums=(4, 5))(state.policy_params, obs, goal, key, 3, SMALL)
    sampled = jax.jit(policy_action, static_argnums=(4, 5))(state.policy_params, obs[:3], goal[:3], key, False, SMALL)
    mean = jax.jit(policy_action, static_argnums=(4, 5))(state.policy_params, obs[3:], goal[3:], None, True, SMALL)
    assert mixed.shape == (7, ACTION_DIM)
    np.testing.assert_allclose(mixed[:3], sampled, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(mixed[3:], mean, rtol=1e-6, atol=1e-9)
    assert not np.allclose(mixed[:3], policy_action(state.policy_params, obs[:3], goal[:3], None, True, SMALL))


@pytest.mark.parametrize("bias, clamped", [(50.0, 2.0), (-50.0, -20.0)])
def test_log_std_is_clamped_to_config_range(bias, clamped):
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    params = jax.tree.map(lambda x: x, state.policy_params)
    params["params"]["log_std"]["bias"] = jnp.full((ACTION_DIM,), bias)
    _, log_std = make_policy_network(SMALL, ACTION_DIM).apply(
        params, jnp.zeros((4, OBS_DIM)), jnp.zeros((4, GOAL_DIM))
    )
    np.testing.assert_array_equal(log_std, clamped)


# ---------------------------------------------------------- tanh-Gaussian algebra


def test_log_prob_integrates_to_gaussian_interval_masses():
    """Change of variables: ∫_a1^a2 π(a) da = Φ((atanh a2 − μ)/σ) − Φ((atanh a1 − μ)/σ)."""
    mean, log_std = jnp.array([0.4]), jnp.array([0.3])
    edges = jnp.array([-0.99, -0.9, -0.5, 0.0, 0.3, 0.7, 0.95, 0.999])
    for low, high in zip(edges[:-1], edges[1:]):
        grid = jnp.linspace(low, high, 20001)
        density = jnp.exp(tanh_gaussian_log_prob(jnp.arctanh(grid)[:, None], mean, log_std))
        numeric_mass = jnp.trapezoid(density, grid)
        std = jnp.exp(log_std[0])
        exact_mass = norm.cdf((jnp.arctanh(high) - mean[0]) / std) - norm.cdf(
            (jnp.arctanh(low) - mean[0]) / std
        )
        np.testing.assert_allclose(numeric_mass, exact_mass, rtol=2e-3, atol=1e-5)


def test_sampled_actions_follow_the_density_and_log_prob_is_consistent():
    """Histogram of samples ≈ bin masses of exp(log_prob); the sampler's log-prob
    equals tanh_gaussian_log_prob at atanh(action); dims add up."""
    mean, log_std = jnp.array([-0.3, 1.0]), jnp.array([0.0, -0.5])
    num = 200_000
    actions, log_probs = tanh_gaussian_sample(
        jax.random.key(0), jnp.broadcast_to(mean, (num, 2)), jnp.broadcast_to(log_std, (num, 2))
    )
    edges = np.linspace(-0.999, 0.999, 11)
    for dim in range(2):
        counts, _ = np.histogram(np.asarray(actions[:, dim]), bins=edges)
        for i, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
            grid = jnp.linspace(low, high, 2001)
            density = jnp.exp(
                tanh_gaussian_log_prob(jnp.arctanh(grid)[:, None], mean[dim : dim + 1], log_std[dim : dim + 1])
            )
            assert abs(counts[i] / num - float(jnp.trapezoid(density, grid))) < 4e-3
    moderate = jnp.all(jnp.abs(actions) < 0.99, axis=-1)
    recomputed = tanh_gaussian_log_prob(jnp.arctanh(actions), mean, log_std)
    np.testing.assert_allclose(log_probs[moderate], recomputed[moderate], rtol=1e-3, atol=1e-3)
    per_dim = sum(
        tanh_gaussian_log_prob(jnp.arctanh(actions[:100, d : d + 1]), mean[d : d + 1], log_std[d : d + 1])
        for d in range(2)
    )
    np.testing.assert_allclose(per_dim, recomputed[:100], rtol=1e-5, atol=1e-5)


def test_log_det_jacobian_matches_autodiff_and_is_finite_when_saturated():
    pre_tanh = jnp.linspace(-5.0, 5.0, 101)
    autodiff = jnp.log(jax.vmap(jax.grad(jnp.tanh))(pre_tanh))
    np.testing.assert_allclose(tanh_log_det_jacobian(pre_tanh), autodiff, rtol=1e-4, atol=1e-4)
    saturated = jnp.array([-30.0, 30.0])  # log(1 - tanh(u)^2) -> log 4 - 2|u|
    np.testing.assert_allclose(tanh_log_det_jacobian(saturated), np.log(4.0) - 60.0, rtol=1e-6)


# ------------------------------------------------------------------ target / TD


def test_td_target_formula_mask_and_entropy_flag():
    reward, next_q, next_log_prob = jnp.array([1.0, -2.0]), jnp.array([3.0, 4.0]), jnp.array([0.5, -1.0])
    alpha, discount = jnp.float32(0.2), 0.9
    soft = soft_td_target(reward, None, next_q, next_log_prob, alpha, discount, True)
    np.testing.assert_allclose(soft, reward + discount * (next_q - alpha * next_log_prob), rtol=1e-6)
    hard = soft_td_target(reward, None, next_q, next_log_prob, alpha, discount, False)
    np.testing.assert_allclose(hard, reward + discount * next_q, rtol=1e-6)
    masked = soft_td_target(reward, jnp.array([0.0, 1.0]), next_q, next_log_prob, alpha, discount, True)
    np.testing.assert_allclose(masked, jnp.array([reward[0], soft[1]]), rtol=1e-6)


def test_update_wires_discount_mask_and_entropy_flag():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    batch = random_batch(jax.random.key(1), with_mask=True)
    _, terminal = update(state, batch._replace(discount_mask=jnp.zeros(BATCH)), jax.random.key(2))
    np.testing.assert_allclose(terminal["td_target_mean"], jnp.mean(batch.reward), rtol=1e-6)
    never_terminal = batch._replace(discount_mask=jnp.ones(BATCH))
    _, soft = update(state, never_terminal, jax.random.key(2))
    hard_state = state.replace(config=dataclasses.replace(SMALL, soft_target_entropy=False))
    _, hard = update(hard_state, never_terminal, jax.random.key(2))
    # Without the bonus the target is lower by γ·α·(−log π) ≈ 0.99 · 1 · entropy > 0.
    gap = float(soft["td_target_mean"] - hard["td_target_mean"])
    assert gap > 0.1, gap


def _shift_twin_outputs(q_params, shifts):
    """Add shifts[i] to the output bias of twin i, so Q_i moves by exactly shifts[i]."""
    twins = dict(q_params["params"]["twins"])
    twins["out"] = dict(twins["out"], bias=twins["out"]["bias"] + jnp.asarray(shifts)[:, None])
    return {"params": {"twins": twins}}


def test_td_target_and_policy_loss_use_the_min_of_the_twins():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    batch = random_batch(jax.random.key(1), with_mask=True)._replace(discount_mask=jnp.ones(BATCH))
    _, base = update(state, batch, jax.random.key(2))
    for shifts in ([100.0, 0.0], [0.0, 100.0], [100.0, 100.0]):
        # Only raising both twins raises the min. Raising one swaps which twin is the
        # min per sample, which moves the result by |Q0 − Q1| ≲ 0.01 at init: atol 0.05.
        expected_shift = min(shifts)
        shifted_target = state.replace(target_q_params=_shift_twin_outputs(state.target_q_params, shifts))
        _, metrics = update(shifted_target, batch, jax.random.key(2))
        np.testing.assert_allclose(
            metrics["td_target_mean"] - base["td_target_mean"], SMALL.discount * expected_shift, atol=0.05
        )
        shifted_online = state.replace(q_params=_shift_twin_outputs(state.q_params, shifts))
        _, metrics = update(shifted_online, batch, jax.random.key(2))
        np.testing.assert_allclose(
            metrics["policy_loss"] - base["policy_loss"], -expected_shift, atol=0.05
        )


@pytest.mark.parametrize("tau", [1e-3, 0.1])
def test_target_moves_exactly_tau_toward_updated_online_q(tau):
    config = dataclasses.replace(SMALL, tau=tau)
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, config)
    leaves_close(state.target_q_params, state.q_params, 0, 0)  # starts as a copy
    batch = random_batch(jax.random.key(1))
    for step in range(3):
        new_state, _ = update(state, batch, jax.random.key(10 + step))
        expected = jax.tree.map(
            lambda t, q: (1 - tau) * t + tau * q, state.target_q_params, new_state.q_params
        )
        leaves_close(new_state.target_q_params, expected, rtol=0, atol=3e-8)
        # The test can tell the updated online Q from the stale one.
        stale = jax.tree.map(lambda t, q: (1 - tau) * t + tau * q, state.target_q_params, state.q_params)
        gap = max(
            float(jnp.max(jnp.abs(a - b)))
            for a, b in zip(jax.tree.leaves(stale), jax.tree.leaves(new_state.target_q_params))
        )
        assert gap > 3e-7, gap
        state = new_state


# --------------------------------------------------------------- entropy tuning


def test_alpha_moves_against_the_entropy_gap():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    batch = random_batch(jax.random.key(1))
    # A fresh policy (σ ≈ 1) has entropy ≈ 0.5 nats per dim: between −5 and 0.69 (= log 2, the max).
    below = state.replace(config=dataclasses.replace(SMALL, target_entropy_per_action_dim=-5.0))
    above = state.replace(config=dataclasses.replace(SMALL, target_entropy_per_action_dim=0.69))
    after_below, metrics = update(below, batch, jax.random.key(2))
    after_above, _ = update(above, batch, jax.random.key(2))
    assert float(metrics["entropy"]) > -5.0 * ACTION_DIM
    assert float(after_below.log_alpha) < float(state.log_alpha) < float(after_above.log_alpha)


def _bandit_entropy_after_training(target_per_dim: float) -> float:
    """1-D bandit (discount mask 0): reward −4(a − 0.3)²; returns the policy's mean
    sampled entropy over the last 250 of 2000 updates."""
    config = SACConfig(
        policy_hidden_sizes=(32,), q_hidden_sizes=(32, 32), alpha_lr=1e-2,
        target_entropy_per_action_dim=target_per_dim,
    )
    state = init_sac(jax.random.key(0), 1, 1, 1, config)
    block = 250

    def batch(rng):
        action = jax.random.uniform(rng, (128, 1), minval=-1.0, maxval=1.0)
        zeros = jnp.zeros((128, 1))
        return SACBatch(zeros, action, zeros, zeros, -4.0 * jnp.sum((action - 0.3) ** 2, -1), jnp.zeros(128))

    @jax.jit
    def train_block(state, rng):
        batch_rng, update_rng = jax.random.split(rng)
        return sac_update_block(state, jax.vmap(batch)(jax.random.split(batch_rng, block)), update_rng)

    for rng in jax.random.split(jax.random.key(1), 2000 // block):
        state, metrics = train_block(state, rng)
    return float(metrics["entropy"])


@pytest.mark.parametrize("target_per_dim", [-2.0, pytest.param(0.3, marks=pytest.mark.slow)])
def test_alpha_drives_entropy_to_target(target_per_dim):
    # The fresh policy's entropy is ≈ 0.5: one target below, one above it.
    entropy = _bandit_entropy_after_training(target_per_dim)
    assert abs(entropy - target_per_dim) < 0.25, (entropy, target_per_dim)


# ------------------------------------------------------------- vmap / scan


@pytest.mark.slow
def test_vmap_over_seeds_matches_separate_runs():
    seeds = jnp.arange(2)
    init = jax.jit(jax.vmap(lambda s: init_sac(jax.random.key(s), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)))
    states = init(seeds)
    batches = jax.vmap(random_batch, in_axes=(0, None, None))(
        jax.random.split(jax.random.key(100), 2), BATCH, True
    )
    rngs = jax.random.split(jax.random.key(200), 2)
    vmapped_states, vmapped_metrics = jax.jit(jax.vmap(sac_update))(states, batches, rngs)
    assert not np.allclose(vmapped_metrics["q_loss"][0], vmapped_metrics["q_loss"][1])
    for i in range(2):
        pick = lambda tree, i=i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
        single_state, single_metrics = update(pick(states), pick(batches), rngs[i])
        leaves_close(pick(vmapped_states), single_state, rtol=1e-5, atol=1e-6)
        leaves_close(pick(vmapped_metrics), single_metrics, rtol=1e-5, atol=1e-6)


def test_block_equals_sequential_updates_and_averages_metrics():
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    num_updates = 3
    batches = jax.vmap(random_batch)(jax.random.split(jax.random.key(1), num_updates))
    block_state, block_metrics = jax.jit(sac_update_block)(state, batches, jax.random.key(2))
    sequential = state
    metrics_per_update = []
    for i, rng in enumerate(jax.random.split(jax.random.key(2), num_updates)):
        sequential, metrics = update(sequential, jax.tree.map(lambda x, i=i: x[i], batches), rng)
        metrics_per_update.append(metrics)
    assert int(block_state.num_updates) == num_updates
    leaves_close(block_state, sequential, rtol=1e-5, atol=1e-6)
    mean_metrics = jax.tree.map(lambda *m: jnp.mean(jnp.stack(m)), *metrics_per_update)
    leaves_close(block_metrics, mean_metrics, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("changes", [dict(scan_unroll=2), dict(flat_optimizer_state=True)],
                         ids=["unroll_2", "flat_adam"])
def test_a_block_unrolled_or_on_flat_adam_states_equals_the_default_block(changes):
    """5 updates scanned 2 per loop iteration (with a remainder), or each network's Adam over
    one raveled vector: the same networks, alpha and metrics (float rounding: 1e-5 / 1e-6);
    the block's scan has the configured unroll, and the flat Adam states are [P] vectors."""
    config = dataclasses.replace(SMALL, **changes)
    reference_state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, SMALL)
    state = init_sac(jax.random.key(0), OBS_DIM, GOAL_DIM, ACTION_DIM, config)
    batches = jax.vmap(random_batch)(jax.random.split(jax.random.key(1), 5))
    reference, reference_metrics = jax.jit(sac_update_block)(reference_state, batches, jax.random.key(2))
    result, metrics = jax.jit(sac_update_block)(state, batches, jax.random.key(2))
    for name in ("policy_params", "q_params", "target_q_params", "log_alpha", "num_updates"):
        leaves_close(getattr(result, name), getattr(reference, name), rtol=1e-5, atol=1e-6)
    leaves_close(metrics, reference_metrics, rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(result.log_alpha), np.asarray(reference_state.log_alpha))  # it trained
    if config.flat_optimizer_state:  # two moment vectors [P] per network (and a step count), not the params' tree
        for opt_state, params in ((result.q_opt_state, result.q_params),
                                  (result.policy_opt_state, result.policy_params)):
            size = sum(x.size for x in jax.tree.leaves(params))
            assert sorted(leaf.shape for leaf in jax.tree.leaves(opt_state)) == [(), (size,), (size,)]
    scans = [eqn for eqn in jax.make_jaxpr(sac_update_block)(state, batches, jax.random.key(2)).eqns
             if eqn.primitive.name == "scan"]  # the block's loop over its updates, unrolled scan_unroll times
    assert [eqn.params["unroll"] for eqn in scans] == [config.scan_unroll]
    with pytest.raises(ValueError, match="scan_unroll=0"):
        SACConfig(scan_unroll=0)


# ------------------------------------------------------------------- learning

POINT_DIM, EPISODE_LENGTH = 2, 20


def point_step(state: jax.Array, action: jax.Array) -> jax.Array:
    """s' = clip(s + 0.1·a, −1, 1); [..., d] -> [..., d]."""
    return jnp.clip(state + 0.1 * action, -1.0, 1.0)


def random_policy_replay(rng, num_episodes: int) -> SACBatch:
    """[num_episodes · 20] transitions of uniform random actions, one goal per episode."""
    start_rng, goal_rng, action_rng = jax.random.split(rng, 3)
    start = jax.random.uniform(start_rng, (num_episodes, POINT_DIM), minval=-1, maxval=1)
    goal = jax.random.uniform(goal_rng, (num_episodes, POINT_DIM), minval=-1, maxval=1)
    actions = jax.random.uniform(action_rng, (EPISODE_LENGTH, num_episodes, POINT_DIM), minval=-1, maxval=1)

    def step(state, action):
        next_state = point_step(state, action)
        return next_state, (state, next_state)

    _, (states, next_states) = jax.lax.scan(step, start, actions)
    flat = lambda x: x.reshape(-1, POINT_DIM)
    goals = flat(jnp.broadcast_to(goal, states.shape))
    next_states = flat(next_states)
    return SACBatch(flat(states), flat(actions), next_states, goals, -jnp.linalg.norm(goals - next_states, axis=-1))


def final_distance(rng, act) -> float:
    """Mean ‖g − s_20‖ over 512 random (start, goal) pairs; act(state, goal, rng) -> action."""
    start_rng, goal_rng, action_rng = jax.random.split(rng, 3)
    state = jax.random.uniform(start_rng, (512, POINT_DIM), minval=-1, maxval=1)
    goal = jax.random.uniform(goal_rng, (512, POINT_DIM), minval=-1, maxval=1)
    final, _ = jax.lax.scan(
        lambda s, key: (point_step(s, act(s, goal, key)), None), state,
        jax.random.split(action_rng, EPISODE_LENGTH),
    )
    return float(jnp.mean(jnp.linalg.norm(goal - final, axis=-1)))


@pytest.mark.slow
def test_sac_learns_point_goal_reaching():
    """Paper hyper-parameters (γ 0.99, τ 1e-3, lr 1e-3), 64-64 nets, batch 256, 3000
    updates on 10k random-policy transitions. Measured on CPU: learned ≈ 0.013–0.037
    over 5 seeds, random ≈ 1.01."""
    config = SACConfig(policy_hidden_sizes=(64, 64), q_hidden_sizes=(64, 64))
    replay = random_policy_replay(jax.random.key(0), 500)
    replay_size = replay.reward.shape[0]
    state = init_sac(jax.random.key(1), POINT_DIM, POINT_DIM, POINT_DIM, config)
    block = 500

    @jax.jit
    def train_block(state, rng):
        index_rng, update_rng = jax.random.split(rng)
        indices = jax.random.randint(index_rng, (block, 256), 0, replay_size)
        return sac_update_block(state, jax.tree.map(lambda x: x[indices], replay), update_rng)

    for rng in jax.random.split(jax.random.key(2), 3000 // block):
        state, _ = train_block(state, rng)

    eval_rng = jax.random.key(3)
    learned = final_distance(
        eval_rng, lambda s, g, key: policy_action(state.policy_params, s, g, None, True, config)
    )
    random = final_distance(
        eval_rng, lambda s, g, key: jax.random.uniform(key, s.shape, minval=-1, maxval=1)
    )
    print(f"final distance: learned {learned:.4f}, random {random:.4f}")
    assert random > 0.8, random
    assert learned < 0.5 * random and learned < 0.15, (learned, random)


def test_the_networks_own_precision_reaches_every_matrix_product_and_none_keeps_the_process_one():
    """SACConfig.network_precision sets the precision of every dot in the update (the HLO
    says so; a CPU computes float32 whatever it says, so there the result is the same)."""
    small = SACConfig(policy_hidden_sizes=(8,), q_hidden_sizes=(8,))
    batch = (jnp.ones((4, 3)), jnp.zeros((4, 2)), jnp.ones((4, 3)), jnp.ones((4, 3)), jnp.ones(4))
    results = {}
    for precision, expected in ((None, "HIGHEST"), ("tensorfloat32", "HIGH"), ("default", "DEFAULT")):
        config = dataclasses.replace(small, network_precision=precision)
        state = init_sac(jax.random.PRNGKey(0), 3, 3, 2, config)
        with jax.default_matmul_precision("highest"):
            lowered = jax.jit(sac_update).lower(state, batch, jax.random.PRNGKey(1))
            text = lowered.as_text()
            results[precision] = jax.device_get(lowered.compile()(state, batch, jax.random.PRNGKey(1))[0].q_params)
        seen = set(re.findall(r"precision = \[(\w+), \w+\]", text))
        assert seen == {expected}, (precision, seen)
    if jax.default_backend() == "cpu":
        for precision in ("tensorfloat32", "default"):
            jax.tree.map(np.testing.assert_array_equal, results[precision], results[None])
    with pytest.raises(ValueError, match="network_precision='tf32'"):
        SACConfig(network_precision="tf32")
