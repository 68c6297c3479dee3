"""DISCERN's learned goal-achievement reward (Warde-Farley et al. 2019), on latents.

    ξ(z) = e(z) / ‖e(z)‖              an MLP embedding, L2-normalised  [D]
    classifier: softmax over β ξ(z_T)·ξ(g_k), k = 0 … K, of an episode's final latent z_T
                against its own goal g_0 and K decoys g_1 … g_K drawn from the goal buffer
                (one draw of K decoys per step, shared by its pairs)
    loss        −log softmax(…)_0  (mean over the batch)
    reward      r(z′, g) = max(0, ξ(z′)·ξ(g)) ∈ [0, 1],  1 at z′ = g

The reward replaces the latent distance of the relabelled transitions (z′ its next latent, g
its goal, whatever the relabelling chose). reward_steps="final" (default): on the transitions
into an episode's last frame only, 0 on the others, as DISCERN rewards an episode's final step
(Warde-Farley et al. 2019: r_T = max(0, ξ(s_T)·ξ(g)), no reward before T); reward_steps="every":
on every transition, as the latent distance is. The embedding trains on (final latent,
rollout goal) pairs of stored episodes, one Adam step per SAC update; the rewards of a block
of SAC updates come from the embedding as it was at the block's start.

Shapes: B batch, K decoys, Z latent dim, D embedding dim.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from skewfit_jax import replay as replay_lib
from skewfit_jax._validate import check_choice, check_float, check_int
from skewfit_jax.baselines import diverse_goals
from skewfit_jax.method import Method, stream_key

REWARD_STEPS: tuple[str, ...] = ("final", "every")


@dataclasses.dataclass(frozen=True)
class DiscernConfig:
    """embedding_dim D and hidden width (32, 256), decoys K (31), learning_rate (3e-4, SAC's),
    batch (256 pairs per embedding step): chosen here for 16-d latents, the DISCERN paper's
    embedding being a head on its policy's conv torso. inverse_temperature β = 32 = K + 1:
    NOT checked against the DISCERN paper (no copy of it was at hand); K + 1 is the value a
    reimplementation uses. reward_steps: "final" (the DISCERN paper: the final step only) or
    "every" (module docstring)."""

    embedding_dim: int = 32
    hidden: int = 256
    decoys: int = 31
    inverse_temperature: float = 32.0
    learning_rate: float = 3e-4
    batch: int = 256
    reward_steps: str = "final"

    def __post_init__(self):
        for name in ("embedding_dim", "hidden", "decoys", "batch"):
            check_int("DiscernConfig", name, getattr(self, name))
        check_choice("DiscernConfig", "reward_steps", self.reward_steps, REWARD_STEPS)
        check_float("DiscernConfig", "inverse_temperature", self.inverse_temperature, 0.0, low_open=True)
        check_float("DiscernConfig", "learning_rate", self.learning_rate, 0.0, low_open=True)


class Embedding(nn.Module):
    """z [..., Z] -> ξ(z) [..., D], unit norm (0 where e(z) = 0: the zero latent of a fresh
    network, whose ‖e‖ would have a NaN gradient; here the gradient is finite)."""

    embedding_dim: int
    hidden: int

    @nn.compact
    def __call__(self, z):
        e = nn.Dense(self.embedding_dim)(nn.relu(nn.Dense(self.hidden)(z)))
        return e * jax.lax.rsqrt(jnp.maximum(jnp.sum(jnp.square(e), axis=-1, keepdims=True), 1e-24))


@struct.dataclass
class DiscernState:
    params: Any
    opt_state: Any
    config: DiscernConfig = struct.field(pytree_node=False)


def _embedding(config: DiscernConfig) -> Embedding:
    return Embedding(embedding_dim=config.embedding_dim, hidden=config.hidden)


def init_discern(rng, latent_dim: int, config: DiscernConfig) -> DiscernState:
    params = _embedding(config).init(rng, jnp.zeros((1, latent_dim), jnp.float32))
    return DiscernState(params=params, opt_state=optax.adam(config.learning_rate).init(params), config=config)


def discern_reward(state: DiscernState, z_next, z_goal) -> jax.Array:
    """max(0, ξ(z′)·ξ(g)) [B] in [0, 1], with no gradient."""
    embed = _embedding(state.config).apply
    similarity = jnp.sum(embed(state.params, z_next) * embed(state.params, z_goal), axis=-1)
    return jax.lax.stop_gradient(jnp.clip(similarity, 0.0, 1.0))


def discern_loss(config: DiscernConfig, params, z_final, goals, decoys) -> tuple[jax.Array, jax.Array]:
    """(softmax cross-entropy [] of the true goal among 1 + K, accuracy []): z_final [B, Z],
    goals [B, Z], decoys [K, Z] (the same K for every pair of the step)."""
    embed = _embedding(config).apply
    final = embed(params, z_final)  # [B, D]
    true_logit = jnp.sum(final * embed(params, goals), axis=-1, keepdims=True)  # [B, 1]
    logits = config.inverse_temperature * jnp.concatenate([true_logit, final @ embed(params, decoys).T], axis=-1)
    loss = jnp.mean(-jax.nn.log_softmax(logits, axis=-1)[:, 0])
    return loss, jnp.mean((jnp.argmax(logits, axis=-1) == 0).astype(jnp.float32))


def discern_update(state: DiscernState, z_final, goals, decoys) -> tuple[DiscernState, dict]:
    """One Adam step on `discern_loss`; metrics of []."""
    (loss, accuracy), grads = jax.value_and_grad(
        lambda params: discern_loss(state.config, params, z_final, goals, decoys), has_aux=True)(state.params)
    updates, opt_state = optax.adam(state.config.learning_rate).update(grads, state.opt_state, state.params)
    return (state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state),
            {"discern_loss": loss, "discern_accuracy": accuracy})


# ----------------------------------------------------------------------------- the method (`skewfit_jax.method`)
#
# DISCERN's reward with its decoys from DISCERN's goal buffer (`diverse_goals.METHOD`, whose
# state entry "goal_buffer" this method reads): LearnerConfig(reward="discern",
# goal_source="diverse_buffer").


def init_state(spec, model_state, rng) -> dict:
    """{"discern": the run's DiscernState}."""
    return {"discern": init_discern(stream_key(rng, 2), spec.model.latent_dim, spec.config.discern)}


def base_reward(spec, run):
    """(state, batches) -> [...]: max(0, ξ(z′)·ξ(g)) on the transitions into an episode's last
    frame and 0 on the others (discern.reward_steps="final", the DISCERN paper), or on every
    transition (reward_steps="every")."""
    every = spec.config.discern.reward_steps == "every"

    def reward(state, batches):
        learned = discern_reward(state["discern"], batches.z_next, batches.z_goal)
        return learned if every else jnp.where(batches.next_is_final, learned, 0.0)

    return reward


def discern_pairs(spec, run, goal_buffer, rng):
    """(final latents [b, Z], their episodes' goals [b, Z], decoys [K, Z]) for one embedding step:
    b stored transitions drawn uniformly, the last frame of each one's episode, and K decoys
    from the goal buffer."""
    settings, buffer = spec.config.discern, run.replay
    slot_key, decoy_key = jax.random.split(rng)
    rows, envs = replay_lib.sample_transition_slots(buffer, slot_key, settings.batch)
    final_rows = (rows + replay_lib.episode_end_offsets(buffer, rows, envs)) % buffer.capacity_per_env
    decoys, _ = diverse_goals.sample_goals(goal_buffer, decoy_key, settings.decoys)
    return buffer.latents[final_rows, envs], replay_lib.rollout_goal_latents(buffer, rows, envs), decoys


def train_on_block(spec, run, state: dict, batches, rng) -> tuple[dict, dict]:
    """The embedding one step per batch of the block, on pairs of its own (`discern_pairs`;
    run: the replay buffer they come from); metrics: their means."""
    def step(discern_state, key):
        return discern_update(discern_state, *discern_pairs(spec, run, state["goal_buffer"], key))

    discern_state, metrics = jax.lax.scan(step, state["discern"], jax.random.split(rng, batches.reward.shape[0]))
    return {**state, "discern": discern_state}, {name: jnp.mean(value) for name, value in metrics.items()}


def validate(config) -> None:
    if config.goal_source != "diverse_buffer":
        raise ValueError(f"LearnerConfig.reward='discern' needs goal_source='diverse_buffer' (its decoys are the "
                         f"goal buffer's entries), got goal_source={config.goal_source!r}")


METHOD = Method(name="discern", init_state=init_state, base_reward=base_reward, train_on_block=train_on_block,
                validate=validate)
