"""Brax compatibility check: a short brax PPO run on Visual Pusher's STATE observations.

    python -m experiments.diagnostics.brax_sanity [--out DIR] [--num-timesteps 3200] [--num-envs 8]

The env is the same MJX Pusher (rendering off, observation = hand/puck state ++ goal
state), handed to `brax.training.agents.ppo.train` with `wrap_env_fn=
envs_mjx.brax_compat.wrap_for_brax_training` (BraxGoalEnv -> VmapWrapper -> brax EpisodeWrapper -> our
GoalAutoResetWrapper, which draws a fresh goal per episode instead of brax's cached first
state). It only proves the plumbing: a few thousand steps do not learn the task. Prints
brax's eval metrics and writes DIR/brax_sanity.json when --out is given.

Compatibility: brax 0.14.2's ppo/sac trainers call `jax.device_put_replicated`, which jax
0.10 removed; `install_device_put_replicated_shim` puts back an equivalent (stack the tree
once per device, shard the stack over them) for this process only, and says so.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def install_device_put_replicated_shim() -> bool:
    """Restore jax.device_put_replicated (removed in jax 0.10, still used by brax 0.14.2).
    Returns True when the shim was installed, False when jax still has the function."""
    import jax
    import jax.numpy as jnp

    try:
        jax.device_put_replicated  # noqa: B018 (raises AttributeError once removed)
        return False
    except AttributeError:
        pass

    def device_put_replicated(tree, devices):
        mesh = jax.sharding.Mesh(np.array(devices), ("replicas",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replicas"))
        return jax.tree.map(lambda leaf: jax.device_put(jnp.stack([jnp.asarray(leaf)] * len(devices)), sharding), tree)

    jax.device_put_replicated = device_put_replicated
    print("[brax_sanity] installed a jax.device_put_replicated shim for brax (removed in jax 0.10)", flush=True)
    return True


def run(num_timesteps: int = 3200, num_envs: int = 8, seed: int = 0) -> dict:
    """Train PPO for num_timesteps env steps; returns the last eval metrics (floats) and timings."""
    from brax.training.agents.ppo import train as ppo

    from envs_mjx import brax_compat, pusher

    shim = install_device_put_replicated_shim()
    env = pusher.PusherEnv(pusher.PusherConfig(observation="state", render_images=False))
    progress = []

    def progress_fn(step, metrics):
        progress.append((int(step), {k: float(np.asarray(v)) for k, v in metrics.items()
                                     if np.ndim(v) == 0 and np.isfinite(np.asarray(v, dtype=np.float64))}))
        print(f"[brax_sanity] step {step}: eval reward {progress[-1][1].get('eval/episode_reward', float('nan')):.3f}",
              flush=True)

    start = time.time()
    _, _, metrics = ppo.train(
        environment=brax_compat.BraxGoalEnv(env), num_timesteps=num_timesteps, episode_length=env.config.episode_length,
        wrap_env_fn=brax_compat.wrap_for_brax_training, num_envs=num_envs, batch_size=num_envs,
        num_minibatches=2, unroll_length=10, num_updates_per_batch=2, num_evals=2, num_eval_envs=num_envs,
        learning_rate=3e-4, entropy_cost=1e-3, discounting=0.97, normalize_observations=True, seed=seed,
        progress_fn=progress_fn)
    final = {k: float(np.asarray(v)) for k, v in metrics.items() if np.ndim(v) == 0}
    return dict(num_timesteps=num_timesteps, num_envs=num_envs, wall_s=time.time() - start,
                device_put_replicated_shim=shim, final_metrics=final, progress=progress)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", default=None, help="directory for brax_sanity.json")
    parser.add_argument("--num-timesteps", type=int, default=3200)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    result = run(args.num_timesteps, args.num_envs, args.seed)
    print(f"[brax_sanity] done in {result['wall_s']:.1f}s; final eval episode reward "
          f"{result['final_metrics'].get('eval/episode_reward')}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "brax_sanity.json"), "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
