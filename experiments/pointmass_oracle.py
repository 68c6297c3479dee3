"""Skew-Fit vs MLE goal distributions on the point-mass corridor with an oracle reacher (paper Fig. 6).

    python -m experiments.pointmass_oracle --out results/pointmass_oracle

Every (alpha, seed) pair runs in ONE jitted program: `vmap` over alpha and seeds,
`lax.scan` over iterations; the host calls it chunk by chunk only to print progress.
Writes to --out:
    summary.json         max entropy, mean entropy per iteration per method, wall/compile time, config
    entropy.csv          one row per (iteration, alpha, seed)
    entropy.png          visited-state entropy vs iteration, mean ± std over seeds (Fig. 6 right)
    visited_states.png   scatter of the visited states at a few iterations, seed 0 (Fig. 6 left)

SIGINT / SIGTERM: while compiling the process ends at once (nothing is written); while
iterating, the call in flight finishes, the files above are written for the iterations
done (summary.json says `"stopped_after_iterations"`) and the process exits 128 + signal.
The oracle keeps no checkpoints: a stopped run is started again, not resumed.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time

import jax
import numpy as np

from envs_mjx import pointmass
from skewfit_jax import oracle, runtime, vae_mlp

ENTROPY_TARGET = 7.4


def corridor_problem() -> oracle.OracleProblem:
    """The paper's point-mass corridor (E.3): start corner, oracle reacher, 60 × 60 grid entropy."""
    return oracle.OracleProblem(start=tuple(float(v) for v in pointmass.START), reach=pointmass.oracle_reach,
                                entropy=lambda states, weights: pointmass.grid_entropy(states, weights=weights))


def method_name(alpha: float) -> str:
    return "mle" if alpha == 0.0 else ("skewfit" if alpha == -0.5 else f"alpha_{alpha:g}")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--alpha", type=float, nargs="+", default=[-0.5, 0.0], help="skew exponents in [-1, 0]; 0 = MLE")
    p.add_argument("--num-states", type=int, default=10_000, help="states collected per iteration (paper: 10,000)")
    p.add_argument("--buffer-capacity", type=int, default=10_000,
                   help="states the model is fit on: 10,000 = this iteration's (the paper, Eq. 2 / E.3; default); "
                        "a multiple keeps a FIFO of that many iterations' states (100,000: the last 10)")
    p.add_argument("--epochs", type=int, default=100, help="epochs of VAE training per iteration (paper: 100)")
    p.add_argument("--batch-size", type=int, default=500, help="VAE batch size (paper: 500)")
    p.add_argument("--latent-dim", type=int, default=16)
    p.add_argument("--decoder-std", type=float, default=0.25, help="fixed Gaussian decoder std, in standardised units")
    p.add_argument("--num-latent-samples", type=int, default=10, help="K for the importance-sampled density")
    p.add_argument("--density-estimator", choices=["logmeanexp", "mean_log_weight"], default="logmeanexp")
    p.add_argument("--goals", choices=["sample", "decoder_mean"], default="sample",
                   help="goals are samples of p_phi (with decoder noise) or decoder means")
    p.add_argument("--iterations-per-call", type=int, default=5, help="iterations per jitted call (progress granularity)")
    p.add_argument("--snapshots", type=int, nargs="+", default=None, help="iterations to scatter-plot")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--matmul-precision", default="highest")
    args = p.parse_args(argv)
    for name in ("iterations", "seeds", "iterations_per_call"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if len(set(args.alpha)) != len(args.alpha):
        p.error(f"--alpha={args.alpha} has duplicates")
    for a in args.alpha:
        if not (-1.0 <= a <= 0.0):
            p.error(f"--alpha contains {a}, outside the allowed range [-1, 0]")
    if args.iterations % args.iterations_per_call:
        p.error(f"--iterations={args.iterations} must be a multiple of --iterations-per-call={args.iterations_per_call}")
    return args


def build_config(args) -> oracle.OracleConfig:
    try:
        return oracle.OracleConfig(
            num_states=args.num_states,
            buffer_capacity=args.buffer_capacity,
            epochs_per_iteration=args.epochs,
            batch_size=args.batch_size,
            num_latent_samples=args.num_latent_samples,
            density_estimator=args.density_estimator,
            goals_with_decoder_noise=args.goals == "sample",
            vae=vae_mlp.MLPVAEConfig(latent_dim=args.latent_dim, decoder_std=args.decoder_std),
        )
    except ValueError as error:
        raise SystemExit(f"invalid configuration: {error}") from None


def run(args) -> dict:
    from experiments.runner.run_folder import Stopped, StopSignals

    with StopSignals(report=lambda line: print(f"[pointmass_oracle] {line}", flush=True)) as stop:
        stop.at_once(lambda name: f"stopped by {name} while compiling; nothing was written")
        try:
            return _run(args, stop)
        except Stopped as stopped:
            raise SystemExit(stopped.exit_status) from None


def _run(args, stop) -> dict:
    from experiments.runner.run_folder import Stopped, signal_name

    os.makedirs(args.out, exist_ok=True)
    settings = runtime.configure_jax(args.matmul_precision)
    config = build_config(args)
    snapshots = sorted(set(args.snapshots or _default_snapshots(args.iterations)))
    if snapshots[0] < 0 or snapshots[-1] >= args.iterations:
        raise SystemExit(f"--snapshots={snapshots} must lie in [0, {args.iterations - 1}]")
    names = [method_name(a) for a in args.alpha]
    print(f"[pointmass_oracle] {len(args.alpha)} alphas x {args.seeds} seeds, {args.iterations} iterations, "
          f"{config.steps_per_iteration} VAE steps/iteration, backend={settings['backend']}", flush=True)

    problem = corridor_problem()
    carry = oracle.init_grid(jax.random.key(args.seed), args.alpha, args.seeds, config, problem)
    run_chunk = oracle.make_run_chunk(config, problem, args.iterations_per_call)
    t_compile = time.perf_counter()
    compiled = run_chunk.lower(carry).compile()
    compile_seconds = time.perf_counter() - t_compile

    entropy = np.zeros((len(args.alpha), args.seeds, args.iterations))
    rows, snapshot_states = [], {}
    t_start = time.perf_counter()
    in_flight = "the first call is running"
    stop.deferred(lambda: in_flight, lambda: "the oracle keeps no checkpoints: nothing was written",
                  then="the files are written for the iterations done")
    done = 0
    for chunk_start in range(0, args.iterations, args.iterations_per_call):
        in_flight = f"iterations {chunk_start + 1}-{chunk_start + args.iterations_per_call} are running"
        carry, out = compiled(carry)
        out = jax.device_get(out)
        _check_finite(out, chunk_start)
        for offset in range(args.iterations_per_call):
            it = chunk_start + offset
            entropy[:, :, it] = out.visited_entropy[:, :, offset]
            for a, alpha in enumerate(args.alpha):
                for s in range(args.seeds):
                    rows.append({
                        "iteration": it, "method": names[a], "alpha": alpha, "seed": s,
                        "visited_entropy": float(out.visited_entropy[a, s, offset]),
                        "skewed_buffer_entropy": float(out.skewed_entropy[a, s, offset]),
                        "vae_loss": float(out.vae_loss[a, s, offset]),
                        "effective_sample_fraction": float(out.effective_sample_fraction[a, s, offset]),
                    })
            if it in snapshots:
                snapshot_states[it] = np.asarray(out.visited_states[:, 0, offset])
        done = chunk_start + args.iterations_per_call
        elapsed = time.perf_counter() - t_start
        eta = elapsed / done * (args.iterations - done)
        latest = ", ".join(f"{n} {entropy[a, :, done - 1].mean():.2f}" for a, n in enumerate(names))
        print(f"[pointmass_oracle] iteration {done}/{args.iterations}  entropy (mean over seeds): {latest} "
              f"/ max {pointmass.max_grid_entropy():.2f}  elapsed {elapsed:.0f}s  eta {eta:.0f}s", flush=True)
        if stop.requested is not None:
            break
    wall_seconds = time.perf_counter() - t_start
    stopped = stop.requested
    if stopped is not None:
        entropy = entropy[:, :, :done]
        snapshot_states = {it: states for it, states in snapshot_states.items() if it < done}

    summary = _summary(args, config, settings, names, entropy, wall_seconds, compile_seconds)
    if stopped is not None:
        summary["stopped_after_iterations"] = done
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(args.out, "entropy.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    _plot_entropy(os.path.join(args.out, "entropy.png"), names, entropy, summary["uniform_reference_entropy_n_samples"])
    _plot_states(os.path.join(args.out, "visited_states.png"), names, snapshot_states)
    print(f"[pointmass_oracle] wrote {args.out}/summary.json, entropy.csv, entropy.png, visited_states.png "
          f"(wall {wall_seconds:.1f}s + compile {compile_seconds:.1f}s)", flush=True)
    if stopped is not None:
        print(f"[pointmass_oracle] stopped by {signal_name(stopped)} after {done} of {args.iterations} iterations: "
              f"the files hold those iterations", flush=True)
        raise Stopped(stopped)
    return summary


def _default_snapshots(iterations: int) -> list[int]:
    return sorted({0, min(2, iterations - 1), min(5, iterations - 1), iterations // 4, iterations // 2, iterations - 1})


def _check_finite(out, chunk_start: int) -> None:
    bad = np.argwhere(out.nonfinite_log_density > 0)
    if bad.size:
        a, s, t = bad[0]
        raise FloatingPointError(
            f"non-finite log-densities ({int(out.nonfinite_log_density[a, s, t])} slots) at iteration "
            f"{chunk_start + t}, alpha index {a}, seed {s}: the VAE diverged"
        )


def _summary(args, config, settings, names, entropy, wall_seconds, compile_seconds) -> dict:
    mean = entropy.mean(axis=1)
    first_hit = {}
    for a, name in enumerate(names):
        hits = np.flatnonzero(mean[a] >= ENTROPY_TARGET)
        first_hit[name] = int(hits[0]) if hits.size else None
    return {
        "max_entropy": pointmass.max_grid_entropy(),
        "iterations": entropy.shape[-1],
        "seeds": args.seeds,
        "alphas": {name: alpha for name, alpha in zip(names, args.alpha)},
        "entropy": {name: mean[a].round(5).tolist() for a, name in enumerate(names)},
        "entropy_std_over_seeds": {name: entropy[a].std(axis=0).round(5).tolist() for a, name in enumerate(names)},
        "final_entropy": {name: float(mean[a, -1]) for a, name in enumerate(names)},
        "first_iteration_mean_entropy_at_least_7.4": first_hit,
        "wall_seconds": wall_seconds,
        "compile_seconds": compile_seconds,
        "config": dataclasses.asdict(config),
        "runtime": settings,
        "uniform_reference_entropy_n_samples": float(
            pointmass.grid_entropy(pointmass.sample_uniform_valid(jax.random.key(12345), config.num_states))
        ),
    }


def _plot_entropy(path, names, entropy, uniform_sample_entropy=None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    iterations = np.arange(entropy.shape[-1])
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for a, name in enumerate(names):
        mean, std = entropy[a].mean(0), entropy[a].std(0)
        ax.plot(iterations, mean, label={"skewfit": "Skew-Fit (α=-0.5)", "mle": "MLE (α=0)"}.get(name, name))
        ax.fill_between(iterations, mean - std, mean + std, alpha=0.25)
    ax.axhline(pointmass.max_grid_entropy(), color="k", ls="--", lw=1, label="uniform over valid cells")
    if uniform_sample_entropy is not None:
        ax.axhline(uniform_sample_entropy, color="0.4", ls=":", lw=1, label="N uniform samples")
    ax.set_xlabel("iteration")
    ax.set_ylabel("entropy of visited states (nats, 60×60 grid)")
    ax.set_title("Point-mass corridor, oracle reacher")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_states(path, names, snapshot_states) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    its = sorted(snapshot_states)
    fig, axes = plt.subplots(len(names), len(its), figsize=(2.2 * len(its), 2.3 * len(names)), squeeze=False)
    for a, name in enumerate(names):
        for j, it in enumerate(its):
            ax = axes[a, j]
            states = snapshot_states[it][a]
            ax.scatter(states[:, 0], states[:, 1], s=0.2, alpha=0.5, rasterized=True)
            ax.add_patch(plt.Rectangle((-0.5, -0.5), 1.0, 1.0, color="0.8"))
            ax.set_xlim(-1.05, 1.05)
            ax.set_ylim(-1.05, 1.05)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if a == 0:
                ax.set_title(f"iteration {it}")
            if j == 0:
                ax.set_ylabel(name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    run(parse_args(argv))


if __name__ == "__main__":
    main()
