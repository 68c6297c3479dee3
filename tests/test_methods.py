"""--method: the paper's comparison methods as changes to an image task's learner config
(experiments/runner/methods.py). HER's relabelling itself: tests/test_replay.py."""

from __future__ import annotations

import numpy as np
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


@pytest.mark.parametrize("task", ["door", "pusher", "pickup"])
@pytest.mark.parametrize("protocol_name", ["paper", "release"])
@pytest.mark.parametrize("method", [m for m in methods.METHODS if m not in ("skewfit", "her")])
def test_each_method_changes_only_its_mechanism_and_names_a_source_for_each_setting(method, protocol_name, task):
    args = parse("--preset", "quick", "--method", method, "--protocol", protocol_name)
    assert args.alpha == [0.0]
    config = presets.image_task_configs(presets.IMAGE_TASKS[task], "quick", None, protocol.resolve(args))[0]
    changed = methods.apply(config, args)
    assert isinstance(changed, lc.LearnerConfig)
    definition = methods.DEFINITIONS[method]
    changes = methods.changes_of(definition, config)
    assert dataclasses_equal_but(config, changed, set(changes))
    assert all(getattr(changed, field) == value for field, value in changes.items())
    if method == "rig":
        assert changed == config  # RIG is Skew-Fit's α = 0 run
    assert all(any(source.startswith(field) for source in definition.sources) for field in changes)
    record = methods.record(args, changed)
    assert record["name"] == method and record["title"].startswith("RIG")
    assert set(record["settings"]) == set(changes)
    if method == "autogoal-gan":  # every goal of a set gets the original's 2 attempts, and not many more
        gan = changed.goal_gan
        assert gan.min_attempts == 2 and gan.iterations_per_goal_set == 5
        assert 2 * gan.goal_set_size <= changed.episodes_per_goal_set < 2 * gan.goal_set_size + 2
        assert record["settings"]["goal_gan"]["gan_goals"] == gan.gan_goals


@pytest.mark.parametrize("task, episodes, sizes", [("door", 25, (8, 4)), ("pusher", 50, (17, 8)),
                                                   ("pickup", 50, (17, 8))])
def test_the_goal_gans_set_is_sized_from_the_episodes_of_the_paper_preset(task, episodes, sizes):
    args = parse("--preset", "paper", "--method", "autogoal-gan")
    config = presets.image_task_configs(presets.IMAGE_TASKS[task], "paper", None, protocol.resolve(args))[0]
    gan = methods.apply(config, args).goal_gan
    assert methods.apply(config, args).episodes_per_goal_set == episodes
    assert (gan.gan_goals, gan.replayed_goals) == sizes
    with pytest.raises(ValueError, match="needs more than the 25 episodes a goal set gets"):
        lc.LearnerConfig(num_envs=1, episodes_per_iteration=5, episode_length=100, replay_capacity=1000,
                         sac_updates_per_block=100, goal_source="goal_gan")  # 30 goals × 2 attempts


def test_discerns_reward_needs_its_goal_buffer():
    with pytest.raises(ValueError, match="reward='discern' needs goal_source='diverse_buffer'"):
        lc.LearnerConfig(reward="discern")
    with pytest.raises(ValueError, match="exploration_bonus"):
        lc.LearnerConfig(exploration_bonus="vime")


def dataclasses_equal_but(a, b, fields: set[str]) -> bool:
    import dataclasses

    return all(getattr(a, f.name) == getattr(b, f.name) for f in dataclasses.fields(a) if f.name not in fields)


def test_a_skewed_alpha_is_refused_for_a_method_without_skew(capsys):
    with pytest.raises(SystemExit):
        parse("--method", "her", "--alpha", "-0.5", "0")
    assert "--method her: --alpha=[-0.5, 0.0]: RIG + HER does not skew" in capsys.readouterr().err
    assert parse("--method", "her", "--alpha", "0").alpha == [0.0]
    with pytest.raises(SystemExit):
        parse("--method", "vime")  # not a method of the paper's comparison


# Per method: the metric its own mechanism reports in metrics.jsonl, and the command line's
# extra flags. Each runs at the smallest size that runs every phase of it: 1,000 env steps in
# 2 chunks (SAC from the quick preset's second iteration), the goal GAN 2,500 in one chunk of 5
# iterations (its label round ends the fifth). The mechanisms that only read latents (HER's
# relabelling, the count and ICM bonuses, DISCERN's reward) run on states, which compile
# faster; the two that store observations and re-encode them (DISCERN-g's goal buffer, the
# GAN's decoded goals) run on images. experiments.evaluate reads the policy snapshot alone,
# the same for every method: HER's run checks it.
STATES = ("--observation", "state")
METHOD_RUNS = {
    "her": (None, STATES),
    "count": ("train/sac_exploration_bonus", STATES),
    "icm": ("train/sac_icm_forward_loss", STATES),
    "discern": ("train/sac_discern_accuracy", STATES),
    "discern-g": ("train/goals_held", ()),
    "autogoal-gan": ("train/gan_good_fraction", ("--env-steps", "2500", "--iterations-per-eval", "5")),
}


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(METHOD_RUNS))
def test_door_with_a_comparison_method_runs_end_to_end_and_records_it(tmp_path, method):
    """`python -m experiments.door --preset quick --method M` (module comment: the sizes): α = 0
    only, the method's settings in summary.json, its mechanism's metric in metrics.jsonl, every
    output written (videos on images), and for HER experiments.evaluate repeats its last evaluation."""
    import json
    import os

    from experiments import evaluate

    metric, flags = METHOD_RUNS[method]
    out = str(tmp_path / "run")
    summary = door.main(["--preset", "quick", "--method", method, "--seeds", "1", "--env-steps", "1000",
                         "--video-every", "0", *flags, "--out", out])
    assert summary["alphas"] == [0.0] and summary["notes"]["method"]["name"] == method
    for field, value in methods.DEFINITIONS[method].changes.items():
        recorded = summary["learner_config"][field]
        assert recorded == (list(value) if isinstance(value, tuple) else value), field
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert {row["alpha"] for row in rows} == {0.0} and max(row["chunk"] for row in rows) == (
        1 if "--iterations-per-eval" in flags else 2)
    assert any(row.get("train/sac_q_loss") is not None for row in rows)  # SAC trained
    if metric is not None:
        values = [row[metric] for row in rows if row.get(metric) is not None]
        assert values and all(np.isfinite(values)), (metric, values)
    outputs = ["args.json", "summary.json", "learning_curve.png", "goal_samples.png", "tensorboard", "exports",
               "checkpoints"]
    for name in outputs + ([] if flags == STATES else ["videos/final", "reached_goals.npz"]):
        assert os.path.exists(os.path.join(out, name)), name
    with open(os.path.join(out, "args.json")) as f:
        assert json.load(f)["method"] == method
    proposed = os.path.join(out, "goal_samples_method.npz")  # the goals the GAN and DISCERN's buffer propose
    assert os.path.isfile(proposed) == (method in ("discern-g", "discern", "autogoal-gan")), method
    if os.path.isfile(proposed):
        with np.load(proposed) as data:
            assert data["goals"].shape[:2] == (1, 1) and data["valid"].shape == data["goals"].shape[:3]
    if method == "her":
        assert evaluate.main([out])["comparison"]["agrees_with_the_run"]
