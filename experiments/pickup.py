"""Skew-Fit vs RIG on Visual Pickup (paper Fig. 2, exploration pickups Fig. 5; SPEC §1.6, §2).

    python -m experiments.pickup --out results/pickup [--preset quick] [--seeds 3] [--alpha -1 0]

Cube pickup from 48×48 images: latent dim 16, beta 30, alpha -1, VAE schedule 2,
exploration and relabelled goals from the skewed replay buffer, 750 epochs of 500 steps,
headline metric: final object distance (m) on goals with the cube 75 % in the air.
Presets and outputs: `experiments.common` (`image_task_configs`, module docstring).
"""

from envs_mjx.pickup import PickupConfig, PickupEnv
from experiments import common

SETTINGS = common.ImageTaskSettings(
    name="pickup", episode_length=50, beta=30.0, latent_dim=16, alpha=-1.0, vae_schedule_number=2,
    goal_source="skewed_buffer", epochs=750, headline_metric="final_object_distance",
    release_eval_episodes=10, release_eval_goals="sample", release_eval_set_size=500)


def build_task(args) -> common.Task:
    return common.build_image_task(SETTINGS, PickupEnv, PickupConfig, args)


def main(argv=None):
    return common.main(build_task, common.add_image_task_arguments(common.build_parser(SETTINGS.name, __doc__, [SETTINGS.alpha, 0.0])), argv)


if __name__ == "__main__":
    main()
