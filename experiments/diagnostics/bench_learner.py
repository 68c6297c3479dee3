"""Throughput of the fused learner at the paper's update ratio, chunk by chunk and phase by phase.

    python -m experiments.diagnostics.bench_learner --out DIR [--task door|pusher|pickup]
        [--seeds 1 8] [--alpha -0.5 [0]] [--chunks 3] [--num-envs 1] [--phases]
        [--matmul-precision highest] [--vae-conv-implementation matmul lax] [--density-dtype float32 bfloat16]
        [--sac-matmul-precision process tensorfloat32] [--trace]
        [--chunk-size 1024 8192] [--scan-unroll 1 4] [--flat-optimizer-state off on]
        [--vae-matmul-precision process tensorfloat32] [--refresh-matmul-precision process tensorfloat32]
        [--xla-command-buffer FLAG_VALUE]

The Door experiment's program (3 Skew-Fit + 3 RIG seeds, 5 envs each) is
`--seeds 3 --alpha -0.5 0 --num-envs 5`.

For each seed count S and the A alphas given: the task's `--preset paper` configuration (1 env, 500 exploration
steps per iteration, 2 SAC updates of batch 1024 per env step, replay 100K, VAE batch 128,
density K = 10 over the whole buffer) with two changes that put every timed chunk in the
steady state of a long run: SAC updates from the first step (min_env_steps_before_training
= 0) and the VAE schedule's skewed phase from the first epoch (mle_epochs = 0: 200 VAE
batches, latent refresh of all 100K slots and a density pass over them every epoch: the
buffer starts with every slot counted as written, `--empty-buffer` turns that off).
One chunk = one iteration + its evaluation (10 deterministic episodes), as in training
(`learner.run_chunk`: `train_chunk`, then the `evaluate` program).
Reports the compiled programs' size by phase (`experiments.diagnostics.program_census`: `train_chunk` and `evaluate`), their compile time (lower + compile of both, the two compiles side by side; `trace_and_lower_s` is its first part, the
Python tracing and lowering to StableHLO, which a warm compilation cache does not save), the median of `--chunks` timed chunks
after one warm-up chunk, env steps/s = 500 · A · S / t and SAC updates/s = 1000 · A · S / t
(summed over the A · S runs; the density pass runs for the alpha != 0 runs only). `--phases` then times each phase alone (`Trainer.phases`:
rollout, sac, vae, refresh, density, evaluate; refresh and density are parts of vae),
`--chunks` repeats each after a warm-up, to show where the chunk's time goes.
`--vae-conv-implementation matmul lax` repeats everything for each conv implementation,
`--density-dtype float32 bfloat16` for each density-pass dtype, `--sac-matmul-precision process tensorfloat32` for the
SAC networks at the process's precision and at their own; likewise `--vae-matmul-precision` (the VAE's
training batches) and `--refresh-matmul-precision` (latent refresh and density pass).
`--chunk-size 1024 8192` for each full-buffer chunk size (`--full-buffer-chunk-size`: refresh, density
and every pass over the buffer), `--scan-unroll 1 4` for each unroll of the SAC update scan and the VAE
batch loop, `--flat-optimizer-state off on` for the conv VAE's Adam over pytrees and over flat vectors
(SAC's parameters are one raveled vector either way).
Every option given several values is swept: the variants are their product (in the order above).
`--xla-command-buffer VALUE` sets XLA_FLAGS' `--xla_gpu_enable_command_buffer=VALUE` (comma-separated
command types, e.g. FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL; "" turns command buffers off)
for the whole process before JAX starts its backend (one value per call: run the bench again for
another; a CPU ignores it); bench_learner.json records it and the XLA_FLAGS in effect.
`--trace` profiles one more chunk (`experiments.diagnostics.trace_summary`): kernels summed by name.
Writes DIR/bench_learner.json and prints one line per configuration (and phase).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp

from experiments.diagnostics import program_census, trace_summary
from experiments.diagnostics.paper_task import TASKS, paper_task
from skewfit_jax import learner, runtime, vae_conv
from skewfit_jax import sac as sac_lib


def bench_one(task_name: str, num_seeds: int, num_chunks: int, num_envs: int | None, alphas: list[float],
              full_buffer: bool = True, replay_capacity: int | None = None, phases: bool = False,
              conv_implementation: str = "matmul", trace_dir: str | None = None,
              density_dtype: str = "float32",
              sac_matmul_precision: str | None = None, batch_sizes: dict | None = None, **speed_options) -> dict:
    """One variant, timed. speed_options: `paper_task.SPEED_OPTIONS` (None: the preset's);
    batch_sizes: {"sac_batch_size": B, "vae_batch_size": b} overrides (smoke tests only)."""
    task = paper_task(task_name, num_envs, conv_implementation, density_dtype,
                      sac_matmul_precision=sac_matmul_precision, **speed_options)
    config = dataclasses.replace(task.learner_config, min_env_steps_before_training=0,
                                 vae_schedule=dataclasses.replace(task.learner_config.vae_schedule, mle_epochs=0))
    if replay_capacity is not None:
        config = dataclasses.replace(config, replay_capacity=replay_capacity)
    config = dataclasses.replace(config, **{name: value for name, value in (batch_sizes or {}).items()
                                            if value is not None})
    trainer = learner.make_train(config, task.env, task.model, task.sac_config, task.eval_goals, alphas)
    carry = trainer.init(jax.random.PRNGKey(0), num_seeds)
    if full_buffer:  # the steady state of a long run: every slot counts as written
        replay = carry.runs.replay
        carry = carry.replace(runs=carry.runs.replace(replay=replay.replace(
            steps_written=jnp.full_like(replay.steps_written, trainer.replay_config.capacity_per_env))))
    start = time.perf_counter()
    with runtime.CompileLog() as compile_log:
        trainer = learner.compile_chunk_programs(trainer, carry)
    compile_s = time.perf_counter() - start
    lower_s = sum(compile_log.summary()[stage] for stage in ("trace_s", "lower_s"))
    # what this backend compiled, by phase
    program = {name: program_census.optimized_hlo_census(getattr(trainer, name).as_text())
               for name in ("train_chunk", "evaluate")}

    def run_chunk():
        """A chunk and its evaluation, finished on the device; its outputs."""
        nonlocal carry
        carry, outputs = learner.run_chunk(trainer, carry)
        jax.block_until_ready(carry)
        return outputs

    run_chunk()  # warm-up
    times = []
    for _ in range(num_chunks):
        start = time.perf_counter()
        outputs = run_chunk()
        times.append(time.perf_counter() - start)
    if outputs is None or not outputs.evaluated:
        raise RuntimeError("a timed chunk was not evaluated")
    flags = jax.device_get(outputs.phase_flags)
    if not (bool(flags["sac"].all()) and bool(flags["vae"].all()) and bool(flags["skew"].all())):
        raise RuntimeError(f"a timed chunk skipped a phase: {flags}")
    median = statistics.median(times)
    steps = config.env_steps_per_iteration * config.iterations_per_evaluation
    updates = config.sac_updates_per_iteration * config.iterations_per_evaluation
    trace = None
    if trace_dir is not None:  # one more chunk under the profiler: its kernels, summed by name
        trace = trace_summary.trace_call(run_chunk, trace_dir)
        trace["optimized_hlo"] = {name: trace_summary.write_hlo(getattr(trainer, name), os.path.join(trace_dir, f"{name}.hlo.txt.gz"))
                                  for name in ("train_chunk", "evaluate")}
        print(f"[bench_learner]   traced chunk: {trace['traced_wall_s']:.2f}s wall, {trace['kernels']:,} kernels "
              f"({trace['distinct_kernels']:,} distinct), device busy {trace['device_time_s']:.2f}s", flush=True)
    phase_times = time_phases(trainer, carry, num_chunks) if phases else None
    num_runs = num_seeds * len(alphas)
    return {"task": task_name, "seeds": num_seeds, "alphas": alphas, "runs": num_runs, "num_envs": config.num_envs,
            "vae_conv_implementation": conv_implementation, "density_dtype": density_dtype,
            "sac_matmul_precision": sac_matmul_precision or "process",
            "full_buffer_chunk_size": config.full_buffer_chunk_size, "scan_unroll": task.sac_config.scan_unroll,
            "vae_loop_unroll": config.vae_loop_unroll,
            "flat_optimizer_state": speed_options.get("flat_optimizer_state"),
            "vae_matmul_precision": config.vae_matmul_precision or "process",
            "refresh_matmul_precision": config.refresh_matmul_precision or "process",
            "loop_bodies": {name: census["loop_bodies"] for name, census in program.items()},
            "env_steps_per_chunk_per_run": steps, "sac_updates_per_chunk_per_run": updates,
            "sac_batch_size": config.sac_batch_size, "vae_batch_size": config.vae_batch_size, "vae_batches_per_chunk": config.vae_schedule.skew_batches,
            "replay_capacity": config.replay_capacity, "full_buffer": full_buffer, "compile_s": compile_s, "trace_and_lower_s": lower_s, "chunk_s": times, "program": program,
            "median_chunk_s": median, "env_steps_per_s": steps * num_runs / median,
            "sac_updates_per_s": updates * num_runs / median, "phases": phase_times, "trace": trace}


def time_phases(trainer, carry, num_repeats: int) -> dict:
    """{phase: {"compile_s", "median_s", "times_s"}} for each of `learner.PHASES` alone
    (`Trainer.phases`) on the carry reached by the timed chunks: where a chunk's time goes."""
    result = {}
    for name in learner.PHASES:
        phase = trainer.phases[name]
        start = time.perf_counter()
        compiled = phase.lower(carry).compile()
        compile_s = time.perf_counter() - start
        carry, metrics = compiled(carry)  # warm-up
        jax.block_until_ready(metrics)
        times = []
        for _ in range(num_repeats):
            start = time.perf_counter()
            carry, metrics = compiled(carry)
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - start)
        result[name] = {"compile_s": compile_s, "median_s": statistics.median(times), "times_s": times}
        print(f"[bench_learner]   phase {name}: {result[name]['median_s']:.3f}s (compile {compile_s:.1f}s)", flush=True)
    return result


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.diagnostics.bench_learner", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    parser.add_argument("--out", required=True)
    parser.add_argument("--task", choices=TASKS, default="door")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--chunks", type=int, default=3, help="timed chunks per configuration (after 1 warm-up)")
    parser.add_argument("--num-envs", type=int, default=None, help="envs per run (paper: 1)")
    parser.add_argument("--alpha", type=float, nargs="+", default=[-0.5],
                        help="the alpha axis (e.g. -0.5 0: Skew-Fit and RIG, the experiments' program shape)")
    parser.add_argument("--empty-buffer", action="store_true",
                        help="start from an empty replay buffer (default: every slot counts as written, so each "
                             "refresh encodes and scores all of them, as late in a long run)")
    parser.add_argument("--phases", action="store_true",
                        help=f"also time each phase alone ({', '.join(learner.PHASES)}): where a chunk's time goes")
    parser.add_argument("--replay-capacity", type=int, default=None, help="override the paper's 100K (smoke tests)")
    parser.add_argument("--sac-batch-size", type=int, default=None, help="override the paper's 1024 (smoke tests)")
    parser.add_argument("--vae-batch-size", type=int, default=None, help="override the paper's 128 (smoke tests)")
    parser.add_argument("--matmul-precision", default="highest", choices=list(runtime.MATMUL_PRECISIONS))
    parser.add_argument("--vae-conv-implementation", nargs="+", default=["matmul"],
                        choices=list(vae_conv.CONV_IMPLEMENTATIONS),
                        help="time each (in this order, same call): matmul (default) and/or lax (cuDNN convs)")
    parser.add_argument("--density-dtype", nargs="+", default=["float32"], choices=list(vae_conv.DENSITY_DTYPES),
                        help="time each (same call): the density pass's encoder and decoder in float32 (default) "
                             "and/or bfloat16")
    parser.add_argument("--sac-matmul-precision", nargs="+", default=["process"],
                        choices=("process",) + sac_lib.NETWORK_PRECISIONS,
                        help="time each (same call): the SAC networks at the process's precision (default, "
                             "--matmul-precision) and/or at their own, e.g. tensorfloat32")
    parser.add_argument("--vae-matmul-precision", nargs="+", default=["process"],
                        choices=("process",) + runtime.MATMUL_PRECISIONS,
                        help="time each (same call): the VAE's training batches at the process's precision "
                             "(default) and/or at their own")
    parser.add_argument("--refresh-matmul-precision", nargs="+", default=["process"],
                        choices=("process",) + runtime.MATMUL_PRECISIONS,
                        help="time each (same call): the latent refresh and density pass at the process's "
                             "precision (default) and/or at their own")
    parser.add_argument("--chunk-size", type=int, nargs="+", default=[None], metavar="C",
                        help="time each (same call): the full-buffer chunk size (refresh, density and every pass "
                             "over the buffer; default: the paper preset's 1024)")
    parser.add_argument("--scan-unroll", type=int, nargs="+", default=[1], metavar="U",
                        help="time each (same call): SAC updates and VAE batches per iteration of their loops "
                             "(1, default; U must divide 1000 and 200, the paper's VAE batch counts)")
    parser.add_argument("--flat-optimizer-state", nargs="+", default=["off"], choices=("off", "on"),
                        help="time each (same call): Adam over pytrees (off, default) and/or over one flat "
                             "vector per network (on, optax.flatten)")
    parser.add_argument("--xla-command-buffer", default=None, metavar="VALUE",
                        help="set XLA_FLAGS --xla_gpu_enable_command_buffer=VALUE for this process before JAX "
                             "starts (e.g. FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL; '' for none); "
                             "default: XLA_FLAGS as given (XLA's own default)")
    parser.add_argument("--trace", action="store_true",
                        help="also trace one more chunk with jax.profiler (DIR/trace_*/trace: Perfetto / TensorBoard) "
                             "and report its kernels' time summed by name")
    args = parser.parse_args(argv)
    if args.chunks < 1 or min(args.seeds) < 1:
        parser.error(f"--chunks={args.chunks} and every --seeds value {args.seeds} must be >= 1")
    if any(not -1.0 <= alpha <= 0.0 for alpha in args.alpha) or len(set(args.alpha)) != len(args.alpha):
        parser.error(f"--alpha={args.alpha} must be distinct values in [-1, 0]")
    for name in ("chunk_size", "scan_unroll"):
        if any(value is not None and value < 1 for value in getattr(args, name)):
            parser.error(f"every --{name.replace('_', '-')} value {getattr(args, name)} must be >= 1")
    if args.xla_command_buffer is not None:
        try:
            set_xla_command_buffer(args.xla_command_buffer)
        except RuntimeError as error:
            parser.error(str(error))
    settings = runtime.configure_jax(args.matmul_precision)  # every S is a new shape: no cache hit
    os.makedirs(args.out, exist_ok=True)
    results = []
    configurations = list(itertools.product(
        args.vae_conv_implementation, args.density_dtype, args.sac_matmul_precision,
        args.vae_matmul_precision, args.refresh_matmul_precision, args.chunk_size, args.scan_unroll,
        args.flat_optimizer_state, args.seeds))
    for (conv_implementation, density_dtype, sac_precision, vae_precision, refresh_precision, chunk_size,
         unroll, flat, num_seeds) in configurations:
        variant = (f"{conv_implementation}_{density_dtype}_sac_{sac_precision}_vae_{vae_precision}_"
                   f"refresh_{refresh_precision}_chunk_{chunk_size or 'preset'}_unroll_{unroll}_flat_{flat}")
        trace_dir = os.path.join(args.out, f"trace_{variant}_S{num_seeds}")
        try:
            result = bench_one(args.task, num_seeds, args.chunks, args.num_envs, args.alpha,
                               not args.empty_buffer, args.replay_capacity, args.phases, conv_implementation,
                               trace_dir if args.trace else None, density_dtype,
                               None if sac_precision == "process" else sac_precision,
                               full_buffer_chunk_size=chunk_size, scan_unroll=unroll, flat_optimizer_state=flat,
                               vae_matmul_precision=None if vae_precision == "process" else vae_precision,
                               refresh_matmul_precision=None if refresh_precision == "process" else refresh_precision,
                               batch_sizes={"sac_batch_size": args.sac_batch_size,
                                            "vae_batch_size": args.vae_batch_size})
        except (ValueError, SystemExit) as error:  # settings the configs refuse
            parser.error(str(error))
        result["variant"] = variant
        results.append(result)
        bodies = result["loop_bodies"]["train_chunk"]
        print(f"[bench_learner] {args.task} convs={conv_implementation} density={density_dtype} "
              f"sac_precision={sac_precision} vae_precision={vae_precision} refresh_precision={refresh_precision} "
              f"chunk={result['full_buffer_chunk_size']} unroll={unroll} flat={flat} "
              f"loop-body kernels: {body_kernels_line(bodies)} "
              f"alphas={args.alpha} S={num_seeds} "
              f"E={result['num_envs']}: compile {result['compile_s']:.1f}s (trace + lower {result['trace_and_lower_s']:.1f}s), chunk "
              f"{result['median_chunk_s']:.2f}s (median of {args.chunks}) -> {result['env_steps_per_s']:,.0f} env "
              f"steps/s, {result['sac_updates_per_s']:,.0f} SAC updates/s (batch {result['sac_batch_size']})",
              flush=True)
    # device / backend / jax / python repeat fields of `runtime`, kept at the top for existing readers
    summary = {"device": settings["device_kinds"][0], "backend": settings["backend"],
               "jax": settings["jax_version"], "python": settings["python_version"], "runtime": settings,
               "xla_flags": os.environ.get("XLA_FLAGS", ""), "xla_command_buffer": args.xla_command_buffer,
               "args": vars(args), "results": results}
    with open(os.path.join(args.out, "bench_learner.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


def body_kernels_line(bodies: dict) -> str:
    """"vae_step 123, sac_update 456" from `program_census.loop_body_kernels` (None: not found)."""
    return ", ".join(f"{name} {None if body is None else body['kernels']}" for name, body in bodies.items())


COMMAND_BUFFER_FLAG = "--xla_gpu_enable_command_buffer"


def set_xla_command_buffer(value: str) -> str:
    """Put `--xla_gpu_enable_command_buffer=value` in XLA_FLAGS (replacing one already there);
    returns the new XLA_FLAGS. XLA reads the flags when JAX starts its backend, so this
    raises RuntimeError once a backend is running (the value would be silently ignored)."""
    from jax._src import xla_bridge

    started = getattr(xla_bridge, "backends_are_initialized", None)  # private: say so where a jax lacks it
    if started is None:
        print(f"[bench_learner] this jax {jax.__version__} cannot tell whether its backend started; "
              f"--xla-command-buffer is set before any device work here", flush=True)
    elif started():
        raise RuntimeError(f"--xla-command-buffer={value!r}: JAX's backend already started, so XLA would ignore "
                           f"the flag; set it before anything runs on a device")
    kept = [flag for flag in os.environ.get("XLA_FLAGS", "").split()
            if not flag.startswith(COMMAND_BUFFER_FLAG + "=")]
    os.environ["XLA_FLAGS"] = " ".join(kept + [f"{COMMAND_BUFFER_FLAG}={value}"])
    return os.environ["XLA_FLAGS"]


if __name__ == "__main__":
    main()
