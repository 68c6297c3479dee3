"""Skew-Fit vs RIG on Visual Pusher (paper Fig. 2, α sweep Fig. 10b; SPEC §1.6, §2).

    python -m experiments.pusher --out results/pusher [--preset quick] [--seeds 3] [--alpha -1 0]

Puck pushing from 48×48 images: latent dim 4, beta 20, alpha -1, VAE schedule 2,
exploration and relabelled goals from the VAE prior N(0, I), 1,000 epochs of 500 steps,
headline metric: final puck distance (m) on goals uniform in the goal box.
Presets and outputs: `experiments.common` (`image_task_configs`, module docstring).
"""

from envs_mjx.pusher import PusherConfig, PusherEnv
from experiments import common

SETTINGS = common.ImageTaskSettings(
    name="pusher", episode_length=50, beta=20.0, latent_dim=4, alpha=-1.0, vae_schedule_number=2,
    goal_source="prior", epochs=1000, headline_metric="final_puck_distance",
    release_eval_episodes=10, release_eval_goals="fresh")


def build_task(args) -> common.Task:
    return common.build_image_task(SETTINGS, PusherEnv, PusherConfig, args)


def main(argv=None):
    return common.main(build_task, common.add_image_task_arguments(common.build_parser(SETTINGS.name, __doc__, [SETTINGS.alpha, 0.0])), argv)


if __name__ == "__main__":
    main()
