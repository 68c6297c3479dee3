"""The end of a run: every derived output is written from the row shapes the commands really
produce, and one that fails is named while the others are still written."""

import os
import types

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments import plot_results
from experiments.runner import final_outputs, host_loop, plots, presets, records

PNG = b"\x89PNG\r\n\x1a\n"
METHOD_TRAIN_METRICS = {  # what each --method adds to the rows (its Method: skewfit_jax/baselines/)
    "skewfit": (), "rig": (), "her": (), "count": ("train/sac_exploration_bonus",),
    "icm": ("train/sac_exploration_bonus", "train/icm_forward_loss"), "discern-g": ("train/discern_reward",),
    "discern": ("train/discern_reward",), "autogoal-gan": ("train/gan_discriminator_loss",),
}


@st.composite
def run_rows(draw):
    """metrics.jsonl rows as the host loop writes them: `pre` pre-collection chunks without
    evaluation, then chunks evaluated every `every`-th time (the rest without), one row per
    alpha and seed; a buffer metric missing from some rows; the method's train metrics; the
    pickup metric on Pickup; NaN stored as None (`task.jsonable`)."""
    alphas = draw(st.sampled_from([[0.0], [-0.5], [-1.0, 0.0], [-0.5, -0.25, 0.0]]))
    seeds = draw(st.integers(1, 3))
    pre = draw(st.integers(0, 3))
    chunks = pre + draw(st.integers(1, 5))
    every = draw(st.integers(1, 3))
    method = draw(st.sampled_from(sorted(METHOD_TRAIN_METRICS)))
    headline = draw(st.sampled_from(["final_angle_difference", "final_puck_distance", "final_object_distance",
                                     "final_distance"]))
    pickup = headline == "final_object_distance"
    rows, evaluated_any = [], False
    for chunk in range(1, chunks + 1):
        evaluated = chunk > pre and ((chunk - pre) % every == 0 or chunk == chunks)
        evaluated_any |= evaluated
        for alpha in alphas:
            for seed in range(seeds):
                row = {"chunk": chunk, "env_steps": 500 * chunk, "seed": seed, "alpha": alpha, "evaluated": evaluated,
                       "train/exploration_episodes": 5.0}
                if evaluated:
                    row[headline] = draw(st.floats(0.0, 1.0))
                    row["final_latent_distance"] = draw(st.one_of(st.none(), st.floats(0.0, 5.0)))
                    if draw(st.booleans()):
                        row["buffer_state_entropy"] = draw(st.floats(0.0, 8.0))
                for name in METHOD_TRAIN_METRICS[method]:
                    row[name] = draw(st.floats(0.0, 1.0))
                if pickup:
                    row["train/exploration_final_episode_pickup"] = draw(st.floats(0.0, 1.0))
                rows.append(row)
    assert evaluated_any
    return {"rows": rows, "alphas": alphas, "seeds": seeds, "method": method, "headline": headline}


def _state_plotter():
    import functools

    return functools.partial(plots.plot_state_goal_samples, axis_pairs=presets.STATE_PLOT_AXES["door"],
                             names=presets.STATE_NAMES["door"])


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(run=run_rows(), images=st.booleans())
def test_every_figure_is_written_from_the_rows_a_run_produces(tmp_path_factory, run, images):
    folder = str(tmp_path_factory.mktemp("run"))
    alphas, seeds = run["alphas"], run["seeds"]
    samples = (np.zeros((len(alphas), seeds, 3, 48, 48, 3), np.uint8) if images
               else np.random.default_rng(0).random((len(alphas), seeds, 30, 4)).astype(np.float32))
    np.save(os.path.join(folder, "goal_samples.npy"), samples)
    steps = final_outputs.figure_outputs(folder, "door", run["headline"], run["rows"], alphas, run["method"], 1,
                                         plots.plot_image_goal_samples if images else _state_plotter())
    failures = final_outputs.write_each(steps, say=lambda line: None)
    assert failures == []
    expected = {"learning_curve.png", "eval_metrics.png", "goal_samples.png"}
    if run["headline"] == "final_object_distance":
        expected.add("exploration_pickups.png")
    assert {name for name, _ in steps} == expected
    for name in expected:
        with open(os.path.join(folder, name), "rb") as f:
            assert f.read(8) == PNG, name
    # summary.json's numbers come from the last evaluated chunk and the first one
    task = types.SimpleNamespace(name="door", headline_metric=run["headline"],
                                 learner_config=types.SimpleNamespace(vae_matmul_precision=None,
                                                                      refresh_matmul_precision=None),
                                 sac_config=types.SimpleNamespace(network_precision=None),
                                 model=types.SimpleNamespace(name="m"), protocol=None,
                                 env=types.SimpleNamespace(config=None), notes={})
    args = types.SimpleNamespace(preset="quick")
    trainer = types.SimpleNamespace(spec=types.SimpleNamespace(devices=None))
    summary = records.make_summary(task, args, run["rows"], alphas, seeds, 1.0, 1.0, {}, 0, trainer)
    last = max(row["chunk"] for row in run["rows"] if row["evaluated"])
    for alpha in alphas:
        values = [row[run["headline"]] for row in run["rows"] if row["chunk"] == last and row["alpha"] == alpha]
        assert summary["final_headline"][f"{alpha:g}"]["mean"] == pytest.approx(np.mean(values))


def test_the_final_goal_set_scores_each_alpha_from_its_own_runs():
    """Per-episode scores of run (a, s) on episode n of 10·a + s + n/10 (3 alphas × 2 seeds,
    4 goals, as `learner.play_fresh_episodes` returns them): each alpha's headline is the mean, std and per-seed values of its own
    runs' episode means, and every metric is recorded per alpha and seed."""
    alphas, seeds, count = [-1.0, -0.5, 0.0], 2, 4
    score = (10.0 * np.arange(3)[:, None, None] + np.arange(seeds)[None, :, None]
             + np.arange(count)[None, None, :] / 10.0)  # [A, S, n]
    per_episode = {"final_distance": score, "final_success": (score > 15.0).astype(np.float32)}
    result = final_outputs.final_goal_set_summary(per_episode, count, "final_distance", alphas)
    assert result["episodes_per_run"] == count and result["goal_set_key"] == final_outputs.FINAL_GOAL_SET_KEY
    per_seed = score.mean(axis=-1)  # [[0.15, 1.15], [10.15, 11.15], [20.15, 21.15]]
    assert list(result["headline"]) == ["-1", "-0.5", "0"]
    for a, alpha in enumerate(["-1", "-0.5", "0"]):
        headline = result["headline"][alpha]
        assert headline["per_seed"] == pytest.approx(per_seed[a].tolist(), abs=1e-12)
        assert headline["mean"] == pytest.approx(10.0 * a + 0.65, abs=1e-12)
        assert headline["std"] == pytest.approx(0.5, abs=1e-12)
        assert result["metrics"]["final_distance"][alpha] == pytest.approx(per_seed[a].tolist(), abs=1e-12)
    assert result["metrics"]["final_success"] == {"-1": [0.0, 0.0], "-0.5": [0.0, 0.0], "0": [1.0, 1.0]}


def test_a_failing_output_is_named_and_the_others_are_still_written():
    written, said = [], []

    def broken():
        raise ZeroDivisionError("division by zero")

    steps = [("first", lambda: written.append("first")), ("broken.png", broken), ("last", lambda: written.append("last"))]
    failures = final_outputs.write_each(steps, say=said.append)
    assert written == ["first", "last"]
    assert failures == ["broken.png (ZeroDivisionError: division by zero)"]
    assert said == ["not written: broken.png (ZeroDivisionError: division by zero)"]


def _pixels(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def test_a_figure_draws_its_data_at_its_size_and_other_data_draw_another_figure(tmp_path):
    """The learning curve (5.5 × 4 in at 120 dpi), the evaluation metrics (a 4.5 × 3.4 in panel
    each at 110 dpi) and the image goal samples: the size they are drawn at, more than the
    background's colour (not blank), and different rows or samples give different pixels."""
    def rows(scale):
        return [{"chunk": c, "env_steps": 500 * c, "seed": s, "alpha": a, "evaluated": True,
                 "final_angle_difference": scale * (1.0 + a) / c + 0.01 * s, "final_hand_distance": scale * 0.1 * c}
                for c in range(1, 5) for a in (-0.5, 0.0) for s in range(2)]

    drawn = {}
    for scale in (1.0, 3.0):
        curve, metrics = str(tmp_path / f"curve_{scale}.png"), str(tmp_path / f"metrics_{scale}.png")
        plots.plot_learning_curve(curve, "door", "final_angle_difference", rows(scale), [-0.5, 0.0])
        plots.plot_eval_metrics(metrics, rows(scale), [-0.5, 0.0])
        drawn[scale] = _pixels(curve), _pixels(metrics)
    samples = np.random.default_rng(0).integers(0, 256, (2, 1, 3, 48, 48, 3), dtype=np.uint8)
    for name, images in (("random", samples), ("black", np.zeros_like(samples))):
        path = str(tmp_path / f"samples_{name}.png")
        plots.plot_image_goal_samples(path, images, [-0.5, 0.0])
        drawn[name] = (_pixels(path),)
    assert drawn[1.0][0].shape == (480, 660, 3) and drawn[1.0][1].shape == (374, 990, 3)
    for pixels in [*drawn[1.0], *drawn[3.0], *drawn["random"], *drawn["black"]]:
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10  # lines, labels and text, not one colour
    for one, other in ((drawn[1.0][0], drawn[3.0][0]), (drawn[1.0][1], drawn[3.0][1]),
                       (drawn["random"][0], drawn["black"][0])):
        assert one.shape == other.shape and np.mean(np.any(one != other, axis=-1)) > 0.01


def test_figures_refuse_rows_without_any_evaluation(tmp_path):
    rows = [{"chunk": 1, "env_steps": 500, "seed": 0, "alpha": 0.0, "evaluated": False}]
    with pytest.raises(ValueError, match="no row holds final_angle_difference"):
        plots.plot_learning_curve(str(tmp_path / "a.png"), "door", "final_angle_difference", rows, [0.0])
    with pytest.raises(ValueError, match="no row holds an evaluation metric"):
        plots.plot_eval_metrics(str(tmp_path / "b.png"), rows, [0.0])


def test_each_method_has_one_colour_in_every_figure():
    from experiments.runner import methods

    colours = {method: plots.series_colour(method, 0.0) for method in methods.METHODS}
    assert colours["skewfit"] == colours["rig"]  # --method skewfit's α = 0 run is RIG
    del colours["skewfit"]
    assert len(set(colours.values())) == len(colours)
    skewfit = plots.series_colour("skewfit", -0.5)
    assert skewfit != colours["rig"] and skewfit[2] > skewfit[0]  # blue
    with pytest.raises(ValueError, match="method='nope' has no colour"):
        plots.series_colour("nope", 0.0)
    assert set(plot_results.METHOD_TITLES) == set(methods.METHODS)


@pytest.mark.parametrize("pre, total, chunk, message", [
    (750, 4000, 500, "must be a multiple of the env steps per evaluation chunk"),
    (4000, 4000, 500, "leaves no evaluated chunk"),
])
def test_a_pre_collection_that_cannot_end_in_an_evaluation_is_refused(pre, total, chunk, message):
    with pytest.raises(SystemExit, match=message):
        host_loop.refuse_pre_collection_misfit(pre, total, chunk)
    host_loop.refuse_pre_collection_misfit(1000, 4000, 500)


def test_plot_results_redraws_a_run_folder_of_a_release_run(tmp_path):
    """A run folder as a release-protocol run leaves it (the first rows without evaluation):
    `python -m experiments.plot_results RUN_DIR` draws its figures again; a folder with no
    evaluated row names each figure it could not draw and exits 3."""
    import json

    folder = tmp_path / "run"
    folder.mkdir()
    rows = [{"chunk": c, "env_steps": 500 * c, "seed": 0, "alpha": a, "evaluated": c > 2,
             **({"final_angle_difference": 0.5 / c, "final_hand_distance": 0.1} if c > 2 else {})}
            for c in range(1, 6) for a in (-0.5, 0.0)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    (folder / "args.json").write_text(json.dumps({"task": "door", "alpha": [-0.5, 0.0], "method": "skewfit"}))
    np.save(folder / "goal_samples.npy", np.random.default_rng(0).random((2, 1, 20, 4)).astype(np.float32))
    plot_results.main([str(folder), "--out", str(tmp_path / "figures")])
    assert sorted(os.listdir(tmp_path / "figures")) == ["eval_metrics.png", "goal_samples.png", "learning_curve.png"]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows if not row["evaluated"]))
    with pytest.raises(SystemExit) as stopped:
        plot_results.main([str(folder)])
    assert stopped.value.code == final_outputs.EXIT_OUTPUTS_MISSING


def _figure_texts(monkeypatch) -> dict[str, list[str]]:
    """{png file name: every axis label, title, legend entry and suptitle of the figure saved
    there}, filled as figures are saved from now on."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    texts, save = {}, Figure.savefig

    def recording(fig, path, *args, **kwargs):
        found = [fig._suptitle.get_text()] if fig._suptitle is not None else []
        for ax in fig.axes:
            found += [ax.get_ylabel(), ax.get_xlabel(), ax.get_title()]
            found += [text.get_text() for text in ax.texts]
            if ax.get_legend() is not None:
                found += [text.get_text() for text in ax.get_legend().get_texts()]
        texts[os.path.basename(str(path))] = found
        return save(fig, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", recording)
    return texts


def _method_run_folder(folder, method: str, with_method_goals: bool) -> None:
    """A run folder of one --method run (α = 0, 2 seeds) as the run's end leaves it: rows,
    args.json, goal_samples.npy, reached_goals.npz and, with_method_goals, goal_samples_method.npz."""
    import json

    rng = np.random.default_rng(1)
    folder.mkdir()
    rows = [{"chunk": c, "env_steps": 500 * c, "seed": s, "alpha": 0.0, "evaluated": True,
             "final_angle_difference": 0.5 / c + 0.01 * s} for c in range(1, 4) for s in range(2)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    (folder / "args.json").write_text(json.dumps({"task": "door", "alpha": [0.0], "method": method}))
    np.save(folder / "goal_samples.npy", rng.integers(0, 256, (1, 2, 4, 48, 48, 3), dtype=np.uint8))
    images = rng.integers(0, 256, (1, 2, 3, 48, 48, 3), dtype=np.uint8)
    plots.save_reached_goals(str(folder / "reached_goals.npz"), images, images, np.zeros((1, 2, 3)),
                             "final_angle_difference", [0.0], 1500)
    if with_method_goals:
        baseline = {"goal_gan": types.SimpleNamespace(
            goal_observations=rng.integers(0, 256, (1, 2, 6, 48, 48, 3), dtype=np.uint8))}
        assert final_outputs.save_method_goals(str(folder / final_outputs.METHOD_GOALS_FILE), baseline, 4)


def test_a_methods_figures_name_the_method_not_rig(tmp_path, monkeypatch):
    """A --method her run's reached-goals row, learning curve and goal samples say "RIG + HER",
    never "RIG / MLE"; --method skewfit's α = 0 row stays RIG / MLE, and every method's α = 0
    label is its title in methods.py."""
    from experiments.runner import methods

    assert plots.alpha_label(0.0) == plots.alpha_label(0.0, "skewfit") == "RIG / MLE (α=0)"
    assert plots.alpha_label(-0.5, "skewfit") == "Skew-Fit (α=-0.5)"
    for name in methods.METHODS:
        if name != "skewfit":
            assert plots.alpha_label(0.0, name) == methods.DEFINITIONS[name].title
    assert plots.alpha_label(0.0, "her") == "RIG + HER"
    with pytest.raises(ValueError, match="method='nope'"):
        plots.alpha_label(0.0, "nope")
    texts = _figure_texts(monkeypatch)
    _method_run_folder(tmp_path / "her", "her", with_method_goals=False)
    assert final_outputs.redraw_run_folder(str(tmp_path / "her"), say=lambda line: None) == []
    assert set(texts) == {"learning_curve.png", "eval_metrics.png", "goal_samples.png", "reached_goals.png"}
    assert "RIG + HER\ngoal" in texts["reached_goals.png"]
    assert "RIG + HER" in texts["learning_curve.png"] and "RIG + HER" in texts["goal_samples.png"]
    for name, found in texts.items():
        assert not any("MLE" in text or "her (" in text for text in found), (name, found)
    texts.clear()
    _method_run_folder(tmp_path / "skewfit", "skewfit", with_method_goals=False)
    assert final_outputs.redraw_run_folder(str(tmp_path / "skewfit"), say=lambda line: None) == []
    assert "RIG / MLE (α=0)\ngoal" in texts["reached_goals.png"]


def test_the_goals_a_method_proposes_are_drawn_beside_p_phis_samples(tmp_path, monkeypatch):
    """goal_samples_method.npz (the goal GAN's set, DISCERN's buffer: its first .count rows)
    adds a row of the method's own goals to goal_samples.png: a figure with them differs from
    one without, is titled by the method, survives compact_run and plot_results; an old run
    folder without the file draws as before."""
    empty = {}
    assert final_outputs.method_goal_samples(empty, 4) is None
    assert not final_outputs.save_method_goals(str(tmp_path / "none.npz"), empty, 4)
    assert not os.path.exists(tmp_path / "none.npz")
    buffer = types.SimpleNamespace(observations=np.arange(2 * 3 * 5 * 2).reshape(2, 3, 5, 2),
                                   count=np.array([[0, 2, 5], [1, 3, 4]], np.int32))
    proposed = final_outputs.method_goal_samples({"goal_buffer": buffer}, 4)
    assert proposed["goals"].shape == (2, 3, 4, 2)
    np.testing.assert_array_equal(proposed["valid"].sum(-1), [[0, 2, 4], [1, 3, 4]])
    np.testing.assert_array_equal(proposed["goals"], buffer.observations[:, :, :4])

    texts = _figure_texts(monkeypatch)
    drawn = {}
    for with_goals in (False, True):
        folder = tmp_path / f"gan_{with_goals}"
        _method_run_folder(folder, "autogoal-gan", with_method_goals=with_goals)
        assert os.path.isfile(folder / final_outputs.METHOD_GOALS_FILE) == with_goals
        assert final_outputs.redraw_run_folder(str(folder), say=lambda line: None) == []
        drawn[with_goals] = _pixels(str(folder / "goal_samples.png")), texts["goal_samples.png"]
    assert drawn[True][0].shape[0] > drawn[False][0].shape[0]  # a second row per alpha
    assert any("proposed goals" in text for text in drawn[True][1])
    assert not any("proposed goals" in text for text in drawn[False][1])
    assert "RIG + AutoGoal GAN\np_phi samples" in drawn[True][1]
    with np.load(tmp_path / "gan_True" / final_outputs.METHOD_GOALS_FILE) as data:
        assert data["goals"].shape == (1, 2, 4, 48, 48, 3) and data["valid"].all()
    # the proposed goals' own pixels: other goals, another figure of the same size
    other = {"goals": np.zeros((1, 2, 4, 48, 48, 3), np.uint8), "valid": np.ones((1, 2, 4), bool)}
    samples = np.load(tmp_path / "gan_True" / "goal_samples.npy")
    plots.plot_image_goal_samples(str(tmp_path / "black.png"), samples, [0.0], "autogoal-gan", other)
    black = _pixels(str(tmp_path / "black.png"))
    assert black.shape == drawn[True][0].shape and np.mean(np.any(black != drawn[True][0], axis=-1)) > 0.01
    # an empty DISCERN buffer still draws; states get the method's goals in another colour
    empty_buffer = {"goals": other["goals"], "valid": np.zeros((1, 2, 4), bool)}
    plots.plot_image_goal_samples(str(tmp_path / "empty.png"), samples, [0.0], "discern-g", empty_buffer)
    assert "none yet" in texts["empty.png"]
    states = np.random.default_rng(0).random((1, 1, 30, 4)).astype(np.float32)
    _state_plotter()(str(tmp_path / "states.png"), states, [0.0], method="discern",
                     method_goals={"goals": states[:, :, :5], "valid": np.ones((1, 1, 5), bool)})
    assert "RIG + DISCERN: proposed goals" in texts["states.png"]
    # compact_run keeps the file and plot_results draws the method's row from docs/results
    (tmp_path / "gan_True" / "summary.json").write_text('{"alphas": [0.0]}')
    plot_results.compact_run(str(tmp_path / "gan_True"), str(tmp_path / "results" / "door_gan"),
                             {"method": "autogoal-gan"})
    assert os.path.isfile(tmp_path / "results" / "door_gan" / final_outputs.METHOD_GOALS_FILE)
    plot_results.main([str(tmp_path / "results")])
    assert any("proposed goals" in text for text in texts["door_gan_goal_samples.png"])
    assert "RIG + AutoGoal GAN\ngoal" in texts["door_gan_reached_goals.png"]
