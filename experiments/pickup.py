"""Skew-Fit vs RIG on Visual Pickup (paper Fig. 2; pickups during exploration Fig. 5).

    python -m experiments.pickup --out results/pickup [--preset quick] [--seeds 3] [--alpha -1 0]
                                 [--protocol paper|release]

Grasping and lifting a cube from 48×48 images: latent dim 16, beta 30, alpha -1, VAE
schedule 2, exploration goals from the skewed replay buffer, 750 epochs of 500 steps,
headline metric: final object distance (m) on presampled goals (75 % in the air).
Settings and presets: `experiments.runner.presets`; outputs: `experiments.runner.host_loop`.
"""

from experiments.runner import presets

SETTINGS = presets.IMAGE_TASKS["pickup"]


def build_task(args):
    return presets.build_image_task("pickup", args)


def main(argv=None):
    return presets.main("pickup", __doc__, argv)


if __name__ == "__main__":
    main()
