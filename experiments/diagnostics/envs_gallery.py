"""Picture gallery of the MJX tasks: what the 48x48 camera sees across each state space.

    python -m experiments.diagnostics.envs_gallery --out DIR [--tasks pusher door pickup] [--num-goals 16]

Per task, DIR/gallery_<task>.png shows (upscaled, nearest-neighbour):
  - the evaluation goal images (settled states from make_eval_goal_set), titled with
    their simulator state;
  - three scripted episodes from the start state towards the first three goals, a frame
    every few steps, the episode's goal image last (Door: consecutive episodes, reset-free).
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import base, door, pickup, pusher

TASKS = {
    "pusher": (pusher, pusher.PusherEnv, pusher.scripted_pusher_action,
               lambda s: f"h({s[0]:.2f},{s[1]:.2f})\np({s[2]:.2f},{s[3]:.2f})"),
    "door": (door, door.DoorEnv, door.scripted_door_action,
             lambda s: f"h({s[0]:.2f},{s[1]:.2f},{s[2]:.2f})\nangle {s[3]:.2f}"),
    "pickup": (pickup, pickup.PickupEnv, pickup.scripted_pickup_action,
               lambda s: f"h({s[1]:.2f},{s[2]:.2f})\ncube({s[4]:.2f},{s[5]:.3f})"),
}
FRAMES_PER_EPISODE = 7
EPISODES = 3


def episode_frames(env: base.GoalEnv, policy, goals: base.Goal) -> tuple[np.ndarray, np.ndarray]:
    """Scripted episodes towards goals[0..EPISODES-1]: frames [EPISODES, FRAMES, H, W, 3] and
    sim states [EPISODES, FRAMES, S]. Door episodes follow each other (reset-free); the other
    tasks start every episode from the start state."""
    length = env.config.episode_length
    every = max(length // FRAMES_PER_EPISODE, 1)

    def run_episode(state):
        def one_step(state, _):
            state = env.step(state, policy(state))
            return state, (state.image, state.sim_state)

        state, (images, sim_states) = jax.lax.scan(one_step, state, None, length=length)
        pick = jnp.arange(FRAMES_PER_EPISODE) * every + every - 1
        return state, images[pick], sim_states[pick]

    run_episode = jax.jit(run_episode)
    state = env.reset_with_goal(jax.random.PRNGKey(0), base.index_goal(goals, 0))
    frames, states = [], []
    for episode in range(EPISODES):
        if episode:
            state = env.begin_episode(state, base.index_goal(goals, episode))
        state, images, sim_states = run_episode(state)
        frames.append(np.asarray(images))
        states.append(np.asarray(sim_states))
    return np.stack(frames), np.stack(states)


def draw_gallery(name: str, goals: base.Goal, frames: np.ndarray, frame_states: np.ndarray, label, path: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    goal_images, goal_states = np.asarray(goals.image), np.asarray(goals.sim_state)
    columns = FRAMES_PER_EPISODE + 1
    goal_rows = -(-len(goal_images) // columns)
    rows = goal_rows + EPISODES
    figure, axes = plt.subplots(rows, columns, figsize=(1.45 * columns, 1.7 * rows))
    for ax in axes.ravel():
        ax.axis("off")
    for index, (image, state) in enumerate(zip(goal_images, goal_states)):
        ax = axes[index // columns, index % columns]
        ax.imshow(image, interpolation="nearest")
        ax.set_title(f"goal {index}\n{label(state)}", fontsize=5.5)
    for episode in range(EPISODES):
        for k in range(FRAMES_PER_EPISODE):
            ax = axes[goal_rows + episode, k]
            ax.imshow(frames[episode, k], interpolation="nearest")
            ax.set_title(f"episode {episode} frame {k}\n{label(frame_states[episode, k])}", fontsize=5.5)
        ax = axes[goal_rows + episode, FRAMES_PER_EPISODE]
        ax.imshow(goal_images[episode], interpolation="nearest")
        ax.set_title(f"its goal ({episode})", fontsize=6, color="darkred")
    figure.suptitle(f"{name}: evaluation goals (top) and scripted episodes (bottom), 48x48 renders", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=150)
    plt.close(figure)


def main(argv=None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--num-goals", type=int, default=16)
    args = parser.parse_args(argv)
    from skewfit_jax import runtime

    runtime.configure_jax("highest")
    os.makedirs(args.out, exist_ok=True)
    paths = []
    for name in args.tasks:
        module, env_class, policy, label = TASKS[name]
        env = env_class()
        print(f"[envs_gallery] {name}: evaluation goals", flush=True)
        goals = module.make_eval_goal_set(env, args.num_goals)
        print(f"[envs_gallery] {name}: scripted episodes", flush=True)
        frames, frame_states = episode_frames(env, policy, goals)
        path = os.path.join(args.out, f"gallery_{name}.png")
        draw_gallery(name, goals, frames, frame_states, label, path)
        print(f"[envs_gallery] wrote {path}", flush=True)
        paths.append(path)
    return paths


if __name__ == "__main__":
    main()
