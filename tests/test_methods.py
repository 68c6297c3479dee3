"""--method: the paper's comparison methods as changes to an image task's learner config
(experiments/runner/methods.py). HER's relabelling itself: tests/test_replay.py."""

from __future__ import annotations

import pytest

from experiments import door
from experiments.runner import cli, methods, presets, protocol
from skewfit_jax import learner_config as lc


def parse(*flags: str):
    parser = presets.parser("door", "")
    argv = ["--out", "unused", *flags]
    args = cli.parse_args(parser, argv)
    methods.settle_alphas(parser, args, argv)
    return args


def test_every_choice_is_defined_and_skewfit_changes_nothing():
    assert methods.METHODS == tuple(methods.DEFINITIONS)
    args = parse("--preset", "quick")
    config = presets.image_task_configs(door.SETTINGS, "quick", None, protocol.resolve(args))[0]
    assert methods.apply(config, args) == config and args.alpha == [door.SETTINGS.alpha, 0.0]


@pytest.mark.parametrize("protocol_name", ["paper", "release"])
def test_her_relabels_four_fifths_with_future_states_and_explores_towards_prior_goals(protocol_name):
    args = parse("--preset", "quick", "--method", "her", "--protocol", protocol_name)
    assert args.alpha == [0.0]  # the default alphas' α < 0 do not apply to a method without skew
    config = presets.image_task_configs(door.SETTINGS, "quick", None, protocol.resolve(args))[0]
    her = methods.apply(config, args)
    assert isinstance(her, lc.LearnerConfig)  # validated again
    assert her.relabel_fractions == pytest.approx((0.2, 0.0, 0.8)) and her.goal_source == "prior"
    assert dataclasses_equal_but(config, her, {"relabel_fractions", "goal_source"})
    record = methods.record(args)
    assert record["name"] == "her" and record["settings"]["goal_source"] == "prior"
    assert set(record["sources"]) == {"relabel_fractions", "goal_source"}


def dataclasses_equal_but(a, b, fields: set[str]) -> bool:
    import dataclasses

    return all(getattr(a, f.name) == getattr(b, f.name) for f in dataclasses.fields(a) if f.name not in fields)


def test_a_skewed_alpha_is_refused_for_a_method_without_skew(capsys):
    with pytest.raises(SystemExit):
        parse("--method", "her", "--alpha", "-0.5", "0")
    assert "--method her: --alpha=[-0.5, 0.0]: RIG + HER does not skew" in capsys.readouterr().err
    assert parse("--method", "her", "--alpha", "0").alpha == [0.0]
    with pytest.raises(SystemExit):
        parse("--method", "icm")


@pytest.mark.slow
def test_door_with_her_runs_end_to_end_and_records_its_method(tmp_path):
    """`python -m experiments.door --preset quick --method her` to 1,000 env steps (SAC in
    the last iteration): α = 0 only, the method's settings in summary.json, every output written, and
    experiments.evaluate repeats its last evaluation."""
    import json
    import os

    from experiments import evaluate

    out = str(tmp_path / "run")
    summary = door.main(["--preset", "quick", "--method", "her", "--seeds", "1", "--env-steps", "1000",
                         "--video-every", "0", "--out", out])
    assert summary["alphas"] == [0.0] and summary["notes"]["method"]["name"] == "her"
    assert summary["learner_config"]["relabel_fractions"] == pytest.approx([0.2, 0.0, 0.8])
    assert summary["learner_config"]["goal_source"] == "prior"
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert {row["alpha"] for row in rows} == {0.0} and max(row["chunk"] for row in rows) == 2
    assert any(row.get("train/sac_q_loss") is not None for row in rows)  # SAC trained on HER's batches
    for name in ("args.json", "summary.json", "learning_curve.png", "goal_samples.png", "reached_goals.npz",
                 "videos/final", "tensorboard", "exports", "checkpoints"):
        assert os.path.exists(os.path.join(out, name)), name
    with open(os.path.join(out, "args.json")) as f:
        assert json.load(f)["method"] == "her"
    assert evaluate.main([out])["comparison"]["agrees_with_the_run"]
