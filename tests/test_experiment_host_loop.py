"""The experiments' host loop: it refuses to start a fresh run over an existing one, and a
run end to end writes every output a user opens."""

import argparse
import json
import os

import jax.numpy as jnp
import pytest

from experiments.runner import host_loop
from skewfit_jax import checkpoint


def test_a_fresh_run_into_a_dir_with_checkpoints_stops_before_any_work(tmp_path):
    checkpoint.save_checkpoint(tmp_path / "checkpoints", 6, {"x": jnp.zeros(3)}, {"completed_chunks": 6})
    args = argparse.Namespace(out=str(tmp_path), resume=None)
    with pytest.raises(SystemExit, match=r"already holds a run \(checkpoint after 6 chunks.*--resume"):
        host_loop.run(None, args, {})  # task=None: it must stop before touching the task
    assert not (tmp_path / "args.json").exists()  # the old run's args are not overwritten


def test_a_fresh_run_into_an_empty_dir_passes_the_check(tmp_path):
    host_loop.refuse_to_overwrite_a_run(str(tmp_path / "new"))
    (tmp_path / "checkpoints").mkdir()
    host_loop.refuse_to_overwrite_a_run(str(tmp_path))  # an empty checkpoints folder holds no run


@pytest.mark.slow
def test_an_experiment_writes_every_output_a_user_opens(tmp_path):
    """`python -m experiments.pointmass` end to end (quick preset cut to 2 chunks): one
    metrics row per evaluation, seed and alpha; summary.json; the three PNGs."""
    from experiments import pointmass

    out = str(tmp_path / "run")
    summary = pointmass.main(["--preset", "quick", "--seeds", "1", "--alpha", "-0.5", "0", "--env-steps", "2000",
                              "--out", out])
    with open(os.path.join(out, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    assert sorted((r["chunk"], r["alpha"]) for r in rows) == [(c, a) for c in (0, 1, 2) for a in (-0.5, 0.0)]
    assert all(r["seed"] == 0 and "final_distance" in r for r in rows)
    assert [r["env_steps"] for r in rows if r["alpha"] == 0.0] == [0, 1000, 2000]
    with open(os.path.join(out, "summary.json")) as f:
        assert json.load(f)["final_headline"] == json.loads(json.dumps(summary["final_headline"]))
    assert set(summary["final_headline"]) == {"-0.5", "0"}
    for name in ("learning_curve.png", "eval_metrics.png", "goal_samples.png"):
        with open(os.path.join(out, name), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n", name


@pytest.mark.slow
def test_a_release_run_whose_first_rows_have_no_evaluation_ends_with_every_output(tmp_path, monkeypatch, capsys):
    """Door on states, `--protocol release` with two chunks of pre-collection (rows without an
    evaluation, as the release's 10K steps leave at paper size) and the paper-size final goal
    set: exit 0 and every output. Then `--resume` of the finished run, with one figure forced
    to fail, writes the others again without training, names the missing one in its last
    lines and exits 3."""
    from experiments import door
    from experiments.runner import final_outputs, plots

    out = str(tmp_path / "run")
    summary = door.main(["--preset", "quick", "--observation", "state", "--protocol", "release",
                         "--pre-collection-steps", "1000", "--env-steps", "2000", "--seeds", "1",
                         "--final-goals", "100", "--out", out])
    with open(os.path.join(out, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    assert [r["evaluated"] for r in rows if r["alpha"] == 0.0] == [False, True, True, True]
    assert not any(k.startswith("final_") for r in rows if not r["evaluated"] for k in r)
    for name in ("learning_curve.png", "eval_metrics.png", "goal_samples.png"):
        with open(os.path.join(out, name), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n", name
    whole = summary["final_goal_set"]
    assert whole["episodes_per_run"] == 100 and set(whole["headline"]) == {"-0.5", "0"}
    assert all(0.0 <= v["mean"] < 1.0 for v in whole["headline"].values())
    assert "over the final goal set (100 goals per run)" in capsys.readouterr().out

    for name in ("summary.json", "learning_curve.png", "eval_metrics.png", "goal_samples.png"):
        os.remove(os.path.join(out, name))

    def broken(*args, **kwargs):
        raise ZeroDivisionError("forced")

    monkeypatch.setattr(plots, "plot_eval_metrics", broken)
    with pytest.raises(SystemExit) as stopped:
        door.main(["--resume", out])
    assert stopped.value.code == final_outputs.EXIT_OUTPUTS_MISSING
    printed = capsys.readouterr().out
    assert "all 4 chunks are done" in printed and " chunk 1/4 " not in printed
    assert "eval_metrics.png (ZeroDivisionError: forced)" in printed.strip().splitlines()[-1]
    assert not os.path.exists(os.path.join(out, "eval_metrics.png"))
    for name in ("summary.json", "learning_curve.png", "goal_samples.png"):
        assert os.path.isfile(os.path.join(out, name)), name
    with open(os.path.join(out, "metrics.jsonl")) as f:
        assert [json.loads(line) for line in f] == rows
    with open(os.path.join(out, "summary.json")) as f:
        assert json.load(f)["final_goal_set"]["headline"] == json.loads(json.dumps(whole["headline"]))
