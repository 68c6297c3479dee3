"""Skew-Fit vs RIG on Visual Door (paper Fig. 2, α sweep Fig. 10a; SPEC §1.6, §2).

    python -m experiments.door --out results/door [--preset quick] [--seeds 3] [--alpha -0.5 0]

Reset-free door opening from 48×48 images: latent dim 16, beta 20, alpha -0.5, VAE
schedule 1, exploration and relabelled goals from the skewed replay buffer, 170 epochs
of 500 steps, headline metric: final door-angle difference (rad) on presampled goals.
Presets and outputs: `experiments.common` (`image_task_configs`, module docstring).
"""

from envs_mjx.door import DoorConfig, DoorEnv
from experiments import common

SETTINGS = common.ImageTaskSettings(
    name="door", episode_length=100, beta=20.0, latent_dim=16, alpha=-0.5, vae_schedule_number=1,
    goal_source="skewed_buffer", epochs=170, headline_metric="final_angle_difference",
    release_eval_episodes=5, release_eval_goals="sample", release_eval_set_size=1000)


def build_task(args) -> common.Task:
    return common.build_image_task(SETTINGS, DoorEnv, DoorConfig, args)


def main(argv=None):
    return common.main(build_task, common.add_image_task_arguments(common.build_parser(SETTINGS.name, __doc__, [SETTINGS.alpha, 0.0])), argv)


if __name__ == "__main__":
    main()
