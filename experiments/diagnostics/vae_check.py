"""Does the conv VAE carry information on a task's frames? Loss conventions side by side.

    python -m experiments.diagnostics.vae_check --out DIR [--task pusher|door|pickup]
        [--conventions release_as_run per_pixel_mean] [--decoder-outputs clamp sigmoid]
        [--beta B] [--batches 1000]
        [--batch-size 128] [--images 2000] [--alpha A]

Data: `--images` frames of the task's goal distribution (the env's evaluation-goal sampler:
hand and object spread over the goal space, i.e. what a state-covering policy visits),
made deliberately IMBALANCED the way an exploration buffer is: the first 10 % of the
distinct frames ("common") are stored 10 times each, the other 90 % ("rare") once.
For each loss convention × decoder output (`skewfit_jax.vae_conv`) the paper's conv VAE trains `--batches`
Adam steps on uniform batches, then reports:
    kl                    mean KL(q(z|x) || N(0, I)), nats (posterior collapse: ~0)
    reconstruction_mse    per pixel value, posterior-mean reconstructions
    data_mse_to_mean      per pixel value, of the data to its mean image (what a collapsed
                          VAE reconstructs)
    active_latent_dims    latent dims whose posterior mean varies over the data more than
                          the posterior noise (Var_x mu(x) > E_x sigma²(x))
    prior_sample_spread   mean pairwise RMS difference of 16 decoded prior samples
    data_spread           the same for 16 data frames
    log_density_std       std of log p̂(x) over the buffer (the skew signal)
    skew_effective_sample_fraction   1 / (N Σ w²) of w ∝ p̂^alpha over the buffer
    rare_to_common_weight_per_copy   mean weight of a rare copy / of a common copy
                                     (Skew-Fit needs > 1: rare states up-weighted)
Writes DIR/vae_check.json and DIR/vae_check.png (rows per convention: data,
reconstructions, prior samples). Prints one line per convention.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from skewfit_jax import runtime, skew, vae_conv
from skewfit_jax.eval_goals import make_eval_goal_set

TASK_SETTINGS = {"pusher": (4, 20.0, -1.0), "door": (16, 20.0, -0.5), "pickup": (16, 30.0, -1.0)}


def make_env(task: str):
    from envs_mjx import door, pickup, pusher

    return {"pusher": pusher.PusherEnv, "door": door.DoorEnv, "pickup": pickup.PickupEnv}[task]()


def imbalanced_buffer(distinct: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """distinct [M, 48, 48, 3] uint8 -> (buffer [~1.9 M, ...], is_common [~1.9 M] bool):
    the first M // 10 frames 10 times each, the rest once."""
    num_common = max(1, distinct.shape[0] // 10)
    common = np.repeat(distinct[:num_common], 10, axis=0)
    buffer = np.concatenate([common, distinct[num_common:]])
    is_common = np.concatenate([np.ones(len(common), bool), np.zeros(distinct.shape[0] - num_common, bool)])
    return buffer, is_common


def _spread(images: jax.Array) -> float:
    """Mean pairwise RMS difference of [n, 48, 48, 3] float images."""
    flat = images.reshape(images.shape[0], -1)
    diffs = jnp.sqrt(jnp.mean(jnp.square(flat[:, None] - flat[None]), axis=-1))
    n = flat.shape[0]
    return float(jnp.sum(diffs) / (n * (n - 1)))


def train_and_measure(buffer: np.ndarray, is_common: np.ndarray, convention: str, beta: float, latent_dim: int,
                      alpha: float, num_batches: int, batch_size: int, seed: int = 0,
                      decoder_output: str = "sigmoid") -> tuple[dict, dict]:
    """Train one VAE; returns (metrics, images for the figure)."""
    vae = vae_conv.make_conv_vae(vae_conv.ConvVAEConfig(latent_dim=latent_dim, beta=beta,
                                                        loss_convention=convention, decoder_output=decoder_output))
    images = jnp.asarray(buffer)
    num = images.shape[0]

    @jax.jit
    def train(params, opt_state, key):
        def one(carry, step_key):
            params, opt_state = carry
            index_key, loss_key = jax.random.split(step_key)
            batch = images[jax.random.randint(index_key, (batch_size,), 0, num)]
            params, opt_state, metrics = vae.vae_train_step(params, opt_state, batch, loss_key)
            return (params, opt_state), metrics

        (params, opt_state), metrics = jax.lax.scan(one, (params, opt_state), jax.random.split(key, num_batches))
        return params, opt_state, jax.tree.map(lambda m: m[-50:].mean(), metrics)

    key = jax.random.PRNGKey(seed)
    params = vae.init(key)
    start = time.perf_counter()
    params, _, train_metrics = jax.block_until_ready(train(params, vae.optimizer.init(params), key))
    train_seconds = time.perf_counter() - start

    mean, log_var = jax.jit(vae.encode)(params, images)
    kl = float(jnp.mean(0.5 * jnp.sum(jnp.exp(log_var) + jnp.square(mean) - 1.0 - log_var, axis=-1)))
    reconstructions = jax.jit(vae.decode)(params, mean)
    data = vae_conv.uint8_to_unit_float(images)
    log_density = jax.jit(vae.image_log_density, static_argnames=("chunk_size",))(
        params, images, jax.random.PRNGKey(seed + 1), chunk_size=256)
    valid = jnp.ones((num,), bool)
    weights = np.asarray(jnp.exp(skew.skew_log_weights(log_density, jnp.float32(alpha), valid)))
    prior_samples = vae.sample_prior_images(params, jax.random.PRNGKey(seed + 2), 16)
    shown = np.linspace(0, num - 1, 16).astype(int)
    metrics = {
        "convention": convention,
        "decoder_output": decoder_output,
        "beta": beta,
        "latent_dim": latent_dim,
        "batches": num_batches,
        "batch_size": batch_size,
        "train_seconds": train_seconds,
        "final_train_loss": float(train_metrics["vae_loss"]),
        "kl": kl,
        "reconstruction_mse": float(jnp.mean(jnp.square(reconstructions - data))),
        "data_mse_to_mean": float(jnp.mean(jnp.square(data - data.mean(axis=0)))),
        "active_latent_dims": int(jnp.sum(jnp.var(mean, axis=0) > jnp.mean(jnp.exp(log_var), axis=0))),
        "prior_sample_spread": _spread(prior_samples),
        "data_spread": _spread(data[shown]),
        "log_density_mean": float(jnp.mean(log_density)),
        "log_density_std": float(jnp.std(log_density)),
        "alpha": alpha,
        "skew_effective_sample_fraction": float(1.0 / (num * np.sum(np.square(weights)))),
        "rare_to_common_weight_per_copy": float(weights[~is_common].mean() / weights[is_common].mean()),
    }
    figure = {"data": np.asarray(data[shown]), "reconstructions": np.asarray(reconstructions[shown]),
              "prior_samples": np.asarray(prior_samples)}
    return metrics, figure


def plot(path: str, figures: dict[str, dict], title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(name, kind) for name in figures for kind in ("data", "reconstructions", "prior_samples")]
    fig, axes = plt.subplots(len(rows), 16, figsize=(16 * 0.8, len(rows) * 0.85 + 0.4), squeeze=False)
    for r, (name, kind) in enumerate(rows):
        for j in range(16):
            axes[r, j].imshow(np.clip(figures[name][kind][j], 0, 1))
            axes[r, j].set_xticks([])
            axes[r, j].set_yticks([])
        axes[r, 0].set_ylabel(f"{name}\n{kind}", fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.vae_check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--task", choices=list(TASK_SETTINGS), default="pusher")
    parser.add_argument("--conventions", nargs="+", default=["release_as_run", "per_pixel_mean"],
                        choices=list(vae_conv.LOSS_CONVENTIONS))
    parser.add_argument("--decoder-outputs", nargs="+", default=["sigmoid"], choices=list(vae_conv.DECODER_OUTPUTS),
                        help="every convention is trained with each of these decoder outputs")
    parser.add_argument("--beta", type=float, default=None,
                        help="KL weight (default: the task's, docs/settings.md 'Per-task settings')")
    parser.add_argument("--alpha", type=float, default=None, help="skew exponent (default: the task's)")
    parser.add_argument("--batches", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--images", type=int, default=2000, help="distinct frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    args = parser.parse_args(argv)
    for name in ("batches", "batch_size", "images"):
        if getattr(args, name) < (20 if name == "images" else 1):
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} is too small")
    latent_dim, task_beta, task_alpha = TASK_SETTINGS[args.task]
    beta = task_beta if args.beta is None else args.beta
    alpha = task_alpha if args.alpha is None else args.alpha
    if not -1.0 <= alpha <= 0.0:
        parser.error(f"--alpha={alpha} is outside [-1, 0]")
    if beta < 0:
        parser.error(f"--beta={beta} must be >= 0")
    settings = runtime.configure_jax(args.matmul_precision)
    os.makedirs(args.out, exist_ok=True)

    start = time.perf_counter()
    goals = make_eval_goal_set(make_env(args.task), jax.random.PRNGKey(args.seed + 100), args.images)
    buffer, is_common = imbalanced_buffer(np.asarray(goals.image))
    print(f"[vae_check] {args.task}: {args.images} distinct frames -> buffer of {len(buffer)} "
          f"({is_common.sum()} common copies) in {time.perf_counter() - start:.1f}s", flush=True)
    results, figures = [], {}
    variants = [(c, d) for c in args.conventions for d in args.decoder_outputs]
    for convention, decoder_output in variants:
        metrics, figure = train_and_measure(buffer, is_common, convention, beta, latent_dim, alpha, args.batches,
                                            args.batch_size, args.seed, decoder_output)
        results.append(metrics)
        name = convention if len(args.decoder_outputs) == 1 else f"{convention}/{decoder_output}"
        figures[name] = figure
        print(f"[vae_check] {name:22s} beta={beta:g}: KL {metrics['kl']:.3f} nats, "
              f"active dims {metrics['active_latent_dims']}/{latent_dim}, recon MSE "
              f"{metrics['reconstruction_mse']:.5f} (data to mean {metrics['data_mse_to_mean']:.5f}), "
              f"prior spread {metrics['prior_sample_spread']:.4f} (data {metrics['data_spread']:.4f}), "
              f"log p̂ std {metrics['log_density_std']:.2f}, ESS {metrics['skew_effective_sample_fraction']:.3f}, "
              f"rare/common weight {metrics['rare_to_common_weight_per_copy']:.2f} "
              f"({metrics['train_seconds']:.0f}s)", flush=True)
    summary = {"task": args.task, "args": vars(args), "runtime": settings, "buffer_size": int(len(buffer)),
               "results": results}
    with open(os.path.join(args.out, "vae_check.json"), "w") as f:
        json.dump(summary, f, indent=2)
    plot(os.path.join(args.out, "vae_check.png"), figures,
         f"{args.task}: conv VAE, beta={beta:g}, {args.batches} batches of {args.batch_size}")
    print(f"[vae_check] wrote {args.out}/vae_check.json and vae_check.png", flush=True)
    return summary


if __name__ == "__main__":
    main()
