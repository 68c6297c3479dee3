"""Skew-Fit vs MLE goal distributions with a LEARNED goal reacher on the point-mass corridor
(paper appendix E.5, Fig. 9a).

    python -m experiments.pointmass --out results/pointmass [--preset quick] [--seeds 3]

The agent observes its 2-D position and commands a velocity (max speed 1, dt 0.2 s, 25
steps per episode from the bottom-left corner; `envs_mjx.pointmass_env`). The policy acts on
the identity "latents" (the positions), so the reward is −(Euclidean distance). Exploration
and relabelled goals are samples of p_phi, an MLP VAE (2 × 32 ReLU, latent 16, paper E.2)
trained on the replay buffer with Skew-Fit (alpha −0.5) or plain MLE (alpha 0), its input
standardised by the buffer's mean / std (as in `skewfit_jax.oracle`). Evaluation: final
distance to goals uniform over the valid set, deterministic policy.

Presets (the paper's Table 1 lists TD3 with 400-300 networks, batch 1024, 1 update per env
step, path length 25, 5,000 steps per epoch, 20K steps in Fig. 9a; we use SAC from
`skewfit_jax.sac`, reward scale 1 instead of TD3's 100 since SAC's entropy tuning sets its
own scale, and choose the VAE cadence below, which the paper does not give for RL):
    paper  1 env, 20K env steps, SAC 400-300, batch 1024, 1 update / step, first update after
           1,000 steps; VAE every 1,000 steps for 500 batches of 500 (skewed from the first
           phase: the paper skews from iteration 1 in E.3), evaluation every 1,000 steps on
           50 goals, 3 seeds.
    quick  4 envs, 10K env steps, SAC 64-64, batch 128, the same cadence with 300 VAE
           batches of 250, evaluation every 1,000 steps on 50 goals, 2 seeds (CPU: minutes).
"""

from __future__ import annotations

import dataclasses

from experiments.runner import cli, plots

TASK = "pointmass"
DEFAULT_ALPHAS = [-0.5, 0.0]


def buffer_state_entropy(observations, written):
    """Entropy (nats) of the written buffer states on the paper's 60 × 60 grid (max ln 2700)."""
    import jax.numpy as jnp

    from envs_mjx import pointmass

    return {"state_entropy": pointmass.grid_entropy(observations, weights=written.astype(jnp.float32))}


plot_goal_samples = plots.plot_pointmass_goal_samples  # samples [A, S, n, 2]: the goal-samples figure


def preset_configs(preset: str):
    """(LearnerConfig, SACConfig, StateModelConfig, total env steps) of a preset."""
    from envs_mjx.pointmass_env import PointMassConfig
    from skewfit_jax import observation_models, vae_mlp
    from skewfit_jax.learner_config import LearnerConfig, VAESchedule
    from skewfit_jax.sac import SACConfig

    env_config = PointMassConfig()
    horizon = env_config.episode_length
    if preset == "paper":
        learner_config = LearnerConfig(
            num_envs=1, episode_length=horizon, episodes_per_iteration=40, iterations_per_evaluation=1,
            replay_capacity=100_000, sac_batch_size=1024, sac_updates_per_env_step=1, sac_updates_per_block=100,
            min_env_steps_before_training=1_000, goal_source="prior", vae_batch_size=500,
            vae_schedule=VAESchedule(epoch_env_steps=1_000, mle_epochs=0, mle_batches=500, skew_batches=500),
            num_eval_envs=50)
        sac_config = SACConfig()
        total_env_steps = 20_000
    elif preset == "quick":
        learner_config = LearnerConfig(
            num_envs=4, episode_length=horizon, episodes_per_iteration=10, iterations_per_evaluation=1,
            replay_capacity=10_000, sac_batch_size=128, sac_updates_per_env_step=1, sac_updates_per_block=100,
            min_env_steps_before_training=1_000, goal_source="prior", vae_batch_size=250,
            vae_schedule=VAESchedule(epoch_env_steps=1_000, mle_epochs=0, mle_batches=300, skew_batches=300),
            num_eval_envs=50)
        sac_config = SACConfig(policy_hidden_sizes=(64, 64), q_hidden_sizes=(64, 64))
        total_env_steps = 10_000
    else:
        raise ValueError(f"preset={preset!r} must be 'paper' or 'quick'")
    model_config = observation_models.StateModelConfig(vae=vae_mlp.MLPVAEConfig(decoder_std=0.25))
    return learner_config, sac_config, model_config, total_env_steps


def build_task(args):
    import jax

    from envs_mjx import pointmass
    from envs_mjx.pointmass_env import PointMassConfig, PointMassEnv
    from experiments.runner.task import Task, final_goal_set_of, jsonable, override_learner_config
    from skewfit_jax import observation_models
    from skewfit_jax.eval_goals import make_eval_goal_set

    learner_config, sac_config, model_config, total_env_steps = preset_configs(args.preset)
    learner_config = override_learner_config(learner_config, args)
    env = PointMassEnv(PointMassConfig(episode_length=learner_config.episode_length))
    eval_goals = make_eval_goal_set(env, jax.random.PRNGKey(10_000 + args.seed), 200)
    final_goal_set, final_goal_set_note = final_goal_set_of(env, args)
    return Task(
        name=TASK, env=env, model=observation_models.make_state_observation_model(model_config),
        learner_config=learner_config, sac_config=sac_config, eval_goals=eval_goals,
        total_env_steps=args.env_steps or total_env_steps, headline_metric="final_distance",
        plot_goal_samples=plot_goal_samples, buffer_metrics=buffer_state_entropy, num_goal_samples=1000,
        final_goal_set=final_goal_set, final_goal_set_note=final_goal_set_note,
        notes={"max_state_entropy": pointmass.max_grid_entropy(),
               "model_config": jsonable(dataclasses.asdict(model_config)),
               "eval_goals": "200 uniform valid positions, cycled 50 per evaluation"},
    )


def main(argv=None):
    args = cli.parse_args(cli.build_parser(TASK, __doc__, DEFAULT_ALPHAS), argv)
    from experiments.runner import host_loop

    return host_loop.main(build_task, args)


if __name__ == "__main__":
    main()
