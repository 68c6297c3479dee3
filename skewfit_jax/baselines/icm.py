"""ICM (Pathak et al. 2017): curiosity as the error of a forward model in a learned feature space.

    φ = feature(z)                       an MLP of the latent, [F]
    â = inverse(φ(z), φ(z′))             trained to the action taken (a regression on tanh
                                         actions: the actions here are continuous)
    φ̂′ = forward(φ(z), a)
    L_F = ½ ‖φ̂′ − φ(z′)‖²  (summed over features),   L_I = mean over action dims (â − a)²
    loss = (1 − β) L_I + β L_F,  β = forward_weight (0.2, the original's FORWARD_LOSS_WT)
    intrinsic reward  η · L_F = η/2 ‖φ̂′ − φ(z′)‖²,   η = eta (the original code: 0.01)

The gradient of both losses reaches φ, as in the original code. The networks are trained on
the RL batches (one Adam step per SAC update, on that update's batch) and the reward each SAC
update sees is computed with the networks as they were at the start of its block of updates.

Shapes: B batch, Z latent dim, A action dim, F feature dim.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from skewfit_jax._validate import check_float, check_int
from skewfit_jax.method import Method, stream_key


@dataclasses.dataclass(frozen=True)
class ICMConfig:
    """feature_dim F and hidden width (the original: 288 conv features, 256 hidden units; here
    the input is a 16-d latent, so F = 32, chosen); eta η; forward_weight β.

    learning_rate: 1e-4, the step size the original ran with. Its constants.py calls
    PREDICTION_LR_SCALE 10 the predictor's learning-rate scale, but a3c.py multiplies the
    predictor's LOSS by it (and by 20) and updates the predictor with the policy's Adam at
    LEARNING_RATE 1e-4, after clipping the predictor's gradient to global norm 40; Adam's step
    does not depend on the loss's scale, so the step size stays about 1e-4. 1e-3 (1e-4 × 10,
    the constant as its comment describes it) is the alternative: ICMConfig(learning_rate=1e-3).
    The clipping is left out here."""

    feature_dim: int = 32
    hidden: int = 256
    eta: float = 0.01
    forward_weight: float = 0.2
    learning_rate: float = 1e-4

    def __post_init__(self):
        check_int("ICMConfig", "feature_dim", self.feature_dim)
        check_int("ICMConfig", "hidden", self.hidden)
        check_float("ICMConfig", "eta", self.eta, 0.0, low_open=True)
        check_float("ICMConfig", "forward_weight", self.forward_weight, 0.0, 1.0)
        check_float("ICMConfig", "learning_rate", self.learning_rate, 0.0, low_open=True)


class ICMNetworks(nn.Module):
    """(z [B, Z], action [B, A], z_next [B, Z]) -> (predicted action [B, A], predicted φ(z′) [B, F],
    φ(z′) [B, F])."""

    feature_dim: int
    hidden: int
    action_dim: int

    def setup(self):
        self.feature = nn.Sequential([nn.Dense(self.hidden), nn.relu, nn.Dense(self.feature_dim)])
        self.inverse = nn.Sequential([nn.Dense(self.hidden), nn.relu, nn.Dense(self.action_dim), nn.tanh])
        self.forward = nn.Sequential([nn.Dense(self.hidden), nn.relu, nn.Dense(self.feature_dim)])

    def __call__(self, z, action, z_next):
        features, next_features = self.feature(z), self.feature(z_next)
        predicted_action = self.inverse(jnp.concatenate([features, next_features], axis=-1))
        predicted_next = self.forward(jnp.concatenate([features, action], axis=-1))
        return predicted_action, predicted_next, next_features


@struct.dataclass
class ICMState:
    params: Any
    opt_state: Any
    config: ICMConfig = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)


def _networks(config: ICMConfig, action_dim: int) -> ICMNetworks:
    return ICMNetworks(feature_dim=config.feature_dim, hidden=config.hidden, action_dim=action_dim)


def init_icm(rng, latent_dim: int, action_dim: int, config: ICMConfig) -> ICMState:
    z, action = jnp.zeros((1, latent_dim), jnp.float32), jnp.zeros((1, action_dim), jnp.float32)
    params = _networks(config, action_dim).init(rng, z, action, z)
    return ICMState(params=params, opt_state=optax.adam(config.learning_rate).init(params), config=config,
                    action_dim=action_dim)


def icm_errors(state: ICMState, params, z, action, z_next) -> tuple[jax.Array, jax.Array]:
    """(forward error L_F [B], inverse error L_I [B]) of each transition."""
    predicted_action, predicted_next, next_features = _networks(state.config, state.action_dim).apply(
        params, z, action, z_next)
    forward_error = 0.5 * jnp.sum(jnp.square(predicted_next - next_features), axis=-1)
    inverse_error = jnp.mean(jnp.square(predicted_action - action), axis=-1)
    return forward_error, inverse_error


def intrinsic_reward(state: ICMState, z, action, z_next) -> jax.Array:
    """η/2 ‖f(φ(z), a) − φ(z′)‖² [B], with no gradient."""
    return jax.lax.stop_gradient(state.config.eta * icm_errors(state, state.params, z, action, z_next)[0])


def icm_update(state: ICMState, z, action, z_next) -> tuple[ICMState, dict]:
    """One Adam step on (1 − β) L_I + β L_F over the batch; metrics of []."""
    beta = state.config.forward_weight

    def loss_fn(params):
        forward_error, inverse_error = icm_errors(state, params, z, action, z_next)
        forward_loss, inverse_loss = jnp.mean(forward_error), jnp.mean(inverse_error)
        return (1.0 - beta) * inverse_loss + beta * forward_loss, (forward_loss, inverse_loss)

    (_, (forward_loss, inverse_loss)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = optax.adam(state.config.learning_rate).update(grads, state.opt_state, state.params)
    state = state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state)
    return state, {"icm_forward_loss": forward_loss, "icm_inverse_loss": inverse_loss}


# ----------------------------------------------------------------------------- the method (`skewfit_jax.method`)


def init_state(spec, model_state, rng) -> dict:
    """{"icm": the run's ICMState}."""
    return {"icm": init_icm(stream_key(rng, 1), spec.model.latent_dim, spec.replay_config.action_dim, spec.config.icm)}


def bonus(spec, run):
    """(state, batches) -> η/2 ‖f(φ(z), a) − φ(z′)‖² [k, B] with the ICM models as the block finds them."""
    return lambda state, batches: intrinsic_reward(state["icm"], batches.z_obs, batches.action, batches.z_next)


def train_on_block(spec, run, state: dict, batches, rng) -> tuple[dict, dict]:
    """One ICM step per batch of the block; metrics: their means."""
    icm_state, metrics = jax.lax.scan(lambda s, b: icm_update(s, *b), state["icm"],
                                      (batches.z_obs, batches.action, batches.z_next))
    return {**state, "icm": icm_state}, {name: jnp.mean(value) for name, value in metrics.items()}


METHOD = Method(name="icm", init_state=init_state, bonus=bonus,
                train_on_block=train_on_block)  # LearnerConfig(exploration_bonus="icm")
