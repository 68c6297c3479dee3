"""Soft actor-critic for goal-conditioned RL in latent space (docs/settings.md, 'SAC', paper E.7).

Twin soft Q-learning with a tanh-Gaussian policy and automatic entropy tuning, as
used by RIG / Skew-Fit (rlkit's SACTrainer, "twin SAC"):

    a', log π(a'|s',g)  ~ π(·|s',g)                           (next_obs, goal)
    y       = r + γ · m · ( min_i Q̄_i(s',g,a')  − α · log π(a'|s',g) )
                                  (the −α·log π term only with soft_target_entropy)
    L_Q     = Σ_i mean_B (Q_i(s,g,a) − sg[y])²
    ã, log π(ã|s,g) ~ π(·|s,g)
    L_π     = mean_B ( α · log π(ã|s,g) − min_i Q_i(s,g,ã) )
    L_α     = − log α · mean_B sg[ log π(ã|s,g) + H_target ],   H_target = −|A|
    Q̄      ← (1 − τ) · Q̄ + τ · Q       (after the Q step, every update)

γ is `SACConfig.discount`, m the per-transition discount mask of the batch (1 when
absent: the environments never terminate). All three losses are evaluated at the
parameters held at the start of the update and the three Adam steps are applied
together (as in rlkit's SACTrainer, which computes every loss before stepping any
optimiser); the policy and alpha losses share one sample ã. Here the three are one:
the parameters of the policy, the twin Q and log α are one raveled vector
(`SACState.params`, segments in `SACLayout`), the update takes one backward pass of
L_Q + L_π + L_α (`joint_loss`: each loss differentiates only its own segment, the
others held by stop_gradient, so the gradients are the three separate ones) and one Adam
step over the vector, each segment at its own learning rate (`learning_rates`); the
Polyak step is one operation over the raveled target. A block of k updates draws the
noise of its samples before its loop (`sac_update_block`).

Networks take the observation and the goal as SEPARATE arrays and concatenate them
internally (policy: concat(obs, goal); Q: concat(obs, goal, action)), so callers
never build the concatenation themselves and the goal can be relabelled without
touching obs. Initialisation follows rlkit: hidden kernels uniform(±1/sqrt(fan_in)),
hidden biases 0.1, output layers uniform(±1e-3) for the policy and (±3e-3) for Q.

Shapes (B batch, O obs dim, G goal dim, A action dim, k updates per block):
    SACBatch.obs, next_obs   [B, O] float
    SACBatch.goal            [B, G] float
    SACBatch.action          [B, A] float in [-1, 1]
    SACBatch.reward          [B] float
    SACBatch.discount_mask   [B] float (optional; None = never terminates)
    block of batches         every field with a leading [k] axis
    policy mean / log_std    [..., A]
    twin Q values            [..., 2]

Everything is a pure function of pytrees: `jax.jit` and `jax.vmap` over a leading
seed axis of (state, batch, rng) work unchanged. The `SACConfig` rides in the state
as static (non-pytree) data, so `sac_update(state, batch, rng)` needs no other
argument and the same config is shared by every vmapped seed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from skewfit_jax._validate import check_bool, check_float, check_int, check_sizes
from skewfit_jax.runtime import MATMUL_PRECISIONS

LOG_2PI = math.log(2.0 * math.pi)
NETWORK_PRECISIONS = MATMUL_PRECISIONS  # the process-wide choices (runtime.configure_jax)
LOG_2 = math.log(2.0)

Params = Any
Metrics = dict[str, jax.Array]


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC hyper-parameters; defaults are the paper's (docs/settings.md, 'SAC').

    Fields:
      policy_hidden_sizes, q_hidden_sizes: ReLU MLP widths (400, 300).
      discount: γ in [0, 1], 0.99.
      tau: Polyak rate in (0, 1] applied after every update, 1e-3.
      policy_lr, q_lr, alpha_lr: Adam learning rates > 0, 1e-3 each.
      target_entropy_per_action_dim: H_target = this × |A|; −1 gives the usual −|A|.
      initial_log_alpha: log α at initialisation, 0.0 (α = 1, as in rlkit).
      log_std_min, log_std_max: clamp of the policy's log-std, [−20, 2].
      soft_target_entropy: include −α·log π(a'|s') in the TD target (True; the
        release added it a week after the paper's code drop).
      network_precision: the matmul precision of the policy's and the Q networks' layers
        (acting and training), one of NETWORK_PRECISIONS; None (default): the process's
        (`runtime.configure_jax`, "highest" in the experiments). "tensorfloat32" lets an
        NVIDIA GPU run SAC alone in TF32; a CPU computes float32 whatever it says.
      scan_unroll: `unroll` of the `lax.scan` over a block's updates (`sac_update_block`):
        updates traced one after another per loop iteration (1: one; the same numbers).
    """

    policy_hidden_sizes: tuple[int, ...] = (400, 300)
    q_hidden_sizes: tuple[int, ...] = (400, 300)
    discount: float = 0.99
    tau: float = 1e-3
    policy_lr: float = 1e-3
    q_lr: float = 1e-3
    alpha_lr: float = 1e-3
    target_entropy_per_action_dim: float = -1.0
    initial_log_alpha: float = 0.0
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    soft_target_entropy: bool = True
    network_precision: str | None = None
    scan_unroll: int = 1

    def __post_init__(self):
        owner = "SACConfig"
        check_int(owner, "scan_unroll", self.scan_unroll)
        check_sizes(owner, "policy_hidden_sizes", self.policy_hidden_sizes)
        check_sizes(owner, "q_hidden_sizes", self.q_hidden_sizes)
        check_float(owner, "discount", self.discount, 0.0, 1.0)
        check_float(owner, "tau", self.tau, 0.0, 1.0, low_open=True)
        for name in ("policy_lr", "q_lr", "alpha_lr"):
            check_float(owner, name, getattr(self, name), 0.0, low_open=True)
        for name in ("target_entropy_per_action_dim", "initial_log_alpha", "log_std_min"):
            check_float(owner, name, getattr(self, name))
        check_float(owner, "log_std_max", self.log_std_max, self.log_std_min, low_open=True)
        check_bool(owner, "soft_target_entropy", self.soft_target_entropy)
        if self.network_precision is not None and self.network_precision not in NETWORK_PRECISIONS:
            raise ValueError(f"SACConfig.network_precision={self.network_precision!r}: allowed None or one of "
                             f"{NETWORK_PRECISIONS}")


# ------------------------------------------------------------------- state, batch


@dataclasses.dataclass(frozen=True)
class FlatLayout:
    """Where each leaf of a parameter pytree lies in its raveled vector: `ravel(tree)` ->
    [size], `unravel(flat [..., size])` -> the tree with leaves [..., *shape] (leading axes
    kept: a vector of runs [A, S, size] unravels to leaves [A, S, *shape]). Static data."""

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]

    @classmethod
    def of(cls, tree) -> FlatLayout:
        leaves, treedef = jax.tree.flatten(tree)
        return cls(treedef=treedef, shapes=tuple(tuple(int(d) for d in leaf.shape) for leaf in leaves))

    @property
    def size(self) -> int:
        return sum(math.prod(shape) for shape in self.shapes)

    def ravel(self, tree) -> jax.Array:
        return jnp.concatenate([jnp.ravel(leaf).astype(jnp.float32) for leaf in jax.tree.leaves(tree)])

    def unravel(self, flat: jax.Array):
        leaves, offset = [], 0
        for shape in self.shapes:
            size = math.prod(shape)
            leaves.append(flat[..., offset:offset + size].reshape(flat.shape[:-1] + shape))
            offset += size
        return jax.tree.unflatten(self.treedef, leaves)


@dataclasses.dataclass(frozen=True)
class SACLayout:
    """The segments of `SACState.params` [P]: the policy's parameters, then the twin Q's,
    then log α (P = policy.size + q.size + 1). Static data."""

    policy: FlatLayout
    q: FlatLayout

    @classmethod
    def of(cls, policy_params, q_params) -> SACLayout:
        return cls(policy=FlatLayout.of(policy_params), q=FlatLayout.of(q_params))

    @property
    def size(self) -> int:
        return self.policy.size + self.q.size + 1

    def ravel(self, policy_params, q_params, log_alpha) -> jax.Array:
        return jnp.concatenate([self.policy.ravel(policy_params), self.q.ravel(q_params),
                                jnp.reshape(log_alpha, (1,)).astype(jnp.float32)])

    def policy_segment(self, params: jax.Array) -> jax.Array:
        return params[..., :self.policy.size]

    def q_segment(self, params: jax.Array) -> jax.Array:
        return params[..., self.policy.size:self.policy.size + self.q.size]

    def log_alpha_of(self, params: jax.Array) -> jax.Array:
        return params[..., -1]

    def unravel(self, params: jax.Array):
        """[..., P] -> (policy params, Q params, log α [...])."""
        return (self.policy.unravel(self.policy_segment(params)), self.q.unravel(self.q_segment(params)),
                self.log_alpha_of(params))


@struct.dataclass
class SACState:
    """Everything SAC updates. Leaves may carry leading [seeds] (or [A, S]) axes under vmap.

    params: [P] float32, the policy's parameters, the twin Q's and log α raveled into one
      vector (`layout`: SACLayout), so one Adam step and one backward pass cover all three.
    target_q: [Q] float32, the target twin Q raveled as params' Q segment.
    adam: optax ScaleByAdamState over params (count [], mu [P], nu [P]).
    num_updates: [] int32, gradient updates applied so far.
    config: static SACConfig; layout: static SACLayout (part of the tree structure).
    The flax variable dicts are `policy_params`, `q_params`, `target_q_params` and the
    temperature `log_alpha` (views of params; `with_params` replaces them).
    """

    params: jax.Array
    target_q: jax.Array
    adam: optax.OptState
    num_updates: jax.Array
    config: SACConfig = struct.field(pytree_node=False)
    layout: SACLayout = struct.field(pytree_node=False)

    @property
    def policy_params(self) -> Params:
        return self.layout.policy.unravel(self.layout.policy_segment(self.params))

    @property
    def q_params(self) -> Params:
        return self.layout.q.unravel(self.layout.q_segment(self.params))

    @property
    def target_q_params(self) -> Params:
        return self.layout.q.unravel(self.target_q)

    @property
    def log_alpha(self) -> jax.Array:
        return self.layout.log_alpha_of(self.params)

    def with_params(self, policy_params=None, q_params=None, log_alpha=None, target_q_params=None) -> SACState:
        """The state with the given parts of its parameters replaced (the others kept)."""
        policy, q, alpha = self.layout.unravel(self.params)
        params = self.layout.ravel(policy if policy_params is None else policy_params, q if q_params is None else
                                   q_params, alpha if log_alpha is None else log_alpha)
        target = self.target_q if target_q_params is None else self.layout.q.ravel(target_q_params)
        return self.replace(params=params, target_q=target)


class SACBatch(NamedTuple):
    """One minibatch of transitions; shapes in the module docstring.

    A plain tuple (obs, action, next_obs, goal, reward[, discount_mask]) is accepted
    wherever an SACBatch is. discount_mask=None means no termination (mask of ones).
    """

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    goal: jax.Array
    reward: jax.Array
    discount_mask: jax.Array | None = None


def _as_batch(batch) -> SACBatch:
    if isinstance(batch, SACBatch):
        return batch
    if not isinstance(batch, tuple) or len(batch) not in (5, 6):
        raise ValueError(
            "batch must be an SACBatch or a tuple (obs, action, next_obs, goal, reward"
            f"[, discount_mask]) of 5 or 6 arrays; got {type(batch).__name__}"
            f" of length {len(batch) if isinstance(batch, tuple) else 'n/a'}"
        )
    return SACBatch(*batch)


# ----------------------------------------------------------------------- networks


def _hidden_dense(features: int, name: str | None = None, precision: str | None = None) -> nn.Dense:
    return nn.Dense(
        features,
        name=name,
        precision=precision,
        kernel_init=nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform"),
        bias_init=nn.initializers.constant(0.1),
    )


def _output_dense(features: int, limit: float, name: str, precision: str | None = None) -> nn.Dense:
    def uniform_init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -limit, limit)

    return nn.Dense(features, kernel_init=uniform_init, bias_init=uniform_init, name=name, precision=precision)


class TanhGaussianPolicy(nn.Module):
    """(obs [..., O], goal [..., G]) -> (mean [..., A], log_std [..., A] clamped)."""

    hidden_sizes: tuple[int, ...]
    action_dim: int
    log_std_min: float
    log_std_max: float
    precision: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
        hidden = jnp.concatenate([obs, goal], axis=-1)
        for width in self.hidden_sizes:
            hidden = nn.relu(_hidden_dense(width, precision=self.precision)(hidden))
        mean = _output_dense(self.action_dim, 1e-3, "mean", self.precision)(hidden)
        log_std = _output_dense(self.action_dim, 1e-3, "log_std", self.precision)(hidden)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class QNetwork(nn.Module):
    """(obs [..., O], goal [..., G], action [..., A]) -> one Q value [...]."""

    hidden_sizes: tuple[int, ...]
    precision: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, goal: jax.Array, action: jax.Array) -> jax.Array:
        hidden = jnp.concatenate([obs, goal, action], axis=-1)
        for layer, width in enumerate(self.hidden_sizes):
            hidden = nn.relu(_hidden_dense(width, name=f"hidden{layer}", precision=self.precision)(hidden))
        return _output_dense(1, 3e-3, "out", self.precision)(hidden)[..., 0]


class TwinQNetwork(nn.Module):
    """(obs [..., O], goal [..., G], action [..., A]) -> Q values [..., 2].

    The twins are one `QNetwork` vmapped over a leading twin axis of its parameters
    (params["twins"][layer]["kernel"] is [2, fan_in, width]): each layer of both twins
    is one matrix product (the first a single product with the twins' kernels side by
    side, the others batched over the twin axis), not two.
    """

    hidden_sizes: tuple[int, ...]
    precision: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, goal: jax.Array, action: jax.Array) -> jax.Array:
        twins = nn.vmap(QNetwork, variable_axes={"params": 0}, split_rngs={"params": True},
                        in_axes=None, out_axes=-1, axis_size=2)
        return twins(self.hidden_sizes, self.precision, name="twins")(obs, goal, action)


def make_policy_network(config: SACConfig, action_dim: int) -> TanhGaussianPolicy:
    return TanhGaussianPolicy(
        config.policy_hidden_sizes, action_dim, config.log_std_min, config.log_std_max, config.network_precision
    )


def make_q_network(config: SACConfig) -> TwinQNetwork:
    return TwinQNetwork(config.q_hidden_sizes, config.network_precision)


def _action_dim_of(policy_params: Params) -> int:
    """|A|, read from the width of the policy's mean layer."""
    return policy_params["params"]["mean"]["bias"].shape[-1]


# ----------------------------------------------------------- tanh-Gaussian algebra


def tanh_log_det_jacobian(pre_tanh: jax.Array) -> jax.Array:
    """log |d tanh(u)/du| = log(1 − tanh(u)²) = 2·(log 2 − u − softplus(−2u)), per dim.

    Exact and finite for every finite u (the naive log(1 − tanh²) is −inf once
    tanh(u) rounds to ±1, around |u| > 9 in float32).
    """
    return 2.0 * (LOG_2 - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))


def tanh_gaussian_log_prob(pre_tanh: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log π(tanh(u)) for u ~ N(mean, exp(log_std)²): [..., A] -> [...].

    Change of variables: log N(u; mean, σ) − Σ_d log(1 − tanh(u_d)²). Takes the
    pre-tanh value u so actions at ±1 never need atanh.
    """
    normalised = (pre_tanh - mean) * jnp.exp(-log_std)
    gaussian = -0.5 * (jnp.square(normalised) + LOG_2PI) - log_std
    return jnp.sum(gaussian - tanh_log_det_jacobian(pre_tanh), axis=-1)


def tanh_gaussian_sample(
    rng: jax.Array, mean: jax.Array, log_std: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample: (action [..., A] in (−1, 1), log π(action) [...])."""
    pre_tanh = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype)
    return jnp.tanh(pre_tanh), tanh_gaussian_log_prob(pre_tanh, mean, log_std)


def policy_action(
    params: Params,
    obs: jax.Array,
    goal: jax.Array,
    rng: jax.Array | None,
    deterministic: bool,
    config: SACConfig,
) -> jax.Array:
    """Action [..., A] for obs [..., O] and goal [..., G].

    deterministic=True returns tanh(mean) (rng is ignored and may be None);
    otherwise a sample of the tanh-Gaussian. `deterministic` is a Python bool (mark
    it static under jit). `config` supplies the architecture and the log-std clamp
    that the params alone do not determine: pass the SACState's `config`.
    """
    mean, log_std = make_policy_network(config, _action_dim_of(params)).apply(params, obs, goal)
    if deterministic:
        return jnp.tanh(mean)
    if rng is None:
        raise ValueError("policy_action(deterministic=False) needs an rng key; got None")
    action, _ = tanh_gaussian_sample(rng, mean, log_std)
    return action


# -------------------------------------------------------------------------- losses


def soft_td_target(
    reward: jax.Array,
    discount_mask: jax.Array | None,
    next_q_min: jax.Array,
    next_log_prob: jax.Array,
    alpha: jax.Array,
    discount: float,
    soft_target_entropy: bool,
) -> jax.Array:
    """y = r + γ·m·(min Q̄(s', a') − [α·log π(a'|s')]): all arrays [B] -> [B]."""
    next_value = next_q_min - alpha * next_log_prob if soft_target_entropy else next_q_min
    mask = 1.0 if discount_mask is None else discount_mask
    return reward + discount * mask * next_value


def tanh_gaussian_from_noise(noise: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The reparameterised sample of `tanh_gaussian_sample` from its standard-normal noise
    [..., A]: (action [..., A], log π(action) [...])."""
    pre_tanh = mean + jnp.exp(log_std) * noise
    return jnp.tanh(pre_tanh), tanh_gaussian_log_prob(pre_tanh, mean, log_std)


class SACLosses(NamedTuple):
    """Pure loss functions made by `make_sac_losses`; each returns (loss, aux)."""

    q_loss: Callable[..., tuple[jax.Array, Metrics]]
    policy_loss: Callable[..., tuple[jax.Array, Metrics]]
    alpha_loss: Callable[..., tuple[jax.Array, Metrics]]


def make_sac_losses(config: SACConfig, action_dim: int) -> SACLosses:
    """The three SAC losses for one static config, closed over the networks. `noise`: the
    standard-normal draws [B, A] of the tanh-Gaussian sample (`tanh_gaussian_from_noise`).

    q_loss(q_params, target_q_params, policy_params, log_alpha, batch, next_noise)
    policy_loss(policy_params, q_params, log_alpha, obs, goal, noise)
        aux["log_prob"] [B] is the sample's log π, reused by alpha_loss.
    alpha_loss(log_alpha, log_prob [B])
    """
    policy_network = make_policy_network(config, action_dim)
    q_network = make_q_network(config)
    target_entropy = config.target_entropy_per_action_dim * action_dim

    def q_loss(q_params, target_q_params, policy_params, log_alpha, batch: SACBatch, next_noise):
        next_mean, next_log_std = policy_network.apply(policy_params, batch.next_obs, batch.goal)
        next_action, next_log_prob = tanh_gaussian_from_noise(next_noise, next_mean, next_log_std)
        next_q_min = jnp.min(
            q_network.apply(target_q_params, batch.next_obs, batch.goal, next_action), axis=-1
        )
        td_target = jax.lax.stop_gradient(
            soft_td_target(
                batch.reward, batch.discount_mask, next_q_min, next_log_prob,
                jnp.exp(log_alpha), config.discount, config.soft_target_entropy,
            )
        )
        q_values = q_network.apply(q_params, batch.obs, batch.goal, batch.action)  # [B, 2]
        squared_errors = jnp.square(q_values - td_target[:, None])
        loss = jnp.sum(jnp.mean(squared_errors, axis=0))
        return loss, {"q_mean": jnp.mean(q_values), "td_target_mean": jnp.mean(td_target)}

    def policy_loss(policy_params, q_params, log_alpha, obs, goal, noise):
        mean, log_std = policy_network.apply(policy_params, obs, goal)
        action, log_prob = tanh_gaussian_from_noise(noise, mean, log_std)
        q_min = jnp.min(q_network.apply(q_params, obs, goal, action), axis=-1)
        loss = jnp.mean(jnp.exp(log_alpha) * log_prob - q_min)
        return loss, {"log_prob": log_prob, "log_std_mean": jnp.mean(log_std)}

    def alpha_loss(log_alpha, log_prob):
        entropy_gap = jax.lax.stop_gradient(log_prob + target_entropy)
        return -log_alpha * jnp.mean(entropy_gap), {}

    return SACLosses(q_loss, policy_loss, alpha_loss)


def update_noise(rng: jax.Array, batch_size: int, action_dim: int) -> jax.Array:
    """[2, B, A] standard-normal draws of one update from its key: [0] the next action's
    (the TD target), [1] the new action's (policy and alpha losses)."""
    next_action_rng, new_action_rng = jax.random.split(rng)
    return jnp.stack([jax.random.normal(key, (batch_size, action_dim)) for key in (next_action_rng, new_action_rng)])


def joint_loss(config: SACConfig, layout: SACLayout, params: jax.Array, target_q: jax.Array, batch: SACBatch,
               noise: jax.Array) -> tuple[jax.Array, dict]:
    """L_Q + L_π + L_α of the raveled parameters [P] (one backward pass gives all three
    gradients): each loss differentiates only its own parameters, as three separate steps
    would (the TD target's policy and α, the policy loss's Q and α, and the alpha loss's
    log π are held fixed by stop_gradient). noise [2, B, A] (`update_noise`)."""
    losses = make_sac_losses(config, batch.action.shape[-1])
    policy, q, log_alpha = layout.unravel(params)
    fixed = jax.lax.stop_gradient
    q_loss, q_aux = losses.q_loss(q, layout.q.unravel(target_q), fixed(policy), fixed(log_alpha), batch, noise[0])
    policy_loss, policy_aux = losses.policy_loss(policy, fixed(q), fixed(log_alpha), batch.obs, batch.goal, noise[1])
    alpha_loss, _ = losses.alpha_loss(log_alpha, policy_aux["log_prob"])
    aux = {"q_loss": q_loss, "policy_loss": policy_loss, "alpha_loss": alpha_loss, **q_aux,
           "entropy": -jnp.mean(policy_aux["log_prob"]), "log_std_mean": policy_aux["log_std_mean"]}
    return q_loss + policy_loss + alpha_loss, aux


def learning_rates(config: SACConfig, layout: SACLayout) -> jax.Array:
    """[P] each raveled parameter's Adam step size: policy_lr, q_lr or alpha_lr by segment
    (built from an iota, so no [P] constant enters the program)."""
    index = jax.lax.iota(jnp.int32, layout.size)
    policy_end, q_end = layout.policy.size, layout.policy.size + layout.q.size
    return jnp.where(index < policy_end, config.policy_lr, jnp.where(index < q_end, config.q_lr, config.alpha_lr))


# ---------------------------------------------------------------- public functions


def init_sac(
    rng: jax.Array, obs_dim: int, goal_dim: int, action_dim: int, config: SACConfig
) -> SACState:
    """Fresh SACState; the target Q starts as a copy of the online Q.

    rng: a PRNG key (typed or raw uint32); vmap over it for several seeds.
    """
    for name, dim in (("obs_dim", obs_dim), ("goal_dim", goal_dim), ("action_dim", action_dim)):
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"{name}={dim!r} must be a Python int >= 1")
    if not isinstance(config, SACConfig):
        raise ValueError(f"config must be an SACConfig; got {type(config).__name__}")
    policy_rng, q_rng = jax.random.split(rng)
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    goal = jnp.zeros((1, goal_dim), jnp.float32)
    action = jnp.zeros((1, action_dim), jnp.float32)
    policy_params = make_policy_network(config, action_dim).init(policy_rng, obs, goal)
    q_params = make_q_network(config).init(q_rng, obs, goal, action)
    log_alpha = jnp.asarray(config.initial_log_alpha, jnp.float32)
    layout = SACLayout.of(policy_params, q_params)
    params = layout.ravel(policy_params, q_params, log_alpha)
    return SACState(params=params, target_q=layout.q.ravel(q_params), adam=optax.scale_by_adam().init(params),
                    num_updates=jnp.zeros((), jnp.int32), config=config, layout=layout)


def sac_update_from_noise(state: SACState, batch, noise: jax.Array) -> tuple[SACState, Metrics]:
    """One update (module docstring) with the sample noise given: noise [2, B, A]
    (`update_noise`). One backward pass of `joint_loss`, one Adam step over the raveled
    parameters (each segment at its own learning rate), then the Polyak step of the target Q."""
    batch = _as_batch(batch)
    config, layout = state.config, state.layout
    (_, aux), grads = jax.value_and_grad(joint_loss, argnums=2, has_aux=True)(
        config, layout, state.params, state.target_q, batch, noise)
    directions, adam = optax.scale_by_adam().update(grads, state.adam)
    params = state.params - learning_rates(config, layout) * directions
    target_q = (1.0 - config.tau) * state.target_q + config.tau * layout.q_segment(params)
    metrics = {**aux, "alpha": jnp.exp(layout.log_alpha_of(state.params))}
    return state.replace(params=params, target_q=target_q, adam=adam, num_updates=state.num_updates + 1), metrics


def sac_update(state: SACState, batch, rng: jax.Array) -> tuple[SACState, Metrics]:
    """One gradient update of Q, policy and α, then the Polyak step of the target Q.

    batch: SACBatch (or the equivalent 5/6-tuple) with a [B] leading axis.
    Returns the new state and scalar metrics: q_loss, policy_loss, alpha_loss,
    alpha (before the update), entropy (−mean log π of the policy sample),
    q_mean, td_target_mean, log_std_mean.
    """
    batch = _as_batch(batch)
    return sac_update_from_noise(state, batch, update_noise(rng, *batch.action.shape))


def sac_update_block(state: SACState, batches, rng: jax.Array) -> tuple[SACState, Metrics]:
    """k updates as a `lax.scan` over a presampled block of batches.

    batches: SACBatch (or tuple) whose fields have a leading [k] axis ([k, B, ...]).
    Update i uses batch i and key i of `jax.random.split(rng, k)`, so the result
    equals k sequential `sac_update` calls with those keys; the noise of all k updates is
    drawn before the loop ([k, 2, B, A]), so the loop body holds no random-number kernels.
    Returns the final state and the metrics averaged over the k updates.
    """
    batches = _as_batch(batches)
    num_updates, batch_size, action_dim = batches.action.shape
    noise = jax.vmap(lambda key: update_noise(key, batch_size, action_dim))(jax.random.split(rng, num_updates))

    def body(carry_state, batch_and_noise):
        batch, update_noise_ = batch_and_noise
        with jax.named_scope("sac_update"):
            return sac_update_from_noise(carry_state, batch, update_noise_)

    state, metrics = jax.lax.scan(body, state, (batches, noise), unroll=state.config.scan_unroll)
    return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)
