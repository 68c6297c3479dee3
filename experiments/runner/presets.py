"""The image tasks' settings and presets, as data (docs/settings.md, 'Per-task settings'; the release: `protocol`).

    IMAGE_TASKS["door" | "pusher" | "pickup"]   the paper's per-task settings
    image_task_configs(settings, preset, num_envs, protocol)   -> learner / SAC / density configs
    image_model / state_model                    the model the learner sees the task through
                                                 (`--observation image | state`)
    build_image_task(name, args)                 -> task.Task (env, model, goals, configs)
    main(name, argv)                             `python -m experiments.<name>`
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys

from experiments.runner import cli, methods
from experiments.runner.plots import STATE_NAMES, STATE_PLOT_AXES


@dataclasses.dataclass(frozen=True)
class ImageTaskSettings:
    """The paper's per-task settings (docs/settings.md, 'Per-task settings') that an image task module supplies."""

    name: str
    episode_length: int
    beta: float
    latent_dim: int
    alpha: float
    vae_schedule_number: int
    goal_source: str
    epochs: int
    headline_metric: str
    release_eval_episodes: int = 10
    release_eval_goals: str = "sample"  # "sample" from a presampled set, or "fresh" from the env
    release_eval_set_size: int = 1000
    release_eval_on_exploration_envs: bool = False  # a reset-free task: the release evaluates on the exploration envs


IMAGE_TASKS = {
    "door": ImageTaskSettings(
        name="door", episode_length=100, beta=20.0, latent_dim=16, alpha=-0.5, vae_schedule_number=1,
        goal_source="skewed_buffer", epochs=170, headline_metric="final_angle_difference",
        release_eval_episodes=5, release_eval_goals="sample", release_eval_set_size=1000,
        release_eval_on_exploration_envs=True),
    "pusher": ImageTaskSettings(
        name="pusher", episode_length=50, beta=20.0, latent_dim=4, alpha=-1.0, vae_schedule_number=2,
        goal_source="prior", epochs=1000, headline_metric="final_puck_distance",
        release_eval_episodes=10, release_eval_goals="fresh"),
    "pickup": ImageTaskSettings(
        name="pickup", episode_length=50, beta=30.0, latent_dim=16, alpha=-1.0, vae_schedule_number=2,
        goal_source="skewed_buffer", epochs=750, headline_metric="final_object_distance",
        release_eval_episodes=10, release_eval_goals="sample", release_eval_set_size=500),
}


ENV_FACTORIES = {}  # name -> episode_length -> env, for image tasks registered outside envs_mjx


def register_image_task(settings: ImageTaskSettings, make_env) -> None:
    """Make `settings.name` an image task like door / pusher / pickup: `make_env(episode_length)`
    returns its env (a `envs_mjx.base.GoalEnv` with 48 x 48 uint8 image observations).
    `experiments/reacher.py` is the worked example."""
    if settings.name in IMAGE_TASKS and settings.name not in ENV_FACTORIES:
        raise ValueError(f"settings.name={settings.name!r} is a built-in task; pick another name")
    IMAGE_TASKS[settings.name] = settings
    ENV_FACTORIES[settings.name] = make_env


def observes_states(args) -> bool:
    """--observation state: the learner sees the simulator state, not frames."""
    return getattr(args, "observation", "image") == "state"


def _make_env(name: str, episode_length: int, args=None):
    states = observes_states(args)
    if name in ENV_FACTORIES:
        if states:
            raise ValueError(f"--observation state: task {name!r} is registered with an image env factory; "
                             f"state observations exist for {', '.join(STATE_PLOT_AXES)}")
        return ENV_FACTORIES[name](episode_length)
    env_class, env_config_class = _env_classes(name)
    options = {"draw_arm": bool(getattr(args, "door_arm", False))} if name == "door" else {}
    if states:
        options.update(observation="sim_state", render_images=False)
    return env_class(env_config_class(episode_length=episode_length, **options))


STATE_GOAL_SAMPLES = 500  # p_phi's samples in goal_samples.png (a scatter; images show 16)
STATE_DECODER_STD = 0.25  # the MLP VAE's decoder std in standardised units (as the point mass's)


def _env_classes(name: str):
    if name == "door":
        from envs_mjx.door import DoorConfig, DoorEnv
        return DoorEnv, DoorConfig
    if name == "pusher":
        from envs_mjx.pusher import PusherConfig, PusherEnv
        return PusherEnv, PusherConfig
    from envs_mjx.pickup import PickupConfig, PickupEnv
    return PickupEnv, PickupConfig


FIXED_EVAL_EPISODES = {"paper": 10, "quick": 4}


FIXED_EVAL_SET_SIZE = 100


def image_task_configs(settings: ImageTaskSettings, preset: str, num_envs: int | None, protocol_settings=None):
    """(LearnerConfig, SACConfig, density options, total_env_steps) for a preset and protocol.

    paper: 1 env, an iteration = one epoch (500 exploration steps), evaluation every epoch,
      SAC 400-300 / batch 1024 / 2 updates per step / first update after 10K steps, VAE
      batch 128 on the protocol's schedule, replay 100K, density K = 10, `epochs` × 500 env
      steps after the protocol's pre-collection.
    quick: CPU-sized smoke run: 2 envs (Door: 5 envs of one 100-step episode), one
      500-step iteration per evaluation, 3,000 env steps, SAC 64-64 / batch 64 / 1 update
      per step / first update after 1,000 steps, VAE batch 32 with 60 MLE batches for 2
      epochs then 25 skewed batches, replay 4,000, density K = 2. The release's timeline
      shrinks with it: 500 pre-collection steps, skewed weights from epoch 4.
    Evaluation "fixed": `FIXED_EVAL_EPISODES` episodes on envs of their own over 100 goals in
    turn; "release": the task's release protocol (`ImageTaskSettings.release_eval_*`), on
    the exploration envs for a reset-free task.
    """
    from experiments.runner import protocol as protocol_lib
    from skewfit_jax import learner_config
    from skewfit_jax.learner_config import LearnerConfig
    from skewfit_jax.sac import SACConfig

    protocol_settings = protocol_settings or protocol_lib.PAPER
    horizon = settings.episode_length
    if preset == "paper":
        envs = num_envs or 1
        episodes = max(1, 500 // (envs * horizon))
        pre_collection = protocol_settings.pre_collection_steps
        if protocol_settings.vae_schedule == "release":
            schedule = learner_config.release_schedule(settings.name)
        else:
            schedule = learner_config.paper_schedule(settings.vae_schedule_number)
        config = LearnerConfig(
            num_envs=envs, episode_length=horizon, episodes_per_iteration=episodes, iterations_per_evaluation=1,
            replay_capacity=100_000 - 100_000 % envs, sac_batch_size=1024, sac_updates_per_env_step=2,
            sac_updates_per_block=100, min_env_steps_before_training=10_000, goal_source=settings.goal_source,
            vae_batch_size=128, vae_schedule=schedule, num_eval_envs=FIXED_EVAL_EPISODES["paper"],
            full_buffer_chunk_size=1024, pre_collection_env_steps=pre_collection)
        sac_config = SACConfig()
        density = {"num_latent_samples": 10, "density_chunk_size": 1024}
        total = pre_collection + settings.epochs * 500
    elif preset == "quick":
        envs = num_envs or (5 if horizon == 100 else 2)
        episodes = max(1, 500 // (envs * horizon))
        pre_collection = 500 if protocol_settings.pre_collection_steps else 0
        schedule = learner_config.VAESchedule(epoch_env_steps=500, mle_epochs=2, mle_batches=60, skew_batches=25)
        if protocol_settings.vae_schedule == "release":
            schedule = dataclasses.replace(schedule, skew_start_epoch=4, slow_epoch_phase=1)
        config = LearnerConfig(
            num_envs=envs, episode_length=horizon, episodes_per_iteration=episodes, iterations_per_evaluation=1,
            replay_capacity=4_000 - 4_000 % envs, sac_batch_size=64, sac_updates_per_env_step=1,
            sac_updates_per_block=100, min_env_steps_before_training=1_000, goal_source=settings.goal_source,
            vae_batch_size=32, vae_schedule=schedule, num_eval_envs=FIXED_EVAL_EPISODES["quick"],
            full_buffer_chunk_size=256, pre_collection_env_steps=pre_collection)
        sac_config = SACConfig(policy_hidden_sizes=(64, 64), q_hidden_sizes=(64, 64))
        density = {"num_latent_samples": 2, "density_chunk_size": 256}
        total = pre_collection + 3_000
    else:
        raise ValueError(f"preset={preset!r} must be 'paper' or 'quick'")
    config = dataclasses.replace(config, relabel_goal_source=protocol_settings.relabel_goals,
                                 rollout_goal_images=protocol_settings.rollout_goal_images)
    if protocol_settings.evaluation == "release":
        on_exploration = settings.release_eval_on_exploration_envs
        episodes_per_eval = settings.release_eval_episodes
        if on_exploration:  # whole rounds of one episode per exploration env
            episodes_per_eval = int(math.ceil(episodes_per_eval / config.num_envs)) * config.num_envs
        config = dataclasses.replace(config, num_eval_envs=episodes_per_eval, eval_on_exploration_envs=on_exploration,
                                     eval_goal_order=settings.release_eval_goals)
    sac_config = dataclasses.replace(sac_config, soft_target_entropy=protocol_settings.soft_target_entropy == "on")
    density["density_estimator"] = protocol_settings.density_estimator
    return config, sac_config, density, total


def apply_speed_options(config, sac_config, density: dict, args):
    """(LearnerConfig, SACConfig, density options) with the options that change how the
    program runs, not what it computes (up to float rounding, or at a precision they name):
    --full-buffer-chunk-size (the refresh's, density's and every full-buffer pass's chunk,
    and the model's own density chunk), --scan-unroll (SAC's update scan and the VAE's batch
    loop), --vae-matmul-precision, --refresh-matmul-precision, --sac-matmul-precision;
    absent options (None) keep the preset's. --flat-optimizer-state is the conv VAE's
    (`image_model`; SAC's parameters are one raveled vector whatever it says)."""
    changes, sac_changes = {}, {}
    chunk = getattr(args, "full_buffer_chunk_size", None)
    if chunk is not None:
        changes["full_buffer_chunk_size"] = chunk
        density = {**density, "density_chunk_size": chunk}
    unroll = getattr(args, "scan_unroll", None)
    if unroll is not None:
        changes["vae_loop_unroll"] = unroll
        sac_changes["scan_unroll"] = unroll
    for name in ("vae_matmul_precision", "refresh_matmul_precision"):
        if getattr(args, name, None) is not None:
            changes[name] = getattr(args, name)
    if getattr(args, "sac_matmul_precision", None) is not None:
        sac_changes["network_precision"] = args.sac_matmul_precision
    try:
        return dataclasses.replace(config, **changes), dataclasses.replace(sac_config, **sac_changes), density
    except ValueError as error:
        raise SystemExit(f"invalid configuration: {error}") from None


def image_model(settings: ImageTaskSettings, args, protocol_settings, density: dict):
    """(the conv-VAE observation model of an image task, its `ConvVAEConfig`, its density
    options) for the parsed arguments (`--beta`, `--vae-loss`, `--vae-conv-implementation`,
    `--density-dtype`, `--flat-optimizer-state`) and the protocol's decoder output; `density`: the preset's density
    options (`image_task_configs`)."""
    from skewfit_jax import observation_models, vae_conv

    beta = settings.beta if getattr(args, "beta", None) is None else args.beta
    loss_convention = getattr(args, "vae_loss", "release_as_run")
    vae_config = vae_conv.ConvVAEConfig(latent_dim=settings.latent_dim, beta=beta, loss_convention=loss_convention,
                                        decoder_output=protocol_settings.vae_decoder_output,
                                        conv_implementation=getattr(args, "vae_conv_implementation", "matmul"),
                                        flat_optimizer_state=getattr(args, "flat_optimizer_state", "off") == "on")
    density = {**density, "density_dtype": getattr(args, "density_dtype", "float32")}
    return observation_models.make_conv_observation_model(vae_config, **density), vae_config, density


def state_model(env, density: dict):
    """(the identity-encoder observation model on env's sim_state [S], its `StateModelConfig`)
    for --observation state: an MLP VAE (paper E.2: 2 x 32 ReLU, latent 16) on the states
    standardised by the buffer's mean / std, its initial decoder giving the env's start
    state, and the preset's density options (K, estimator, chunk)."""
    from skewfit_jax import observation_models, vae_mlp

    config = observation_models.StateModelConfig(
        vae=vae_mlp.MLPVAEConfig(data_dim=env.sim_state_size, decoder_std=STATE_DECODER_STD),
        initial_output=tuple(float(v) for v in env.initial_sim_state()),
        num_latent_samples=density["num_latent_samples"], density_estimator=density["density_estimator"],
        density_chunk_size=density["density_chunk_size"])
    return observation_models.make_state_observation_model(config), config


def build_image_task(name: str, args):
    """The `task.Task` of image task `name` for the parsed arguments."""
    import jax

    from experiments.runner import protocol as protocol_lib
    from experiments.runner.plots import plot_image_goal_samples, plot_state_goal_samples
    from experiments.runner.task import Task, final_goal_set_of, jsonable, override_learner_config
    from skewfit_jax.eval_goals import make_eval_goal_set

    settings = IMAGE_TASKS[name]
    protocol_settings = protocol_lib.resolve(args)
    config, sac_config, density, total_env_steps = image_task_configs(settings, args.preset, args.num_envs,
                                                                      protocol_settings)
    if getattr(args, "pre_collection_steps", None) is not None:  # an explicit flag wins over the preset's scaling
        total_env_steps += args.pre_collection_steps - config.pre_collection_env_steps
        config = dataclasses.replace(config, pre_collection_env_steps=args.pre_collection_steps)
    config = override_learner_config(methods.apply(config, args), args)
    config, sac_config, density = apply_speed_options(config, sac_config, density, args)
    env = _make_env(name, config.episode_length, args)
    if observes_states(args):
        model, state_config = state_model(env, density)
        plot_goal_samples = functools.partial(plot_state_goal_samples, axis_pairs=STATE_PLOT_AXES[name],
                                              names=STATE_NAMES[name])
        task_options = {"num_goal_samples": STATE_GOAL_SAMPLES}
        model_notes = {"observation": "state", "state_model_config": jsonable(dataclasses.asdict(state_config)),
                       "density": density,
                       "not_used": "the conv VAE's settings and the protocol's vae_decoder_output (no images)"}
    else:
        model, vae_config, density = image_model(settings, args, protocol_settings, density)
        plot_goal_samples = plot_image_goal_samples
        task_options = {}
        model_notes = {"observation": "image", "vae_config": jsonable(vae_config), "density": density,
                       "vae_loss_convention": vae_config.loss_convention}
    eval_goal_sampler = None
    if config.eval_goal_order == "fresh":
        eval_goal_sampler = env.sample_goal
        eval_set_size = 1
        eval_note = f"{config.num_eval_envs} fresh goals per evaluation from the env's goal sampler"
    elif config.eval_goal_order == "sample":
        eval_set_size = settings.release_eval_set_size if args.preset == "paper" else FIXED_EVAL_SET_SIZE
        eval_note = (f"{config.num_eval_envs} goals per evaluation drawn with replacement from {eval_set_size} "
                     f"presampled{', on the exploration envs' if config.eval_on_exploration_envs else ''}")
    else:
        eval_set_size = FIXED_EVAL_SET_SIZE
        eval_note = f"{eval_set_size} goals from the env's evaluation sampler, cycled {config.num_eval_envs} per evaluation"
    eval_goals = make_eval_goal_set(env, jax.random.PRNGKey(10_000 + args.seed), eval_set_size)
    from envs_mjx.host.bridge import HostGoalEnv

    final_goal_set, final_goal_set_note = final_goal_set_of(env, args, env_outside_jax=isinstance(env, HostGoalEnv))
    return Task(
        name=settings.name, env=env, model=model, learner_config=config, sac_config=sac_config,
        eval_goals=eval_goals, total_env_steps=args.env_steps or total_env_steps,
        headline_metric=settings.headline_metric, plot_goal_samples=plot_goal_samples,
        eval_goal_sampler=eval_goal_sampler, final_goal_set=final_goal_set,
        final_goal_set_note=final_goal_set_note, **task_options,
        protocol={**protocol_lib.as_record(protocol_settings, args),
                  "pre_collection_steps": config.pre_collection_env_steps},
        notes={"paper_settings": jsonable(settings), "method": methods.record(args, config), **model_notes,
               "eval_goals": eval_note},
    )


def parser(name: str, description: str) -> argparse.ArgumentParser:
    settings = IMAGE_TASKS[name]
    result = cli.add_image_task_arguments(cli.build_parser(name, description, [settings.alpha, 0.0]))
    if name == "door":
        result.add_argument("--door-arm", action="store_true",
                            help="draw a forearm on the hand (images only, same physics): the hand's moves change "
                                 "1.6-3x more pixels (docs/scenes.md); default off, as in the runs of docs/results.md")
    return result


def main(name: str, description: str, argv=None) -> dict:
    """Parse (no JAX import before this succeeds), then build and run the task."""
    task_parser = parser(name, description)
    args = cli.parse_args(task_parser, argv)
    cli.refuse_conv_vae_options_for_states(task_parser, args)
    methods.settle_alphas(task_parser, args, sys.argv[1:] if argv is None else list(argv))
    from experiments.runner import host_loop

    return host_loop.main(lambda a: build_image_task(name, a), args)
