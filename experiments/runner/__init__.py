"""What every experiment command shares: the command line, the host loop and the run folder.

    cli.py              the command line: one parser, validated before anything heavy is imported
    presets.py          the image tasks' settings and presets as data, and `main(name, argv)` of a task
    protocol.py         the paper's text against the authors' release: one switch, each setting on its own
    task.py             what a task is (Task) and how --num-envs / --iterations-per-eval
                        reach its learner config, with their refusals
    host_loop.py        init or resume, compile, chunks, progress, checkpoints: the run of every RL experiment
    records.py          metrics.jsonl rows of a chunk, the checks on them (non-finite losses), summary.json
    run_folder.py       one writer at a time, rows written whole, signals that wait for a checkpoint
    final_outputs.py    the end of a finished run: each derived output on its own, the final goal set,
                        a run folder's figures drawn again (`python -m experiments.plot_results RUN_DIR`)
    plots.py            the figures every RL experiment writes into its run folder, each task's headline metric
    videos.py           videos of evaluation episodes: the goal image beside the frames the policy saw
    tensorboard_log.py  TensorBoard event files of a run folder (tensorboardX)
    policy_export.py    policy + VAE exports of a run folder, one per evaluation

Nothing here is a command: the commands are the modules of `experiments` itself
(`python -m experiments.door` etc.), and nothing here imports one (imports go commands ->
runner -> skewfit_jax -> envs_mjx; `tests/test_import_graph.py`).
"""
