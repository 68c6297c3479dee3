"""Diagnostics and benchmarks: measurements of the envs and the learner, not training runs.

Each runs as `python -m experiments.diagnostics.NAME --help`:

    bench_envs         env steps per second of the MJX tasks, physics only and physics + rendering
    bench_learner      the fused learner's throughput at the paper's update ratio, chunk and phase
    program_census     what the chunk's programs are made of: loops, branches, calls and size
    trace_summary      a compiled program's kernels from one `jax.profiler` trace (a library for
                       `bench_learner --trace`; no command line of its own)
    solver_check       how much the MJX solver's iteration limits change a task's physics
    density_precision  what the density pass in bfloat16 changes against float32
    hand_visibility    how much of Door's hand the images and the VAE see, with and without `--door-arm`
    vae_check          whether the conv VAE carries information on a task's frames; loss conventions
    brax_sanity        the envs under brax: a short brax PPO run on Visual Pusher's states
    envs_gallery       picture gallery of the MJX tasks: what the 48x48 camera sees
    host_door_compare  Door on MuJoCo's C engine and renderer against MJX and the ray caster

and, imported by bench_learner and program_census (no command line of its own):

    paper_task         the task's `--preset paper --protocol paper` Task, as its command line builds it
"""
