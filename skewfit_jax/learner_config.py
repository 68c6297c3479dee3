"""Static configuration of the fused Skew-Fit learner, validated once (docs/settings.md, 'Skew weights'
to 'VAE schedule').

`LearnerConfig` holds everything the jitted program is specialised on (shapes, counts,
schedule). Swept quantities (alpha, seeds) are NOT here: they are arrays in the carry.

One ITERATION of the learner: every one of the E environments runs `episodes_per_iteration`
episodes of H = episode_length actions (H + 1 stored frames each), then
`sac_updates_per_env_step × env_steps_per_iteration` SAC updates (when the warm-up is over),
then, if the VAE schedule says so, one VAE phase (train, refresh latents, refresh skew weights).
    env_steps_per_iteration = E · episodes_per_iteration · H
An EVALUATION (and one host call) every `iterations_per_evaluation` iterations.

Timeline. The first `pre_collection_env_steps` env steps (the release: 10,000; the paper's
text: 0) only collect data: no SAC update, no VAE phase, no evaluation, exploration goals
from the VAE prior. Epochs are counted after it.

VAE schedule (paper E.7; an epoch is `epoch_env_steps` = 500 exploration steps). Epoch n
(1-based) ends at env step pre_collection_env_steps + n · epoch_env_steps; at its end the
VAE trains
    mle_batches (1000)       if n <= mle_epochs (10): uniform batches over the buffer (MLE);
    skew_batches (200)       if n >  mle_epochs and (slow_after_epoch is None or
                                                      n <= slow_after_epoch or
                                                      (n - slow_epoch_phase) % slow_every_epochs == 0),
    nothing                  otherwise,
and the skew weights computed at the end of epoch skew_start_epoch (default mle_epochs) and
later are p̂^alpha (uniform before: "skewing starts after the first 10 epochs, 5,000 steps").
    schedule 1: slow_after_epoch None
    schedule 2: slow_after_epoch 100 (50K steps), slow_every_epochs 2 (every 1,000 steps)
The release (`release_schedule`): Door / Pickup schedule 1 thinned to every 3rd epoch after
epoch 300, Pusher every 2nd after epoch 100, both counted from the release's epoch 0 (phase
1 here), and skewed weights from the refresh at the end of its epoch 11 (n = 12: its
`skew = epoch > start_skew_epoch = 10` is set at a refresh). An iteration must span a whole
number of epochs or a divisor of one; when it spans m > 1 epochs the VAE trains once, at
the iteration's end, on the summed batch counts of those m epochs (documented approximation
of the cadence).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from skewfit_jax import replay, runtime, skew
from skewfit_jax._validate import check_bool, check_choice, check_float, check_int
from skewfit_jax.baselines import registry
from skewfit_jax.baselines.count_bonus import CountConfig
from skewfit_jax.baselines.discern_reward import DiscernConfig
from skewfit_jax.baselines.diverse_goals import GoalBufferConfig
from skewfit_jax.baselines.goal_gan import GoalGANConfig
from skewfit_jax.baselines.icm import ICMConfig

GOAL_SOURCES: tuple[str, ...] = tuple(registry.GOAL_SOURCES)  # the registry's names (`baselines.registry`)
EXPLORATION_BONUSES: tuple[str, ...] = tuple(registry.EXPLORATION_BONUSES)
REWARDS: tuple[str, ...] = tuple(registry.REWARDS)
RELABEL_GOAL_SOURCES: tuple[str, ...] = ("prior", "exploration")
EVAL_GOAL_ORDERS: tuple[str, ...] = ("cycle", "sample", "fresh")
ROLLOUT_GOAL_IMAGES: tuple[str, ...] = ("source", "decoded")


@dataclasses.dataclass(frozen=True)
class VAESchedule:
    """When and how long the VAE trains; see the module docstring."""

    epoch_env_steps: int = 500
    mle_epochs: int = 10
    mle_batches: int = 1000
    skew_batches: int = 200
    slow_after_epoch: int | None = None
    slow_every_epochs: int = 2
    slow_epoch_phase: int = 0
    skew_start_epoch: int | None = None

    def __post_init__(self):
        for name in ("epoch_env_steps", "mle_batches", "skew_batches", "slow_every_epochs"):
            check_int("VAESchedule", name, getattr(self, name))
        for name in ("mle_epochs", "slow_epoch_phase"):
            check_int("VAESchedule", name, getattr(self, name), low=0)
        if self.slow_after_epoch is not None:
            check_int("VAESchedule", "slow_after_epoch", self.slow_after_epoch, low=0)
        if self.skew_start_epoch is not None:
            check_int("VAESchedule", "skew_start_epoch", self.skew_start_epoch, low=0)

    @property
    def first_skewed_epoch(self) -> int:
        """The epoch whose closing refresh computes the first p̂^alpha weights."""
        return self.mle_epochs if self.skew_start_epoch is None else self.skew_start_epoch

    def batches_at_epoch_end(self, epoch: int) -> int:
        """Python reference of the schedule for epoch n (1-based); the learner uses the
        same rule on arrays (`learner.vae_batches_due`)."""
        if epoch < 1:
            return 0
        if epoch <= self.mle_epochs:
            return self.mle_batches
        if (self.slow_after_epoch is None or epoch <= self.slow_after_epoch
                or (epoch - self.slow_epoch_phase) % self.slow_every_epochs == 0):
            return self.skew_batches
        return 0


def paper_schedule(number: int, epoch_env_steps: int = 500) -> VAESchedule:
    """The paper's schedule 1 or 2 (E.7)."""
    if number == 1:
        return VAESchedule(epoch_env_steps=epoch_env_steps)
    if number == 2:
        return VAESchedule(epoch_env_steps=epoch_env_steps, slow_after_epoch=50_000 // epoch_env_steps,
                           slow_every_epochs=2)
    raise ValueError(f"schedule number={number!r} must be 1 or 2")


RELEASE_SKEW_START_EPOCH = 12  # rlkit: skew = epoch > 10, set at the refresh ending its epoch 11


def release_schedule(task: str) -> VAESchedule:
    """The authors' release (rlkit `custom_schedule` / `custom_schedule_2` of the 0-based
    epoch e = n - 1): Door / Pickup 1,000 batches for e < 10, 200 for e < 300, then 200 when
    e % 3 == 0; Pusher 200 for e < 100 after the first 10, then when e % 2 == 0. Skewed
    weights from the refresh of epoch n = 12."""
    if task in ("door", "pickup"):
        return VAESchedule(slow_after_epoch=300, slow_every_epochs=3, slow_epoch_phase=1,
                           skew_start_epoch=RELEASE_SKEW_START_EPOCH)
    if task == "pusher":
        return VAESchedule(slow_after_epoch=100, slow_every_epochs=2, slow_epoch_phase=1,
                           skew_start_epoch=RELEASE_SKEW_START_EPOCH)
    raise ValueError(f"task={task!r} must be one of ('door', 'pickup', 'pusher')")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Static settings of the fused learner. Defaults are the paper's (docs/settings.md, 'Skew weights' to
    'VAE schedule').

    num_envs: E parallel exploration environments per run.
    episode_length: H, must equal the env's episode length.
    episodes_per_iteration: episodes each env runs per iteration.
    iterations_per_evaluation: iterations per host call; evaluation at its end.
    replay_capacity: transitions (frames) held per run, a multiple of num_envs (100,000).
    sac_batch_size: RL minibatch B (1024). sac_updates_per_env_step: 2.
    sac_updates_per_block: updates per presampled [k, B] block (bounds the block's memory);
      must divide the updates per iteration.
    min_env_steps_before_training: no SAC update before this many env steps (10,000).
    reward_scale: multiplies −‖z_goal − z_next‖ before SAC (1; the paper's 2-D table has 100).
    relabel_fractions: (rollout, sampled, future) goals of every RL batch (0.2, 0.5, 0.3).
    goal_source: exploration goals from "skewed_buffer" (Door, Pickup), "prior" (Pusher:
      the VAE prior N(0, I)), or a comparison method's source: "diverse_buffer" (DISCERN's
      goal buffer, `goal_buffer`) or "goal_gan" (AutoGoal GAN's goal set, `goal_gan`).
    exploration_bonus: "none", "count" (#Exploration's SimHash bonus, `count`) or "icm"
      (ICM's curiosity, `icm`), added to every relabelled reward.
    reward: "latent_distance" (−‖z_goal − z_next‖) or "discern" (DISCERN's learned reward,
      `discern`; needs goal_source="diverse_buffer", whose entries are its decoys).
      These three switches are names of `skewfit_jax.baselines.registry`; together they
      select the learner's `Method` (`method`, `skewfit_jax.method`).
    count, icm, goal_buffer, discern, goal_gan: the comparison methods' settings
      (`skewfit_jax.baselines`), read only where the switches above select them.
    relabel_goal_source: the 50 % "sampled" relabelled goals from the VAE "prior" (the
      paper, E.7) or from the "exploration" goal source (the release).
    rollout_goal_images: the observation stored with each episode's goal, which every
      refresh re-encodes: "source" (the buffer frame of a buffer goal, the decoded image of
      a prior goal) or "decoded" (the decoded image of every goal: the release, whose
      refreshed goal latents are Enc_new(Dec_old(z_goal))).
    pre_collection_env_steps: env steps that only collect data (module docstring; the
      release: 10,000), a multiple of env_steps_per_iteration and of the epoch.
    vae_batch_size: VAE minibatch (128; the paper's table says 64).
    vae_schedule: `VAESchedule` (paper schedule 1 by default).
    num_eval_envs: evaluation episodes per evaluation.
    eval_on_exploration_envs: False: the episodes run in parallel on num_eval_envs envs of
      their own (reset-free tasks keep those envs' state between evaluations); True (the
      release): on the E exploration envs themselves, num_eval_envs / E rounds in a row, so
      a reset-free task's evaluation moves the state exploration continues from.
    eval_goal_order: "cycle" (every evaluation takes the next num_eval_envs goals of the
      fixed set, the same for every run), "sample" (drawn with replacement from the set, the
      release's Door / Pickup; the same draws for every alpha of a seed) or "fresh" (from the
      `eval_goal_sampler` given to `make_train`, the release's Pusher).
    full_buffer_chunk_size: slots per chunk of every pass over the whole buffer: the latent
      refresh (encoder), the density pass (K decodes per slot, all alpha != 0 runs at once)
      and the comparison methods' re-encodings; only written slots are processed
      (`replay.map_written_slots`). Larger chunks: fewer sequential steps, more memory (one
      chunk's activations are live at a time). The numbers do not depend on it (up to float
      rounding: each slot's density samples are keyed by its index).
    vae_matmul_precision, refresh_matmul_precision: the matmul / convolution precision
      (`runtime.MATMUL_PRECISIONS`) of the VAE's training batches, and of the latent refresh
      and density pass; None (default): the process's (`runtime.configure_jax`). The SAC
      networks have theirs in `SACConfig.network_precision`; the rollout's encoder and the
      renderer keep the process's. A CPU computes float32 whatever they say.
    vae_loop_unroll: VAE training batches per iteration of its loop (1: one; u: u batches
      traced one after another in the loop body, so XLA sees and schedules u steps at once);
      must divide vae_schedule.mle_batches and skew_batches (a phase runs a multiple of u).
    """

    num_envs: int = 1
    episode_length: int = 50
    episodes_per_iteration: int = 10
    iterations_per_evaluation: int = 1
    replay_capacity: int = 100_000
    sac_batch_size: int = 1024
    sac_updates_per_env_step: int = 2
    sac_updates_per_block: int = 100
    min_env_steps_before_training: int = 10_000
    reward_scale: float = 1.0
    relabel_fractions: tuple[float, float, float] = replay.RELEASE_RELABEL_FRACTIONS
    goal_source: str = "skewed_buffer"
    relabel_goal_source: str = "prior"
    rollout_goal_images: str = "source"
    pre_collection_env_steps: int = 0
    vae_batch_size: int = 128
    vae_schedule: VAESchedule = VAESchedule()
    num_eval_envs: int = 10
    eval_on_exploration_envs: bool = False
    eval_goal_order: str = "cycle"
    full_buffer_chunk_size: int = 1024
    vae_matmul_precision: str | None = None
    refresh_matmul_precision: str | None = None
    vae_loop_unroll: int = 1
    exploration_bonus: str = "none"
    reward: str = "latent_distance"
    count: CountConfig = CountConfig()
    icm: ICMConfig = ICMConfig()
    goal_buffer: GoalBufferConfig = GoalBufferConfig()
    discern: DiscernConfig = DiscernConfig()
    goal_gan: GoalGANConfig = GoalGANConfig()

    def __post_init__(self):
        owner = "LearnerConfig"
        for name in ("num_envs", "episode_length", "episodes_per_iteration", "iterations_per_evaluation",
                     "replay_capacity", "sac_batch_size", "sac_updates_per_env_step", "sac_updates_per_block",
                     "vae_batch_size", "num_eval_envs", "full_buffer_chunk_size", "vae_loop_unroll"):
            check_int(owner, name, getattr(self, name))
        for name in ("vae_matmul_precision", "refresh_matmul_precision"):
            runtime.check_matmul_precision(owner, name, getattr(self, name))
        check_int(owner, "min_env_steps_before_training", self.min_env_steps_before_training, low=0)
        check_int(owner, "pre_collection_env_steps", self.pre_collection_env_steps, low=0)
        for name, allowed in (("relabel_goal_source", RELABEL_GOAL_SOURCES), ("eval_goal_order", EVAL_GOAL_ORDERS),
                              ("rollout_goal_images", ROLLOUT_GOAL_IMAGES)):
            check_choice(owner, name, getattr(self, name), allowed)
        check_bool(owner, "eval_on_exploration_envs", self.eval_on_exploration_envs)
        if self.eval_on_exploration_envs and self.num_eval_envs % self.num_envs:
            raise ValueError(f"{owner}.num_eval_envs={self.num_eval_envs} must be a multiple of num_envs="
                             f"{self.num_envs} with eval_on_exploration_envs (rounds of one episode per env)")
        check_float(owner, "reward_scale", self.reward_scale, 0.0, low_open=True)
        replay.validate_relabel_fractions(self.relabel_fractions)
        for name, table in (("goal_source", registry.GOAL_SOURCES), ("exploration_bonus", registry.EXPLORATION_BONUSES),
                            ("reward", registry.REWARDS)):
            check_choice(owner, name, getattr(self, name), tuple(table))
        for name, kind in (("count", CountConfig), ("icm", ICMConfig), ("goal_buffer", GoalBufferConfig),
                           ("discern", DiscernConfig), ("goal_gan", GoalGANConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{owner}.{name}={getattr(self, name)!r} must be a {kind.__name__}")
        if self.method.validate is not None:  # the selected method's own checks
            self.method.validate(self)
        if not isinstance(self.vae_schedule, VAESchedule):
            raise ValueError(f"{owner}.vae_schedule={self.vae_schedule!r} must be a VAESchedule")
        for name in ("mle_batches", "skew_batches"):
            if getattr(self.vae_schedule, name) % self.vae_loop_unroll:
                raise ValueError(f"{owner}.vae_loop_unroll={self.vae_loop_unroll} must divide "
                                 f"vae_schedule.{name}={getattr(self.vae_schedule, name)} (a VAE phase runs whole "
                                 f"loop iterations of vae_loop_unroll batches)")
        if self.replay_capacity % self.num_envs or self.replay_capacity // self.num_envs < 2:
            raise ValueError(f"{owner}.replay_capacity={self.replay_capacity} must be a multiple of "
                             f"num_envs={self.num_envs} with at least 2 rows per env")
        frames_per_iteration = self.episodes_per_iteration * (self.episode_length + 1)
        if frames_per_iteration > self.replay_capacity // self.num_envs:
            raise ValueError(
                f"{owner}.replay_capacity={self.replay_capacity}: one iteration writes {frames_per_iteration} "
                f"frames per env but the buffer holds only {self.replay_capacity // self.num_envs} per env")
        if self.sac_updates_per_iteration % self.sac_updates_per_block:
            raise ValueError(
                f"{owner}.sac_updates_per_block={self.sac_updates_per_block} must divide the "
                f"{self.sac_updates_per_iteration} updates per iteration "
                f"(sac_updates_per_env_step · num_envs · episodes_per_iteration · episode_length)")
        epoch, steps = self.vae_schedule.epoch_env_steps, self.env_steps_per_iteration
        if epoch % steps and steps % epoch:
            raise ValueError(
                f"{owner}: env_steps_per_iteration={steps} (num_envs · episodes_per_iteration · episode_length) "
                f"must divide or be a multiple of vae_schedule.epoch_env_steps={epoch}")
        for multiple_of, what in ((steps, "env_steps_per_iteration"), (epoch, "vae_schedule.epoch_env_steps")):
            if self.pre_collection_env_steps % multiple_of:
                raise ValueError(f"{owner}.pre_collection_env_steps={self.pre_collection_env_steps} must be a "
                                 f"multiple of {what}={multiple_of}")
        skew.validate_batch_size(self.sac_batch_size)

    @property
    def method(self):
        """The `skewfit_jax.method.Method` these settings select (`baselines.registry.method_of`)."""
        return registry.method_of(self)

    @property
    def env_steps_per_iteration(self) -> int:
        return self.num_envs * self.episodes_per_iteration * self.episode_length

    @property
    def episodes_per_goal_set(self) -> int:
        """Episodes (over the E envs) between two of the goal GAN's label rounds."""
        return self.num_envs * self.episodes_per_iteration * self.goal_gan.iterations_per_goal_set

    @property
    def sac_updates_per_iteration(self) -> int:
        return self.sac_updates_per_env_step * self.env_steps_per_iteration

    @property
    def skew_start_env_steps(self) -> int:
        """The env-step count at whose VAE phase the first p̂^alpha weights are computed."""
        return self.pre_collection_env_steps + self.vae_schedule.first_skewed_epoch * self.vae_schedule.epoch_env_steps

    @property
    def num_eval_rounds(self) -> int:
        """Evaluation episodes in a row per env (eval_on_exploration_envs), else 1."""
        return self.num_eval_envs // self.num_envs if self.eval_on_exploration_envs else 1

    @property
    def max_epoch_ends_per_iteration(self) -> int:
        return max(1, self.env_steps_per_iteration // self.vae_schedule.epoch_env_steps)

    def replay_config(self, action_dim: int, latent_dim: int, observation_shape, observation_dtype) -> replay.ReplayConfig:
        return replay.ReplayConfig(capacity=self.replay_capacity, num_envs=self.num_envs, action_dim=action_dim,
                                   latent_dim=latent_dim, image_shape=tuple(int(d) for d in observation_shape),
                                   observation_dtype=np.dtype(observation_dtype).name,
                                   min_episode_frames=self.episode_length + 1)
