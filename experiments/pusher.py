"""Skew-Fit vs RIG on Visual Pusher (paper Fig. 2; α sweep Fig. 10b).

    python -m experiments.pusher --out results/pusher [--preset quick] [--seeds 3] [--alpha -1 0]
                                 [--protocol paper|release]

Puck pushing from 48×48 images: latent dim 4, beta 20, alpha -1, VAE schedule 2,
exploration goals from the VAE prior N(0, I), 1,000 epochs of 500 steps, headline
metric: final puck distance (m) on goals uniform in the goal box.
Settings and presets: `experiments.runner.presets`; outputs: `experiments.runner.host_loop`.
"""

from experiments.runner import presets

SETTINGS = presets.IMAGE_TASKS["pusher"]


def build_task(args):
    return presets.build_image_task("pusher", args)


def main(argv=None):
    return presets.main("pusher", __doc__, argv)


if __name__ == "__main__":
    main()
