"""Skew-Fit against MLE on a fixed, imbalanced image set: the paper's Fig. 8 (section E.4).

    python -m experiments.offline_vae --out DIR [--envs 100] [--steps 100] [--epochs 10]
        [--batches-per-epoch 400] [--alpha -0.5] [--seeds 2] [--samples 256]

Data: Visual Door under a policy of uniformly random actions, `--envs` envs from the start
state for `--steps` steps each (reset-free, as the task is): the door is closed in most
frames and open in a few, "heavily biased toward ones that resemble the initial state".
Two VAEs of the Door task's architecture and loss (latent 16, beta 20, release loss) train
on it for the same number of batches of 128:
    MLE        every batch uniform over the set;
    Skew-Fit   the first epoch uniform, then, at the start of each epoch, every image's
               log p̂(x) under the current VAE (importance sampling, K = 10 latents) and
               batches drawn with weights ∝ p̂(x)^alpha (`skewfit_jax.skew`).
No policy is trained (this is the paper's offline experiment).

What a prior sample shows is read off by its nearest neighbour (pixel distance) in an
atlas of frames of known state: the Door env's evaluation-goal sampler (angle and hand
uniform over the goal space). The readout is checked on the data itself (its error is
reported), and a sample is read only if it is recognisable: no farther from its nearest
atlas frame than 99 % of the data frames are from theirs (blurred or broken samples are
not). Reported per method, mean ± std over seeds:
    recognisable_fraction   share of prior samples that are recognisable
    open_fraction        share of the recognisable samples whose door is open (> 0.1 rad)
    angle_entropy        entropy (nats) of their angles binned in 8 bins over 0..0.83 rad
                         (uniform: ln 8 = 2.08)
    training_open_fraction   share of open doors in what the VAE trained on (the data for
                         MLE; for Skew-Fit the last epoch's weighted data)
Writes DIR/offline_vae.json, DIR/prior_samples.npz (the first seed's samples, uint8),
DIR/offline_vae.png (prior samples side by side, as Fig. 8, and the angle histograms; `redraw`
and `python -m experiments.plot_results` draw it again from the two files) and prints one
line per method.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.runner import cli, presets
from skewfit_jax import runtime, skew, vae_conv
from skewfit_jax.eval_goals import make_eval_goal_set

OPEN_ANGLE = 0.1  # rad: a door "open" in the readout
SHOWN_SAMPLES = 64  # prior samples drawn in the figure's grids (the statistics use all --samples)
RECOGNISABLE_QUANTILE = 0.99  # a sample is read only if as near the atlas as 99 % of real frames are
ANGLE_BINS = 8
ANGLE_RANGE = (0.0, 0.83)  # Door's hinge range (envs_mjx.door.ANGLE_RANGE)
METHODS = ("skew_fit", "mle")


def collect_random_policy(env, key: jax.Array, num_envs: int, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (images [num_envs * num_steps, 48, 48, 3] uint8, sim_states [num_envs * num_steps, S]):
    every frame of `num_envs` envs driven by uniform random actions in [-1, 1] from the start
    state, time-major."""

    @jax.jit
    def rollout(key):
        reset_key, action_key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(reset_key, num_envs))

        def step(state, step_key):
            actions = jax.random.uniform(step_key, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            state = jax.vmap(env.step)(state, actions)
            return state, (state.image, state.sim_state)

        _, (images, sim_states) = jax.lax.scan(step, state, jax.random.split(action_key, num_steps))
        return images, sim_states

    images, sim_states = jax.device_get(rollout(key))
    return images.reshape(-1, *images.shape[2:]), sim_states.reshape(-1, sim_states.shape[-1])


def nearest_atlas_frames(atlas: jax.Array, queries: jax.Array, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """atlas [M, 48, 48, 3] and queries [Q, 48, 48, 3] in [0, 1] -> (index [Q] int of the atlas
    frame nearest to each query in Euclidean pixel distance, that distance as an RMS per pixel
    value [Q] float)."""
    flat_atlas = atlas.reshape(atlas.shape[0], -1)
    atlas_norms = jnp.sum(jnp.square(flat_atlas), axis=-1)

    @jax.jit
    def nearest(block, flat_atlas, atlas_norms):  # the atlas as arguments: no large constants in the program
        flat = block.reshape(block.shape[0], -1)
        squared = atlas_norms[None] - 2.0 * flat @ flat_atlas.T + jnp.sum(jnp.square(flat), axis=-1)[:, None]
        index = jnp.argmin(squared, axis=-1)
        return index, jnp.sqrt(jnp.maximum(jnp.min(squared, axis=-1), 0.0) / flat.shape[-1])

    parts = [jax.device_get(nearest(queries[i:i + chunk], flat_atlas, atlas_norms))
             for i in range(0, queries.shape[0], chunk)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _shown(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def angle_statistics(angles: np.ndarray) -> dict:
    """[n] rad -> {"open_fraction", "angle_entropy", "angle_histogram"} (8 bins over 0..0.83);
    for n = 0 (no sample recognisable) the fraction and entropy are None, the histogram zeros."""
    if len(angles) == 0:
        return {"open_fraction": None, "angle_entropy": None, "angle_histogram": [0.0] * ANGLE_BINS}
    counts, _ = np.histogram(np.clip(angles, *ANGLE_RANGE), bins=ANGLE_BINS, range=ANGLE_RANGE)
    shares = counts / max(1, counts.sum())
    nonzero = shares[shares > 0]
    return {"open_fraction": float(np.mean(angles > OPEN_ANGLE)),
            "angle_entropy": float(max(0.0, -np.sum(nonzero * np.log(nonzero)))),
            "angle_histogram": shares.tolist()}


def train(vae, images: jax.Array, key: jax.Array, alpha: float, num_epochs: int, batches_per_epoch: int,
          batch_size: int, num_latent_samples: int = 10, progress=None):
    """One VAE on `images` [N, 48, 48, 3] uint8 -> (params, [num_epochs] per-epoch dicts, last
    epoch's sampling weights [N]). alpha = 0 is MLE (uniform batches throughout); alpha < 0 is
    Skew-Fit: uniform in the first epoch, then weights ∝ p̂(x)^alpha recomputed at each
    epoch's start from the current VAE. `progress(epoch_dict)`, if given, is called after
    each epoch."""
    num_images = images.shape[0]
    valid = jnp.ones((num_images,), bool)

    @jax.jit
    def epoch(params, opt_state, cdf, epoch_key, images):  # images an argument: not a constant of the program
        def one(carry, batch_key):
            params, opt_state = carry
            index_key, loss_key = jax.random.split(batch_key)
            batch = images[skew.sample_indices(index_key, cdf, batch_size)]
            params, opt_state, metrics = vae.vae_train_step(params, opt_state, batch, loss_key)
            return (params, opt_state), metrics["vae_loss"]

        (params, opt_state), losses = jax.lax.scan(one, (params, opt_state),
                                                   jax.random.split(epoch_key, batches_per_epoch))
        return params, opt_state, jnp.mean(losses)

    @jax.jit
    def skew_weights(params, density_key, images):
        log_density = vae.image_log_density(params, images, density_key, num_latent_samples=num_latent_samples)
        return skew.skew_log_weights(log_density, jnp.float32(alpha), valid)

    init_key, key = jax.random.split(key)
    params = vae.init(init_key)
    opt_state = vae.optimizer.init(params)
    log_weights = skew.skew_log_weights(jnp.zeros((num_images,)), jnp.float32(0.0), valid)  # uniform
    history = []
    for index in range(num_epochs):
        epoch_key, density_key, key = jax.random.split(key, 3)
        if alpha != 0.0 and index > 0:
            log_weights = skew_weights(params, density_key, images)
        weights = jnp.exp(log_weights)
        params, opt_state, loss = epoch(params, opt_state, skew.skew_cdf(log_weights), epoch_key, images)
        history.append({"epoch": index, "vae_loss": float(loss),
                        "effective_sample_fraction": float(1.0 / (num_images * jnp.sum(jnp.square(weights))))})
        if progress is not None:
            progress(history[-1])
    return params, history, np.asarray(weights)


def run(args) -> dict:
    from envs_mjx import door

    settings = presets.IMAGE_TASKS["door"]
    env = door.DoorEnv()
    vae = vae_conv.make_conv_vae(vae_conv.ConvVAEConfig(latent_dim=settings.latent_dim, beta=settings.beta))
    start = time.perf_counter()
    images, sim_states = collect_random_policy(env, jax.random.PRNGKey(args.seed), args.envs, args.steps)
    angles = sim_states[:, 3]
    atlas = make_eval_goal_set(env, jax.random.PRNGKey(args.seed + 1), args.atlas_size)
    atlas_images = vae_conv.uint8_to_unit_float(jnp.asarray(atlas.image))
    atlas_angles = np.asarray(atlas.sim_state[:, 3])
    check = np.random.default_rng(args.seed).choice(len(images), size=min(500, len(images)), replace=False)
    check_index, check_distance = nearest_atlas_frames(atlas_images,
                                                       vae_conv.uint8_to_unit_float(jnp.asarray(images[check])))
    readout = atlas_angles[check_index]
    readout_error = np.abs(readout - angles[check])
    recognisable_distance = float(np.quantile(check_distance, RECOGNISABLE_QUANTILE))
    data_seconds = time.perf_counter() - start
    print(f"[offline_vae] {len(images):,} random-policy frames, {angle_statistics(angles)['open_fraction']:.1%} "
          f"with the door open; angle readout error on them: median {np.median(readout_error):.3f} rad "
          f"({data_seconds:.0f}s)", flush=True)

    data_images = jnp.asarray(images)
    results = {method: [] for method in METHODS}
    shown = {}
    for seed in range(args.seeds):
        for method in METHODS:
            alpha = args.alpha if method == "skew_fit" else 0.0
            start = time.perf_counter()

            def progress(epoch, method=method, seed=seed, start=start):
                done = epoch["epoch"] + 1
                elapsed = time.perf_counter() - start
                print(f"[offline_vae]   seed {seed} {method} epoch {done}/{args.epochs}: loss "
                      f"{epoch['vae_loss']:,.0f}, effective sample fraction {epoch['effective_sample_fraction']:.4f}"
                      f"; {elapsed:.0f}s, ETA of this VAE {elapsed / done * (args.epochs - done):.0f}s", flush=True)

            params, history, weights = train(vae, data_images, jax.random.PRNGKey(1000 * (seed + 1)), alpha,
                                             args.epochs, args.batches_per_epoch, args.batch_size, progress=progress)
            samples = vae.sample_prior_images(params, jax.random.PRNGKey(7 + seed), args.samples)
            sample_index, sample_distance = nearest_atlas_frames(atlas_images, samples)
            recognisable = sample_distance <= recognisable_distance
            sample_angles = atlas_angles[sample_index[recognisable]]
            row = {"seed": seed, "alpha": alpha, "train_seconds": time.perf_counter() - start, "history": history,
                   "samples": {"recognisable_fraction": float(np.mean(recognisable)),
                               **angle_statistics(sample_angles)},
                   "training_open_fraction": float(np.sum(weights * (angles > OPEN_ANGLE)))}
            results[method].append(row)
            shown.setdefault(method, np.asarray(samples))
            print(f"[offline_vae] seed {seed} {method:8s}: {row['samples']['recognisable_fraction']:.0%} of "
                  f"{args.samples} prior samples recognisable, {_shown(row['samples']['open_fraction'], '.0%')} of "
                  f"those open, angle entropy {_shown(row['samples']['angle_entropy'], '.2f')} nats, "
                  f"trained on {row['training_open_fraction']:.0%} open ({row['train_seconds']:.0f}s)", flush=True)

    def mean_std(method, field):  # over the seeds that have a value (None: no recognisable sample)
        values = [row["samples"][field] if field in row["samples"] else row[field] for row in results[method]]
        present = [v for v in values if v is not None]
        if not present:
            return {"mean": None, "std": None, "values": values}
        return {"mean": float(np.mean(present)), "std": float(np.std(present)), "values": values}

    summary = {
        "command": "python -m experiments.offline_vae " + " ".join(args.argv),
        "runtime": args.runtime,
        "data": {"frames": len(images), "envs": args.envs, "steps": args.steps, **angle_statistics(angles),
                 "readout_check_frames": len(check), "readout_median_error_rad": float(np.median(readout_error)),
                 "readout_open_agreement": float(np.mean((readout > OPEN_ANGLE) == (angles[check] > OPEN_ANGLE)))},
        "atlas_size": args.atlas_size, "recognisable_rms_distance": recognisable_distance, "alpha": args.alpha, "epochs": args.epochs,
        "batches_per_epoch": args.batches_per_epoch, "batch_size": args.batch_size,
        "methods": {method: {field: mean_std(method, field) for field in
                             ("recognisable_fraction", "open_fraction", "angle_entropy", "training_open_fraction")}
                    for method in METHODS},
        "runs": results,
    }
    with open(os.path.join(args.out, "offline_vae.json"), "w") as f:
        json.dump(summary, f, indent=2)
    np.savez_compressed(os.path.join(args.out, "prior_samples.npz"),
                        **{method: vae_conv.unit_float_to_uint8(jnp.asarray(shown[method][:SHOWN_SAMPLES]))
                           for method in METHODS})
    redraw(args.out)
    for method in METHODS:
        m = summary["methods"][method]
        print(f"[offline_vae] {method:8s}: recognisable {m['recognisable_fraction']['mean']:.0%}, of those open "
              f"{_shown(m['open_fraction']['mean'], '.1%')} ± {_shown(m['open_fraction']['std'], '.1%')}, angle "
              f"entropy {_shown(m['angle_entropy']['mean'], '.2f')} ± {_shown(m['angle_entropy']['std'], '.2f')} nats "
              f"over {args.seeds} seeds (data: {summary['data']['open_fraction']:.1%} open, "
              f"entropy {summary['data']['angle_entropy']:.2f})", flush=True)
    return summary


def redraw(folder: str, out_path: str | None = None) -> str:
    """Draws `folder`'s offline_vae.json and prior_samples.npz (a run of this module) into
    `out_path` (default folder/offline_vae.png): the first seed's prior samples of each method
    as grids (Fig. 8 a and b) and the angle histograms of the data and of each method's
    samples (mean over seeds). Returns the path."""
    with open(os.path.join(folder, "offline_vae.json")) as f:
        summary = json.load(f)
    with np.load(os.path.join(folder, "prior_samples.npz")) as samples:
        shown = {method: samples[method].astype(np.float32) / 255.0 for method in METHODS}
    out_path = out_path or os.path.join(folder, "offline_vae.png")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def grid(images, columns=8):
        rows = int(np.ceil(len(images) / columns))
        canvas = np.ones((rows * 50, columns * 50, 3))
        for i, image in enumerate(images):
            r, c = divmod(i, columns)
            canvas[r * 50 + 1:r * 50 + 49, c * 50 + 1:c * 50 + 49] = np.clip(image, 0, 1)
        return canvas

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), gridspec_kw={"width_ratios": [1, 1, 1.1]})
    for ax, method, label in zip(axes, METHODS, ("(a) Skew-Fit", "(b) MLE")):
        ax.imshow(grid(shown[method][:SHOWN_SAMPLES]))
        stats = summary["methods"][method]
        ax.set_title(f"{label}: prior samples\n{stats['recognisable_fraction']['mean']:.0%} recognisable, "
                     f"{_shown(stats['open_fraction']['mean'], '.0%')} of those open", fontsize=9)
        ax.axis("off")
    bins = np.linspace(*ANGLE_RANGE, ANGLE_BINS + 1)
    centres = (bins[:-1] + bins[1:]) / 2
    width = (bins[1] - bins[0]) / 4
    series = [("random-policy data", summary["data"]["angle_histogram"])]
    series += [(name, np.mean([row["samples"]["angle_histogram"] for row in summary["runs"][method]], axis=0))
               for method, name in zip(METHODS, ("Skew-Fit samples", "MLE samples"))]
    for k, (name, shares) in enumerate(series):
        axes[2].bar(centres + (k - 1) * width, shares, width=width, label=name)
    axes[2].set_xlabel("door angle (rad); samples: the recognisable ones,\nread off their nearest atlas frame",
                       fontsize=9)
    axes[2].set_ylabel("share")
    axes[2].legend(fontsize=8)
    fig.suptitle(f"Visual Door, VAE trained offline on {summary['data']['frames']:,} random-policy frames "
                 f"(alpha {summary['alpha']}, {summary['epochs']} x {summary['batches_per_epoch']} batches)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))  # room for the suptitle
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.offline_vae", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--envs", type=int, default=100, help="random-policy envs (100)")
    parser.add_argument("--steps", type=int, default=100, help="steps per env (100: one Door episode)")
    parser.add_argument("--epochs", type=int, default=16)
    parser.add_argument("--batches-per-epoch", type=int, default=400)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--alpha", type=float, default=presets.IMAGE_TASKS["door"].alpha,
                        help="Skew-Fit's exponent, in [-1, 0) (default: Door's, -0.5)")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--samples", type=int, default=256,
                        help=f"prior samples per VAE read for the statistics (256; the figure shows {SHOWN_SAMPLES})")
    parser.add_argument("--atlas-size", type=int, default=2000, help="frames of known state for the readout")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and the atlas")
    parser.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    args = parser.parse_args(argv)
    cli.require_at_least(parser, args, {"envs": 1, "steps": 1, "epochs": 2, "batches_per_epoch": 1, "batch_size": 1,
                                        "seeds": 1, "samples": 1, "atlas_size": 1})
    if not -1.0 <= args.alpha < 0.0:
        parser.error(f"--alpha={args.alpha} must be in [-1, 0): 0 is MLE, which always runs beside it")
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    args.runtime = runtime.configure_jax(args.matmul_precision)
    os.makedirs(args.out, exist_ok=True)
    return run(args)


if __name__ == "__main__":
    main()
