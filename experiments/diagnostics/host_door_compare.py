"""Visual Door on MuJoCo's C engine and renderer (`envs_mjx.host.mujoco_scene`) against MJX and
the project's ray caster: the physics side by side and a picture of the frames.

    python -m experiments.diagnostics.host_door_compare --out docs/figures/door_mujoco_vs_mjx.png

Prints (and writes beside the figure as .json): the largest hand-position difference over 50
random free-space steps, and for each of 8 evaluation goals the scripted controller's final
angle error on each engine after one 100-step episode (closed loop on each engine).
The figure: the same 4 goal configurations drawn by each renderer, at 48 x 48.
"""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.host_door_compare",
                                     description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="the figure (.png); the numbers go to the same name .json")
    parser.add_argument("--goals", type=int, default=8)
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs_mjx.door import DoorConfig, DoorEnv, make_eval_goal_set, scripted_door_action
    from envs_mjx.host.mujoco_scene import MuJoCoDoor

    mjx_env, c_door = DoorEnv(DoorConfig()), MuJoCoDoor()
    step = jax.jit(mjx_env.step)
    act = jax.jit(lambda s, g: scripted_door_action(SimpleNamespace(sim_state=s, goal=SimpleNamespace(sim_state=g))))

    state, observation = jax.jit(mjx_env.reset)(jax.random.PRNGKey(0)), c_door.reset()
    rng, free_space = np.random.default_rng(1), []
    for _ in range(50):
        action = np.array([rng.uniform(-1, 1), rng.uniform(-1, -0.2), rng.uniform(-1, 1)], np.float32)
        state, observation = step(state, jnp.asarray(action)), c_door.step(action)
        free_space.append(np.abs(np.asarray(state.sim_state) - observation.sim_state))

    goals = make_eval_goal_set(mjx_env, args.goals, 5)
    begin = jax.jit(mjx_env.begin_episode)
    state, observation = jax.jit(mjx_env.reset)(jax.random.PRNGKey(0)), c_door.reset()
    episodes = []
    for g in range(args.goals):
        goal = jax.tree.map(lambda leaf, g=g: leaf[g], goals)
        state, observation = begin(state, goal), c_door.begin_episode()
        for _ in range(mjx_env.config.episode_length):
            state = step(state, act(state.sim_state, goal.sim_state))
            observation = c_door.step(np.asarray(act(jnp.asarray(observation.sim_state), goal.sim_state)))
        target = np.asarray(goal.sim_state)
        episodes.append({"goal_angle": float(target[3]),
                         "mjx_angle_error": float(abs(np.asarray(state.sim_state)[3] - target[3])),
                         "mujoco_c_angle_error": float(abs(observation.sim_state[3] - target[3]))})
    result = {"free_space_max_hand_difference_m": float(np.max(free_space)), "scripted_episodes": episodes,
              "mjx_success": sum(e["mjx_angle_error"] < 0.02 for e in episodes),
              "mujoco_c_success": sum(e["mujoco_c_angle_error"] < 0.02 for e in episodes)}

    shown = 4
    figure, axes = plt.subplots(2, shown, figsize=(2 * shown, 4.3))
    for i in range(shown):
        sim_state = np.asarray(goals.sim_state[i])
        axes[0, i].imshow(np.asarray(goals.image[i]))
        axes[1, i].imshow(c_door.render_configuration(sim_state))
        axes[0, i].set_title(f"angle {sim_state[3]:.2f} rad", fontsize=9)
        for row in (0, 1):
            axes[row, i].set_xticks([]), axes[row, i].set_yticks([])
    axes[0, 0].set_ylabel("MJX + ray caster", fontsize=9)
    axes[1, 0].set_ylabel("mujoco.Renderer", fontsize=9)
    figure.tight_layout()
    figure.savefig(args.out, dpi=120)
    with open(args.out.rsplit(".", 1)[0] + ".json", "w") as f:
        json.dump(result, f, indent=2)
    c_door.close()
    print(json.dumps({k: v for k, v in result.items() if k != "scripted_episodes"}))
    for episode in episodes:
        print(episode)
    return result


if __name__ == "__main__":
    main()
