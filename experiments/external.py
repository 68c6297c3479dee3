"""Skew-Fit on an env that steps outside JAX: MuJoCo's own simulator and renderer, or a robot.

    python -m experiments.external --env mujoco-door --preset quick --out runs/mujoco_door
    python -m experiments.external --env gymnasium --gymnasium-id FetchPush-v4 --preset quick --out runs/fetch
    python -m experiments.external --env gymnasium --gymnasium-id FetchReach-v4 --preset quick --out runs/reach
    python -m experiments.external --env metaworld --metaworld-task door-open-v3 --preset quick --out runs/mw_door
    python -m experiments.external --env simulated-robot --preset quick --alpha -0.5 --seeds 1 \
        --num-envs 1 --episode-length 20 --env-steps 1000 --out runs/robot

--env mujoco-door: Visual Door (`envs_mjx.door`'s scene, settings and evaluation goals) on
  `mujoco.mj_step` and `mujoco.Renderer` (`envs_mjx.host.mujoco_scene`), settable: the same
  outputs and bit-identical --resume as `python -m experiments.door`.
--env gymnasium --gymnasium-id ID: a Gymnasium goal env (`envs_mjx.host.gymnasium_env`), by
  default Gymnasium-Robotics' FetchPush-v4 (`pip install -e ".[external]"`), with Pusher's
  settings and its metric goal_distance (achieved_goal's distance to the goal). Evaluation goal
  images: --goal-set placed (the env's goal sampler, each goal put into the scene: Fetch with an
  object) or reached (states visited by episodes from the env's reset distribution, a
  farthest-point subset; the default where no placer is known, e.g. FetchReach, PointMaze);
  summary.json's notes.external_env.goal_sets records each set's seeds and collection.
--env metaworld --metaworld-task TASK: a Meta-World task (`envs_mjx.host.metaworld_env`; `pip
  install --no-deps metaworld==3.1.2`), the object's position as achieved_goal, goals reached
  by the task's scripted policy with action noise; Pusher's settings, episodes of 100 steps.
--env simulated-robot: that door behind a robot driver's interface (`envs_mjx.host.
  simulated_robot`): no state access, stepped at --control-hz by `envs_mjx.host.control_loop.
  FixedRateLoop`, with the injected latency, slow steps, dropped frames and fault below. One
  robot (--robots): one alpha, one seed, one env, the evaluation on the exploration env.
  A video re-runs evaluation episodes on the env, so a stateful env (a robot) records only the
  final one unless --video-every says otherwise.

--env driver --driver MODULE:FACTORY: your own driver (docs/external_envs.md), with Door's
  settings, treated as a robot (one per --robots) unless it has get_state / set_state:

    python -m experiments.external --env driver --driver my_robot:make_driver --preset quick \
        --alpha -0.5 --seeds 1 --out runs/my_robot

Every option of `python -m experiments.door` applies (presets, protocols, methods, checkpoints,
videos).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from experiments.runner import cli, methods

ENVS = ("mujoco-door", "simulated-robot", "gymnasium", "metaworld", "driver")
TASK_NAME = "external"


def parser() -> argparse.ArgumentParser:
    result = cli.add_image_task_arguments(cli.build_parser(TASK_NAME, __doc__, [-0.5, 0.0]))
    result.add_argument("--env", choices=ENVS, help="the env outside JAX (module docstring); required")
    result.add_argument("--episode-length", type=int, default=None,
                        help="steps per episode (default: Door's 100; Gymnasium: 50, Fetch's; Meta-World 100)")
    result.add_argument("--driver", default=None, metavar="MODULE:FACTORY",
                        help="--env driver: your driver, `FACTORY()` -> an envs_mjx.host.interface.HostEnv imported "
                             "from MODULE (run from the folder that holds it); one with a control_period_s runs in "
                             "a FixedRateLoop at that period")
    result.add_argument("--gymnasium-id", default="FetchPush-v4",
                        help="--env gymnasium: the env id (default FetchPush-v4, from Gymnasium-Robotics)")
    result.add_argument("--metaworld-task", default="door-open-v3",
                        help="--env metaworld: the task (default door-open-v3, like the paper's real-world door)")
    result.add_argument("--goal-set", choices=("reached", "placed"), default=None,
                        help="--env gymnasium: evaluation goal images from states the env reaches (episodes from "
                             "its reset distribution, a farthest-point subset) or from the env's goal sampler with "
                             "each goal placed into the scene (Fetch's object); default placed where a placer is "
                             "known, else reached")
    result.add_argument("--goal-policy", default=None, metavar="MODULE:FUNCTION",
                        help="--goal-set reached: the policy of the collection episodes, FUNCTION(observation dict, "
                             "numpy Generator) -> action in [-1, 1] (default: uniform random actions)")
    robot = result.add_argument_group("simulated-robot")
    robot.add_argument("--control-hz", type=float, default=10.0, help="the control loop's rate (10 Hz)")
    robot.add_argument("--robots", type=int, default=1, help="drivers that exist (one per env slot of the run)")
    robot.add_argument("--robot-latency-ms", type=float, default=30.0, help="round trip of every step (30 ms)")
    robot.add_argument("--robot-slow-steps", type=int, nargs="*", default=[], metavar="STEP",
                       help="driver steps that take 250 ms (a stalled camera or network): late steps")
    robot.add_argument("--robot-drop-frames", type=int, nargs="*", default=[], metavar="STEP",
                       help="driver steps whose frame does not arrive")
    robot.add_argument("--robot-fault-at", type=int, default=None, metavar="STEP",
                       help="the driver faults at this step (once: see --robot-fault-file)")
    robot.add_argument("--robot-fault-file", default=None, metavar="PATH",
                       help="written at the fault; a driver that finds it does not fault again (a resumed run)")
    return result


def make_driver_factory(args):
    """() -> HostEnv of --env, and the bridge's max_drivers."""
    if args.env == "gymnasium":
        from envs_mjx.host.gymnasium_env import GymnasiumGoalEnv

        goal_set, policy_spec = getattr(args, "goal_set", None), getattr(args, "goal_policy", None)  # older runs: none
        policy = None if policy_spec is None else load_object(policy_spec, "--goal-policy")
        return (lambda: GymnasiumGoalEnv(args.gymnasium_id, goal_set=goal_set, goal_policy=policy)), None
    if args.env == "metaworld":
        from envs_mjx.host.metaworld_env import metaworld_goal_env

        return (lambda: metaworld_goal_env(args.metaworld_task)), None
    if args.env == "driver":
        return driver_factory(args.driver), args.robots
    from envs_mjx.door import DoorConfig

    config = DoorConfig(episode_length=args.episode_length, draw_arm=bool(getattr(args, "door_arm", False)))
    if args.env == "mujoco-door":
        from envs_mjx.host.mujoco_scene import MuJoCoDoor
        return (lambda: MuJoCoDoor(config)), None
    from envs_mjx.host.control_loop import FixedRateLoop
    from envs_mjx.host.simulated_robot import SimulatedDoorRobot

    def make():
        robot = SimulatedDoorRobot(config, latency_s=args.robot_latency_ms / 1e3, slow_steps=tuple(args.robot_slow_steps),
                                   drop_frames_at=tuple(args.robot_drop_frames), fault_at_step=args.robot_fault_at,
                                   fault_file=args.robot_fault_file)
        return FixedRateLoop(robot, period_s=1.0 / args.control_hz, report=lambda line: print(line, flush=True))

    return make, args.robots


def load_object(spec: str, flag: str):
    """The object NAME of `MODULE:NAME`, or a ValueError naming flag, module and name."""
    import importlib

    module_name, _, name = spec.partition(":")
    try:
        return getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise ValueError(f"{flag} {spec}: cannot load {name!r} from module {module_name!r} ({error})") from None


def driver_factory(spec: str):
    """() -> HostEnv for `--driver MODULE:FACTORY`: FACTORY's driver, in a `FixedRateLoop` at its
    control_period_s when it has one."""
    factory = load_object(spec, "--driver")

    def make():
        from envs_mjx.host.control_loop import FixedRateLoop

        driver = factory()
        period = getattr(driver, "control_period_s", None)
        return driver if period is None else FixedRateLoop(driver, period, report=lambda line: print(line, flush=True))

    return make


def task_settings(args):
    """Door's settings for the door envs; Pusher's (latent 4, alpha -1, prior goals) for a
    Gymnasium or Meta-World env, with its metric `goal_distance` as the headline."""
    from experiments.runner import presets

    if args.env in ("gymnasium", "metaworld"):
        return dataclasses.replace(presets.IMAGE_TASKS["pusher"], name=TASK_NAME, episode_length=args.episode_length,
                                   headline_metric="final_goal_distance")
    return dataclasses.replace(presets.IMAGE_TASKS["door"], name=TASK_NAME, episode_length=args.episode_length)


def build_task(args):
    """The Door task of `experiments.runner.presets` with the env outside JAX."""
    from envs_mjx.host.bridge import HostGoalEnv
    from experiments.runner import presets

    settings = task_settings(args)
    make_driver, max_drivers = make_driver_factory(args)
    presets.register_image_task(settings, lambda episode_length: HostGoalEnv(make_driver, episode_length,
                                                                             max_drivers=max_drivers))
    task = presets.build_image_task(TASK_NAME, args)
    if not task.env.settable:  # a robot: its evaluation episodes run on the exploration envs
        if args.video_every is None:  # on a robot: a video of the final evaluation only
            args.video_every = 0
        config = task.learner_config
        rounds = -(-config.num_eval_envs // config.num_envs)
        task.learner_config = dataclasses.replace(config, eval_on_exploration_envs=True,
                                                  num_eval_envs=rounds * config.num_envs)
    task.notes["external_env"] = {"env": args.env, "settable": task.env.settable,
                                  "control_period_s": task.env.config.control_period_s}
    if args.env in ("gymnasium", "metaworld"):
        prototype = task.env.prototype
        task.notes["external_env"].update(**({"gymnasium_id": args.gymnasium_id} if args.env == "gymnasium" else
                                             {"metaworld_task": args.metaworld_task}), goal_set=prototype.goal_set,
                                          render_path=prototype.render_path, mujoco_parts=prototype.parts.where,
                                          success_threshold=prototype.success_threshold,
                                          hidden_sites=list(prototype.hidden_sites), reset_seed=prototype.reset_seed)
    task.notes["external_env"]["goal_sets"] = task.env.goal_records  # the pool, then the evaluation set
    return task


def main(argv=None) -> dict:
    task_parser = parser()
    args = cli.parse_args(task_parser, argv)
    if args.env is None:
        task_parser.error(f"--env is required: one of {', '.join(ENVS)}")
    if (args.env == "driver") != (args.driver is not None):
        task_parser.error("--env driver and --driver MODULE:FACTORY go together")
    if args.driver is not None and ":" not in args.driver:
        task_parser.error(f"--driver {args.driver}: need MODULE:FACTORY, e.g. my_robot:make_driver")
    if (args.goal_set is not None or args.goal_policy is not None) and args.env != "gymnasium":
        task_parser.error("--goal-set and --goal-policy are options of --env gymnasium")
    if args.goal_policy is not None and (":" not in args.goal_policy or args.goal_set == "placed"):
        task_parser.error(f"--goal-policy {args.goal_policy}: need MODULE:FUNCTION, for --goal-set reached")
    if args.env == "metaworld":
        from envs_mjx.host.metaworld_env import import_metaworld

        try:
            import_metaworld()
        except ImportError as error:
            task_parser.error(str(error))
    argv_list = sys.argv[1:] if argv is None else list(argv)
    if args.episode_length is None:
        args.episode_length = 50 if args.env == "gymnasium" else 100
    if args.env in ("gymnasium", "metaworld") and not args.resume and "--alpha" not in argv_list:
        args.alpha = [-1.0, 0.0]  # Pusher's alpha, as its other settings
    cli.refuse_conv_vae_options_for_states(task_parser, args)
    if getattr(args, "observation", "image") != "image":
        task_parser.error("--observation state: an external env is seen through its frames only")
    cli.require_at_least(task_parser, args, {"episode_length": 1, "robots": 1})
    if args.env in ("simulated-robot", "driver") and not args.resume:
        args.num_envs = args.num_envs or 1  # a robot (a stateful driver past --robots stops at its reset)
    if args.env == "simulated-robot" and not args.resume:
        needed = len(args.alpha) * args.seeds * args.num_envs
        if needed > args.robots:
            task_parser.error(f"--robots {args.robots}: --alpha {len(args.alpha)} value(s) x --seeds {args.seeds} x "
                              f"--num-envs {args.num_envs} = {needed} env slots, one robot each: train one alpha, "
                              f"one seed and one env per robot")
    methods.settle_alphas(task_parser, args, argv_list)
    from experiments.runner import host_loop

    return host_loop.main(build_task, args)


if __name__ == "__main__":
    main()
