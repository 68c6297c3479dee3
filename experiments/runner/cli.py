"""The experiments' command line: one parser, validated before anything heavy is imported.

Nothing here imports JAX or MuJoCo, so `--help` and a refused option answer at once. The
choice lists below mirror the library's (`tests/test_cli.py` checks they agree).
"""

from __future__ import annotations

import argparse
import json
import os

PRESETS = ("paper", "quick")
PRESET_SEEDS = {"paper": 3, "quick": 2}
MATMUL_PRECISIONS = ("highest", "high", "default", "float32", "tensorfloat32", "bfloat16")  # skewfit_jax.runtime
VAE_LOSSES = ("release_as_run", "per_pixel_mean", "gaussian_sum")  # skewfit_jax.vae_conv.LOSS_CONVENTIONS
CONV_IMPLEMENTATIONS = ("matmul", "lax")  # skewfit_jax.vae_conv.CONV_IMPLEMENTATIONS
DENSITY_DTYPES = ("float32", "bfloat16")  # skewfit_jax.vae_conv.DENSITY_DTYPES
SAC_PRECISIONS = MATMUL_PRECISIONS  # skewfit_jax.sac.NETWORK_PRECISIONS


OBSERVATIONS = ("image", "state")  # what the image tasks' learner sees (experiments.runner.presets)
CONV_VAE_OPTIONS = ("beta", "vae_loss", "vae_conv_implementation", "density_dtype")  # the conv VAE's only


def build_parser(task_name: str, description: str, default_alphas: list[float]) -> argparse.ArgumentParser:
    """The options every RL experiment takes."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{task_name}", description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    p.add_argument("--out", help="output directory (required unless --resume)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its newest checkpoint "
                   "(its args.json fixes every other option)")
    p.add_argument("--preset", choices=PRESETS, default="paper",
                   help="paper: the paper's settings; quick: CPU-sized (minutes on 2 cores)")
    p.add_argument("--seeds", type=int, default=None, help=f"seeds per alpha (default {PRESET_SEEDS})")
    p.add_argument("--alpha", type=float, nargs="+", default=default_alphas,
                   help="skew exponents in [-1, 0], one program trains all; 0 = RIG / MLE")
    p.add_argument("--env-steps", type=int, default=None, help="env steps per run (overrides the preset)")
    p.add_argument("--num-envs", type=int, default=None, help="parallel exploration envs per run (overrides)")
    p.add_argument("--iterations-per-eval", type=int, default=None, help="iterations per evaluation (overrides)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="checkpoint every this many chunks "
                   "(default: 1 for quick; paper presets save by time, --checkpoint-minutes)")
    p.add_argument("--checkpoint-minutes", type=float, default=None,
                   help="also checkpoint when this many minutes passed since the last one (default 10 for paper "
                        "presets unless --checkpoint-every is given)")
    p.add_argument("--video-every", type=int, default=None, metavar="N",
                   help="a video of each run's evaluation episodes every N evaluations, in videos/ (default: 1 for "
                        "quick, 10 for paper presets; 0: only the final one); image tasks")
    p.add_argument("--video-episodes", type=int, default=2, metavar="K", help="evaluation episodes per video (2)")
    p.add_argument("--keep-exports", type=int, default=3, metavar="K",
                   help="policy + VAE exports kept in exports/ (one per evaluation, newest K; default 3)")
    p.add_argument("--final-goals", type=int, default=None, metavar="N",
                   help="after the last chunk, score every run once on each of N goals that --seed does not move, "
                        "from fresh envs (summary.json final_goal_set and the last line; default 100, quick "
                        "presets 20; 0: not)")
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="shard the alpha x seed runs over the first N devices of this host (default: all "
                        "visible); the runs must split over them as a grid")
    p.add_argument("--seed", type=int, default=0, help="base PRNG seed")
    p.add_argument("--matmul-precision", default="highest", choices=MATMUL_PRECISIONS,
                   help="default matmul precision (highest: full float32; GPUs otherwise use TF32)")
    return p


def add_image_task_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The conv-VAE options and the protocol switch of the image tasks (door, pusher, pickup)."""
    from experiments.runner import methods, protocol

    parser.add_argument("--method", default="skewfit", choices=methods.METHODS,
                        help="skewfit (default): Skew-Fit at every --alpha < 0 and RIG at 0, in one program; the "
                             "paper's comparison methods, α = 0 only: rig, her (RIG + HER), count (RIG + "
                             "#Exploration), icm (RIG + ICM), discern-g, discern (RIG + DISCERN-g / DISCERN), "
                             "autogoal-gan (RIG + AutoGoal GAN). experiments/runner/methods.py: each one's settings "
                             "and their sources, recorded in summary.json")
    parser.add_argument("--observation", default="image", choices=OBSERVATIONS,
                        help="image (default): 48 x 48 frames through the conv VAE, as in the paper; state: "
                             "the simulator state itself (Door hand xyz and angle, Pusher hand and puck xy, "
                             "Pickup hand and cube yz; no gripper opening) with the identity encoder and an MLP "
                             "VAE as p_phi, nothing rendered: the same RL, goals and evaluation without vision")
    parser.add_argument("--vae-loss", default="release_as_run", choices=VAE_LOSSES,
                        help="VAE likelihood convention (skewfit_jax/vae_conv.py): release_as_run = what the "
                             "release computed on PyTorch 0.4.1 (squared error summed over batch and pixels); "
                             "per_pixel_mean = the release's code as it reads today (collapses at beta 20)")
    parser.add_argument("--beta", type=float, default=None, help="VAE KL weight (default: the task's)")
    protocol.add_protocol_arguments(parser)
    parser.add_argument("--vae-conv-implementation", default="matmul", choices=CONV_IMPLEMENTATIONS,
                        help="matmul (default: strided slices + matrix products, skewfit_jax/conv_layers.py) or "
                             "lax (flax nn.Conv / nn.ConvTranspose: cuDNN grouped convs under the runs' vmap); "
                             "the same function and parameters")
    parser.add_argument("--sac-matmul-precision", default=None, choices=SAC_PRECISIONS,
                        help="the SAC networks' matmul precision alone (acting and training; default: "
                             "--matmul-precision's): tensorfloat32 runs SAC in TF32 on an NVIDIA GPU and leaves the "
                             "VAE, the density pass and the renderer in float32; a CPU computes float32 either way")
    parser.add_argument("--vae-matmul-precision", default=None, choices=MATMUL_PRECISIONS,
                        help="the VAE training batches' matmul / convolution precision alone (default: "
                             "--matmul-precision's); recorded in summary.json")
    parser.add_argument("--refresh-matmul-precision", default=None, choices=MATMUL_PRECISIONS,
                        help="the latent refresh's and the density pass's matmul / convolution precision alone "
                             "(default: --matmul-precision's); the rollout's encoder and the renderer keep the "
                             "process's")
    parser.add_argument("--full-buffer-chunk-size", type=int, default=None, metavar="C",
                        help="slots per chunk of the latent refresh, the density pass and every other pass over "
                             "the whole buffer (default: the preset's, paper 1024, quick 256): larger is fewer "
                             "sequential steps and more memory; the same numbers up to float rounding")
    parser.add_argument("--scan-unroll", type=int, default=None, metavar="U",
                        help="SAC updates (lax.scan unroll) and VAE batches traced per iteration of their loops "
                             "(default 1); U must divide the VAE schedule's batch counts (paper: 1000, 200)")
    parser.add_argument("--flat-optimizer-state", default="off", choices=("off", "on"),
                        help="on: the conv VAE's Adam over one flat parameter vector (optax.flatten: fewer, larger "
                             "kernels per step; the same arithmetic); SAC's parameters are one vector either way")
    parser.add_argument("--density-dtype", default="float32", choices=DENSITY_DTYPES,
                        help="the density pass's decoder arithmetic (its K decodes per slot; the posterior comes from "
                             "the latent refresh's encoder pass): float32 (default) or bfloat16 "
                             "(GPU tensor cores; log p̂ stays float32; `python -m "
                             "experiments.diagnostics.density_precision` measures what it changes)")
    return parser


def refuse_conv_vae_options_for_states(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """parser.error for a conv-VAE option (or --door-arm, which only draws) given with
    --observation state, where no image and no conv VAE exist."""
    if getattr(args, "observation", "image") != "state":
        return
    given = [name for name in CONV_VAE_OPTIONS + ("door_arm",)
             if hasattr(args, name) and getattr(args, name) != parser.get_default(name)]
    if given:
        flags = ", ".join(f"--{name.replace('_', '-')}={getattr(args, name)}" for name in given)
        parser.error(f"{flags}: applies to image observations only; --observation state has no images and "
                     "no conv VAE (leave it out)")


def require_at_least(parser: argparse.ArgumentParser, args: argparse.Namespace, minimums: dict[str, int]) -> None:
    """parser.error naming the flag and its value for the first args.<name> below minimums[name]."""
    for name, low in minimums.items():
        if getattr(args, name) < low:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= {low}")


def parse_args(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """Parse and check the options; `--resume DIR` takes the rest from DIR/args.json."""
    args = parser.parse_args(argv)
    task = parser.prog.rsplit(".", 1)[-1]
    if args.resume:
        given = sorted(f"--{action.dest.replace('_', '-')}" for action in parser._actions
                       if action.dest not in ("help", "resume")
                       and getattr(args, action.dest) != parser.get_default(action.dest))
        if given:
            parser.error(f"--resume {args.resume} continues a run with the options in its args.json; "
                         f"{', '.join(given)} cannot change them: leave them out")
        path = os.path.join(args.resume, "args.json")
        if not os.path.isfile(path):
            parser.error(f"--resume {args.resume}: {path} does not exist (not a run folder)")
        with open(path) as f:
            saved = json.load(f)
        if saved.get("task", task) != task:
            parser.error(f"--resume {args.resume} is a run of experiments.{saved['task']}, not of experiments.{task}")
        resume_dir = args.resume
        args = argparse.Namespace(**saved)
        args.out, args.resume = resume_dir, resume_dir
        return args
    if not args.out:
        parser.error("--out DIR is required (or --resume DIR)")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"--out {args.out} is a file: pass a folder (new or empty)")
    if os.path.isdir(args.out) and os.listdir(args.out):
        entries = sorted(os.listdir(args.out))
        hint = (f"continue it with --resume {args.out}, or pass another --out"
                if "checkpoints" in entries else "pass a new or empty folder")
        parser.error(f"--out {args.out} is not empty ({len(entries)} entries: {', '.join(entries[:4])}"
                     f"{', ...' if len(entries) > 4 else ''}): {hint}")
    args.task = task
    if args.seeds is None:
        args.seeds = PRESET_SEEDS[args.preset]
    if args.seeds < 1:
        parser.error(f"--seeds={args.seeds} must be >= 1")
    if len(set(args.alpha)) != len(args.alpha):
        parser.error(f"--alpha={args.alpha} has duplicates")
    for alpha in args.alpha:
        if not -1.0 <= alpha <= 0.0:
            parser.error(f"--alpha contains {alpha}, outside the allowed range [-1, 0]")
    if args.video_every is not None and args.video_every < 0:
        parser.error(f"--video-every={args.video_every} must be >= 0 (0: only the final video)")
    for name in ("env_steps", "num_envs", "iterations_per_eval", "checkpoint_every", "video_episodes",
                 "keep_exports", "devices", "full_buffer_chunk_size", "scan_unroll"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}={value} must be >= 1")
    if getattr(args, "final_goals", None) is not None and args.final_goals < 0:
        parser.error(f"--final-goals={args.final_goals} must be >= 0 (0: no final goal set)")
    if args.checkpoint_minutes is not None and not args.checkpoint_minutes > 0:
        parser.error(f"--checkpoint-minutes={args.checkpoint_minutes} must be > 0")
    if getattr(args, "pre_collection_steps", None) is not None and args.pre_collection_steps < 0:
        parser.error(f"--pre-collection-steps={args.pre_collection_steps} must be >= 0")
    return args
