"""How much of Door's hand the images and the VAE see: the scene as it is against `--door-arm`.

    python -m experiments.diagnostics.hand_visibility --out DIR [--goals 3000] [--batches 1500] [--probes 64]

For each scene (`plain`: hand sphere, hook and table marker; `arm`: the same with the drawn
forearm, `envs_mjx.door.DoorConfig.draw_arm`), on `--probes` evaluation-goal states:
    hand_pixels            pixels of the hand's own geoms (sphere, hook, marker, forearm)
    door_pixels            pixels of the door (panel, bar, standoffs)
    changed_pixels         pixels that change when only the hand moves 2 cm in x, y or z,
                           or only the door turns 0.05 rad (the same count as envs_mjx's
                           gallery: summed |Δ| over RGB > 30)
then a VAE of the Door task's settings (latent 16, beta 20, release loss, `--batches`
uniform batches of 128 on `--goals` settled goal frames) is trained on that scene and:
    latent_distance        |μ(x') − μ(x)| of the encoder means for each of those moves, and
                           between two random goal states
    reconstruction_mse     per pixel value on the hand's pixels, the door's and the rest
The reward is the negative latent distance to the goal, so a hand error is felt only as
far as it moves the latent: compare the 2 cm rows with the 0.05 rad row.
Writes DIR/hand_visibility.json and prints a table.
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

from experiments import offline_vae
from experiments.runner import cli, presets
from skewfit_jax import runtime, vae_conv

HAND_GEOMS = ("hand", "hook", "hand_marker", "forearm")
DOOR_GEOMS = ("panel", "bar", "standoff_outer", "standoff_inner")
HAND_STEP_M = 0.02
ANGLE_STEP_RAD = 0.05
SCENES = ("plain", "arm")


def moved_states(qpos: np.ndarray) -> dict[str, np.ndarray]:
    """[n, 4] Door states -> {move: [n, 4]}: the hand 2 cm along x, y, z (clipped to its box)
    and the door 0.05 rad further open (clipped to the hinge range)."""
    from envs_mjx import door

    moves = {}
    for axis, name in enumerate(("hand_x", "hand_y", "hand_z")):
        moved = qpos.copy()
        moved[:, axis] = np.clip(moved[:, axis] + HAND_STEP_M, door.HAND_LOW[axis], door.HAND_HIGH[axis])
        moves[name] = moved
    moved = qpos.copy()
    moved[:, 3] = np.clip(moved[:, 3] + ANGLE_STEP_RAD, *door.ANGLE_RANGE)
    moves["door_angle"] = moved
    return moves


def measure_scene(env, goals, probes: int, batches: int, seed: int) -> dict:
    """The module docstring's numbers for one Door env; `goals` its settled goal set."""
    import mujoco

    model = env.mj_model
    ids = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in HAND_GEOMS + DOOR_GEOMS}
    hand_ids = [i for name, i in ids.items() if name in HAND_GEOMS and i >= 0]
    door_ids = [ids[name] for name in DOOR_GEOMS]

    @jax.jit
    def frames_and_ids(qpos):
        def one(q):
            data = env.data_from_configuration(q, q[:3])
            return env.render(data), env.renderer.geom_id_image(data)
        return jax.vmap(one)(qpos)

    qpos = np.asarray(goals.sim_state[:probes])
    images, geom_ids = jax.device_get(frames_and_ids(jnp.asarray(qpos)))
    hand_mask, door_mask = np.isin(geom_ids, hand_ids), np.isin(geom_ids, door_ids)
    moved_images = {move: np.asarray(frames_and_ids(jnp.asarray(states))[0])
                    for move, states in moved_states(qpos).items()}
    changed = {move: float(np.mean((np.abs(moved.astype(int) - images.astype(int)).sum(-1) > 30).sum(axis=(1, 2))))
               for move, moved in moved_images.items()}

    settings = presets.IMAGE_TASKS["door"]
    vae = vae_conv.make_conv_vae(vae_conv.ConvVAEConfig(latent_dim=settings.latent_dim, beta=settings.beta))
    start = time.perf_counter()
    params, history, _ = offline_vae.train(vae, jnp.asarray(goals.image), jax.random.PRNGKey(seed), 0.0,
                                           num_epochs=2, batches_per_epoch=max(1, batches // 2), batch_size=128)
    train_seconds = time.perf_counter() - start
    encode = jax.jit(vae.encode_mean)
    latents = np.asarray(encode(params, jnp.asarray(images)))
    distances = {move: float(np.mean(np.linalg.norm(np.asarray(encode(params, jnp.asarray(moved))) - latents, axis=-1)))
                 for move, moved in moved_images.items()}
    shuffled = np.random.default_rng(seed).permutation(len(latents))
    distances["two_random_goals"] = float(np.mean(np.linalg.norm(latents[shuffled] - latents, axis=-1)))
    reconstructions = np.asarray(jax.jit(vae.decode)(params, jnp.asarray(latents)))
    squared = np.square(reconstructions - np.asarray(vae_conv.uint8_to_unit_float(jnp.asarray(images)))).mean(-1)
    rest = ~(hand_mask | door_mask)
    return {"hand_pixels": float(hand_mask.sum(axis=(1, 2)).mean()), "door_pixels": float(door_mask.sum(axis=(1, 2)).mean()),
            "changed_pixels": changed, "latent_distance": distances,
            "reconstruction_mse": {"hand": float(squared[hand_mask].mean()), "door": float(squared[door_mask].mean()),
                                   "rest": float(squared[rest].mean())},
            "vae_final_loss": history[-1]["vae_loss"], "vae_train_seconds": train_seconds}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.hand_visibility", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--goals", type=int, default=3000, help="settled goal frames the VAE trains on (3000)")
    parser.add_argument("--batches", type=int, default=1500, help="VAE batches of 128 (1500)")
    parser.add_argument("--probes", type=int, default=64, help="goal states the moves start from (64)")
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    args = parser.parse_args(argv)
    cli.require_at_least(parser, args, {"goals": 128, "batches": 2, "probes": 2})
    if args.probes > args.goals:
        parser.error(f"--probes={args.probes} must be <= --goals={args.goals}")
    settings = runtime.configure_jax(args.matmul_precision)
    os.makedirs(args.out, exist_ok=True)
    from envs_mjx import door

    results = {}
    for scene in args.scenes:
        env = door.DoorEnv(door.DoorConfig(draw_arm=scene == "arm"))
        goals = env.eval_goal_set(jax.random.PRNGKey(args.seed), args.goals)
        results[scene] = measure_scene(env, goals, args.probes, args.batches, args.seed)
        r = results[scene]
        print(f"[hand_visibility] {scene}: hand {r['hand_pixels']:.0f} px, door {r['door_pixels']:.0f} px; changed px "
              + ", ".join(f"{k} {v:.0f}" for k, v in r["changed_pixels"].items()) + "; latent distance "
              + ", ".join(f"{k} {v:.2f}" for k, v in r["latent_distance"].items())
              + f"; reconstruction mse hand {r['reconstruction_mse']['hand']:.3f} door "
                f"{r['reconstruction_mse']['door']:.3f} rest {r['reconstruction_mse']['rest']:.4f}", flush=True)
    summary = {"command": "python -m experiments.diagnostics.hand_visibility "
               + " ".join(argv if argv is not None else sys.argv[1:]),
               "runtime": settings, "goals": args.goals, "batches": args.batches, "probes": args.probes,
               "hand_step_m": HAND_STEP_M, "angle_step_rad": ANGLE_STEP_RAD, "scenes": results}
    with open(os.path.join(args.out, "hand_visibility.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


if __name__ == "__main__":
    main()
