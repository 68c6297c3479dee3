"""The experiments' command line: help and refusals come before any JAX import, the choice
lists agree with the library's, and options are never abbreviated."""

import subprocess
import sys

import pytest

from experiments import cli, presets, protocol


def test_choice_lists_agree_with_the_library():
    from skewfit_jax import learner_config, runtime, skew, vae_conv

    assert cli.MATMUL_PRECISIONS == runtime.MATMUL_PRECISIONS
    assert cli.VAE_LOSSES == vae_conv.LOSS_CONVENTIONS
    assert cli.CONV_IMPLEMENTATIONS == vae_conv.CONV_IMPLEMENTATIONS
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
