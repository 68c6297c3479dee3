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
