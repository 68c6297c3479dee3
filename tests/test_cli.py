"""The experiments' command line: help and refusals come before any JAX import, the choice
lists agree with the library's, and options are never abbreviated."""

import subprocess
import sys

import pytest

from experiments.runner import cli, presets, protocol


def test_choice_lists_agree_with_the_library():
    from skewfit_jax import learner_config, runtime, sac, skew, vae_conv

    assert cli.MATMUL_PRECISIONS == runtime.MATMUL_PRECISIONS
    assert cli.VAE_LOSSES == vae_conv.LOSS_CONVENTIONS
    assert cli.CONV_IMPLEMENTATIONS == vae_conv.CONV_IMPLEMENTATIONS
    assert cli.DENSITY_DTYPES == vae_conv.DENSITY_DTYPES
    assert cli.SAC_PRECISIONS == sac.NETWORK_PRECISIONS
    assert protocol.DENSITY_ESTIMATORS == skew.DENSITY_ESTIMATORS
    assert protocol.DECODER_OUTPUTS == vae_conv.DECODER_OUTPUTS
    assert protocol.ROLLOUT_GOAL_IMAGES == learner_config.ROLLOUT_GOAL_IMAGES
    assert protocol.RELABEL_GOALS == learner_config.RELABEL_GOAL_SOURCES


def test_help_imports_neither_jax_nor_mujoco_and_prints_no_warp_notice():
    code = ("import sys\n"
            "from experiments import door\n"
            "try:\n    door.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('HEAVY', sorted(m for m in ('jax', 'mujoco', 'brax') if m in sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "HEAVY []" in result.stdout, result.stdout[-500:]
    assert "--protocol" in result.stdout and "warp" not in result.stdout + result.stderr


def test_options_are_not_abbreviated():
    parser = presets.parser("door", "")
    with pytest.raises(SystemExit):
        cli.parse_args(parser, ["--out", "x", "--alph", "-0.5"])  # --alpha, abbreviated
    args = cli.parse_args(parser, ["--out", "x", "--alpha", "-0.5"])
    assert args.alpha == [-0.5]


@pytest.mark.parametrize("flags, message", [
    (["--alpha", "0.5"], "outside the allowed range"),
    (["--seeds", "0"], "--seeds=0 must be >= 1"),
    (["--pre-collection-steps", "-1"], "--pre-collection-steps=-1 must be >= 0"),
    (["--full-buffer-chunk-size", "0"], "--full-buffer-chunk-size=0 must be >= 1"),
    (["--scan-unroll", "0"], "--scan-unroll=0 must be >= 1"),
    ([], "--out DIR is required"),
])
def test_bad_values_are_refused_with_the_field_and_value(flags, message, capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(presets.parser("door", ""), (["--out", "x"] if flags else []) + flags)
    assert message in capsys.readouterr().err


def test_out_must_be_a_new_or_empty_folder(tmp_path, capsys):
    parser = presets.parser("door", "")
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SystemExit):
        cli.parse_args(parser, ["--out", str(tmp_path / "a_file")])
    assert "is a file" in capsys.readouterr().err
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit):
        cli.parse_args(parser, ["--out", str(tmp_path / "other")])
    assert "is not empty (1 entries: notes.txt): pass a new or empty folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.parse_args(parser, ["--out", str(tmp_path / "empty")]).task == "door"


def test_resume_takes_no_other_option_and_only_its_own_task(tmp_path, capsys):
    import json

    run = tmp_path / "run"
    run.mkdir()
    (run / "args.json").write_text(json.dumps({"task": "pusher", "preset": "quick"}))
    with pytest.raises(SystemExit):
        cli.parse_args(presets.parser("door", ""), ["--resume", str(run), "--seeds", "5", "--env-steps", "9"])
    assert "--env-steps, --seeds cannot change them" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.parse_args(presets.parser("door", ""), ["--resume", str(run)])
    assert "is a run of experiments.pusher, not of experiments.door" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.parse_args(presets.parser("door", ""), ["--resume", str(tmp_path / "missing")])
    assert "does not exist (not a run folder)" in capsys.readouterr().err
    assert cli.parse_args(presets.parser("pusher", ""), ["--resume", str(run)]).preset == "quick"


def test_the_speed_and_precision_options_reach_the_configs_and_summary_json():
    """--full-buffer-chunk-size, --scan-unroll, --flat-optimizer-state and the per-phase
    precisions land in the LearnerConfig / SACConfig / density options the task is built
    from (summary.json records those configs and `records.precision_policy`); left out, the
    preset's values and the process's precision."""
    from experiments.runner import records

    parser = presets.parser("door", "")
    settings = presets.IMAGE_TASKS["door"]
    given = cli.parse_args(parser, ["--out", "x", "--full-buffer-chunk-size", "4096", "--scan-unroll", "4",
                                    "--flat-optimizer-state", "on", "--vae-matmul-precision", "tensorfloat32",
                                    "--refresh-matmul-precision", "bfloat16", "--sac-matmul-precision", "high"])
    for args, chunk, unroll, flat, vae, refresh, sac in ((given, 4096, 4, True, "tensorfloat32", "bfloat16", "high"),
                                                         (cli.parse_args(parser, ["--out", "x"]),
                                                          1024, 1, False, None, None, None)):
        config, sac_config, density, _ = presets.image_task_configs(settings, "paper", None)
        config, sac_config, density = presets.apply_speed_options(config, sac_config, density, args)
        assert (config.full_buffer_chunk_size, density["density_chunk_size"]) == (chunk, chunk)
        assert (config.vae_loop_unroll, sac_config.scan_unroll) == (unroll, unroll)
        from experiments.runner import protocol

        _, vae_config, _ = presets.image_model(settings, args, protocol.PAPER, density)
        assert vae_config.flat_optimizer_state is flat  # the conv VAE's Adam (SAC's parameters are always flat)
        assert records.precision_policy("highest", config, sac_config) == {
            "process": "highest", "vae_training": vae or "highest", "refresh_and_density": refresh or "highest",
            "sac_networks": sac or "highest", "rollout_encoder_and_renderer": "highest"}
    with pytest.raises(SystemExit, match="vae_loop_unroll=3 must divide vae_schedule.mle_batches=1000"):
        presets.apply_speed_options(config, sac_config, density, cli.parse_args(parser, ["--out", "x", "--scan-unroll",
                                                                                         "3"]))
