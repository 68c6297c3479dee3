"""What the density pass in bfloat16 changes: log p̂(x) and the skew weights, against float32.

    python -m experiments.diagnostics.density_precision --out DIR [--envs 20] [--steps 100]
        [--goal-frames 1000] [--batches 1500] [--latent-samples 10] [--seed 0]

Images: Visual Door under uniformly random actions (`--envs` envs × `--steps` steps from the
start: mostly a closed door, as early in training) and `--goal-frames` frames of the goal
space (door angle and hand uniform: as a state-covering buffer holds), so log p̂ spans both
common and rare images. A VAE of the Door settings (latent 16, beta 20, release loss) trains
on them uniformly for `--batches` batches of 128. Then the importance-sampled log p̂ of every
image (K = `--latent-samples`, `vae_conv.image_log_density`) with the encoder and decoder in
float32 and in bfloat16 (`--density-dtype bfloat16` of the image tasks), with the same key,
for both density estimators (logmeanexp, the paper; mean_log_weight, the release). Reported
per estimator, bfloat16 against float32:
    |Δ log p̂| (nats): mean, 99th percentile and max, beside the spread of log p̂ itself;
    rank correlation (Spearman) of log p̂;
    for alpha = -0.5 and -1: the total-variation distance between the normalised skew
    weights p̂^alpha and the largest |Δ log weight|.
The reference for every figure is the estimator's own noise: the same float32 pass with a
second key (a refresh draws new latents every time). Also the wall time of one pass on this
backend for each dtype (median of 3; bfloat16 pays off on GPU tensor cores, not on a CPU).
Writes DIR/density_precision.json and prints one line per estimator and comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import offline_vae
from experiments.runner import cli, presets
from skewfit_jax import runtime, skew, vae_conv
from skewfit_jax.eval_goals import make_eval_goal_set

ALPHAS = (-0.5, -1.0)
TIMED_PASSES = 3


def ranks(values: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(values, kind="stable"), kind="stable").astype(np.float64)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation of two [N] arrays (no ties expected in float log-densities)."""
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def normalised_weights(log_density: np.ndarray, alpha: float) -> np.ndarray:
    """p̂^alpha normalised over all images (`skew.skew_log_weights`), float64 [N]."""
    valid = jnp.ones(log_density.shape, bool)
    return np.exp(np.asarray(skew.skew_log_weights(jnp.asarray(log_density), jnp.float32(alpha), valid), np.float64))


def compare(reference: np.ndarray, other: np.ndarray) -> dict:
    """How far `other` log p̂ [N] is from `reference` [N], and their skew weights."""
    difference = np.abs(other.astype(np.float64) - reference.astype(np.float64))
    result = {"abs_difference_mean": float(difference.mean()),
              "abs_difference_p99": float(np.quantile(difference, 0.99)),
              "abs_difference_max": float(difference.max()), "spearman": spearman(reference, other), "weights": {}}
    for alpha in ALPHAS:
        w_ref, w_other = normalised_weights(reference, alpha), normalised_weights(other, alpha)
        result["weights"][str(alpha)] = {
            "total_variation": float(0.5 * np.abs(w_ref - w_other).sum()),
            "max_abs_log_ratio": float(np.abs(np.log(w_other) - np.log(w_ref)).max())}
    return result


def summary_line(name: str, result: dict) -> str:
    weights = ", ".join(f"alpha {alpha}: TV {w['total_variation']:.2e}, max |Δ log w| {w['max_abs_log_ratio']:.3f}"
                        for alpha, w in result["weights"].items())
    return (f"{name}: |Δ log p̂| mean {result['abs_difference_mean']:.4f} / p99 {result['abs_difference_p99']:.4f} / "
            f"max {result['abs_difference_max']:.4f} nats, Spearman {result['spearman']:.6f}; {weights}")


def timed(fn, *args) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(TIMED_PASSES):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def run(args) -> dict:
    from envs_mjx import door

    settings = presets.IMAGE_TASKS["door"]
    env = door.DoorEnv()
    vae = vae_conv.make_conv_vae(vae_conv.ConvVAEConfig(latent_dim=settings.latent_dim, beta=settings.beta))
    start = time.perf_counter()
    random_images, _ = offline_vae.collect_random_policy(env, jax.random.PRNGKey(args.seed), args.envs, args.steps)
    goal_images = np.asarray(make_eval_goal_set(env, jax.random.PRNGKey(args.seed + 1), args.goal_frames).image)
    images = jnp.asarray(np.concatenate([random_images, goal_images]))
    print(f"[density_precision] {len(random_images):,} random-policy frames + {len(goal_images):,} goal-space frames "
          f"({time.perf_counter() - start:.0f}s)", flush=True)

    start = time.perf_counter()
    params, history, _ = offline_vae.train(vae, images, jax.random.PRNGKey(args.seed + 2), 0.0, 1, args.batches,
                                           args.batch_size)
    train_seconds = time.perf_counter() - start
    print(f"[density_precision] VAE: {args.batches} batches of {args.batch_size}, final loss "
          f"{history[-1]['vae_loss']:,.0f} ({train_seconds:.0f}s)", flush=True)

    key, second_key = jax.random.PRNGKey(args.seed + 3), jax.random.PRNGKey(args.seed + 4)
    results = {}
    for estimator in ("logmeanexp", "mean_log_weight"):
        passes = {dtype: jax.jit(lambda p, x, k, dtype=dtype, estimator=estimator: vae.image_log_density(
            p, x, k, num_latent_samples=args.latent_samples, estimator=estimator, compute_dtype=dtype))
            for dtype in vae_conv.DENSITY_DTYPES}
        float32 = np.asarray(passes["float32"](params, images, key))
        bfloat16 = np.asarray(passes["bfloat16"](params, images, key))
        second_key_float32 = np.asarray(passes["float32"](params, images, second_key))
        if not (np.all(np.isfinite(float32)) and np.all(np.isfinite(bfloat16))):
            raise RuntimeError(f"{estimator}: a non-finite log-density (float32 {np.sum(~np.isfinite(float32))}, "
                               f"bfloat16 {np.sum(~np.isfinite(bfloat16))} images)")
        results[estimator] = {
            "log_density": {"mean": float(float32.mean()), "std": float(float32.std()),
                            "min": float(float32.min()), "max": float(float32.max())},
            "bfloat16_vs_float32": compare(float32, bfloat16),
            "second_key_vs_float32": compare(float32, second_key_float32),
            "pass_seconds": {dtype: timed(fn, params, images, key) for dtype, fn in passes.items()},
        }
        row = results[estimator]
        print(f"[density_precision] {estimator}: log p̂ {row['log_density']['mean']:,.1f} ± "
              f"{row['log_density']['std']:,.1f} nats over {images.shape[0]:,} images; one pass "
              + ", ".join(f"{dtype} {seconds:.2f}s" for dtype, seconds in row["pass_seconds"].items())
              + f" ({jax.default_backend()})", flush=True)
        print(f"[density_precision]   {summary_line('bfloat16 vs float32', row['bfloat16_vs_float32'])}", flush=True)
        print(f"[density_precision]   {summary_line('second key vs first (noise)', row['second_key_vs_float32'])}",
              flush=True)
    summary = {"args": {k: v for k, v in vars(args).items() if k != "runtime"}, "runtime": args.runtime,
               "images": {"random_policy": int(len(random_images)), "goal_space": int(len(goal_images))},
               "vae": {"batches": args.batches, "batch_size": args.batch_size, "final_loss": history[-1]["vae_loss"],
                       "train_seconds": train_seconds},
               "latent_samples": args.latent_samples, "estimators": results}
    with open(os.path.join(args.out, "density_precision.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.density_precision", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--envs", type=int, default=20, help="random-policy envs (20)")
    parser.add_argument("--steps", type=int, default=100, help="steps per env (100: one Door episode)")
    parser.add_argument("--goal-frames", type=int, default=1000, help="frames of the goal space (1000)")
    parser.add_argument("--batches", type=int, default=1500, help="VAE training batches (1500)")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--latent-samples", type=int, default=10, help="K of the importance sampling (10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    args = parser.parse_args(argv)
    cli.require_at_least(parser, args, {"envs": 1, "steps": 1, "goal_frames": 1, "batches": 1, "batch_size": 1,
                                        "latent_samples": 1})
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    args.runtime = runtime.configure_jax(args.matmul_precision)
    os.makedirs(args.out, exist_ok=True)
    return run(args)


if __name__ == "__main__":
    main()
