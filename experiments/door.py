"""Skew-Fit vs RIG on Visual Door (paper Fig. 2; α sweep Fig. 10a).

    python -m experiments.door --out results/door [--preset quick] [--seeds 3] [--alpha -0.5 0]
                               [--protocol paper|release]

Reset-free door opening from 48×48 images: latent dim 16, beta 20, alpha -0.5, VAE
schedule 1, exploration goals from the skewed replay buffer, 170 epochs of 500 steps,
headline metric: final door-angle difference (rad) on presampled goals.
Settings and presets: `experiments.runner.presets`; outputs: `experiments.runner.host_loop`.
"""

from experiments.runner import presets

SETTINGS = presets.IMAGE_TASKS["door"]


def build_task(args):
    return presets.build_image_task("door", args)


def main(argv=None):
    return presets.main("door", __doc__, argv)


if __name__ == "__main__":
    main()
