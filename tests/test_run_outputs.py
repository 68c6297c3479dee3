"""What a run writes for people: videos, TensorBoard event files, policy exports, and
`experiments.evaluate` repeating a run's evaluation from them."""

import json
import os

import imageio.v2 as imageio
import numpy as np
import pytest

from experiments import evaluate
from experiments.runner import host_loop, tensorboard_log, videos


def _frames(runs=(1, 2), episodes=2, steps=5, size=8):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, runs + (episodes, steps, size, size, 3), dtype=np.uint8)
    goals = rng.integers(0, 256, runs + (episodes, size, size, 3), dtype=np.uint8)
    return frames, goals, rng.random(runs + (episodes,))


def test_composed_frame_is_title_over_goal_and_observation_in_h264_blocks():
    goal = np.full((48, 48, 3), 10, np.uint8)
    observation = np.full((48, 48, 3), 200, np.uint8)
    frame = videos.compose_frame(goal, observation, "alpha=-0.5 seed 0\nsecond line")
    assert frame.shape == (videos.TITLE_HEIGHT + 192, 384, 3) and frame.dtype == np.uint8
    assert frame.shape[0] % 16 == 0 and frame.shape[1] % 16 == 0
    assert np.all(frame[videos.TITLE_HEIGHT:, :192] == 10) and np.all(frame[videos.TITLE_HEIGHT:, 192:] == 200)
    title = frame[:videos.TITLE_HEIGHT]
    assert (title < 128).any() and (title == 255).mean() > 0.5  # black text on white
    with pytest.raises(ValueError, match="must both be"):
        videos.compose_frame(goal, observation[:, :40], "x")


def test_one_video_per_run_with_every_frame_of_every_episode(tmp_path):
    frames, goals, final = _frames()
    paths = videos.write_run_videos(str(tmp_path), frames, goals, final, "final_distance", [-0.5])
    suffix = ".mp4" if videos.mp4_available() else ".gif"
    assert [os.path.basename(p) for p in paths] == [f"alpha=-0.5_seed={s}{suffix}" for s in range(2)]
    read = imageio.mimread(paths[1], memtest=False)
    assert len(read) == 2 * 5  # 2 episodes of 5 frames
    assert read[0].shape[:2] == (videos.TITLE_HEIGHT + 32, 64)
    # the right panel of the first frame is seed 1's first observation, enlarged 4 times (lossy codec)
    panel = np.asarray(read[0])[videos.TITLE_HEIGHT:, 32:, :3].astype(float)
    expected = frames[0, 1, 0, 0].repeat(4, axis=0).repeat(4, axis=1).astype(float)
    assert np.abs(panel - expected).mean() < 40.0
    with pytest.raises(ValueError, match="need \\[A, S, n, T, H, W, 3\\] uint8"):
        videos.write_run_videos(str(tmp_path), frames.astype(np.float32), goals, final, "x", [-0.5])


def test_gif_when_imageio_ffmpeg_is_missing(tmp_path, monkeypatch):
    monkeypatch.setattr(videos, "mp4_available", lambda: False)
    frames, goals, final = _frames(runs=(1, 1), episodes=1, steps=3)
    (path,) = videos.write_run_videos(str(tmp_path), frames, goals, final, "final_distance", [0.0])
    assert path.endswith("alpha=0_seed=0.gif") and len(imageio.mimread(path)) == 3


def test_tensorboard_holds_every_numeric_field_of_every_row_per_run(tmp_path):
    writers = tensorboard_log.RunWriters(str(tmp_path / "tb"), [-0.5, 0.0], 1)
    rows = [{"chunk": c, "env_steps": 100 * c, "seed": 0, "alpha": alpha, "evaluated": True,
             "final_distance": 0.5 / (c + 1) + alpha, "train/sac_q_loss": float(c), "note": "text"}
            for c in range(3) for alpha in (-0.5, 0.0)]
    writers.scalars(rows)
    writers.image(0, 0, "goal_samples", np.zeros((8, 8, 3), np.uint8), 200)
    writers.close()
    assert sorted(os.listdir(tmp_path / "tb")) == ["alpha=-0.5_seed=0", "alpha=0_seed=0"]
    scalars = tensorboard_log.read_scalars(str(tmp_path / "tb" / "alpha=-0.5_seed=0"))
    assert set(scalars) == {"final_distance", "train/sac_q_loss"}
    assert scalars["final_distance"] == [(100 * c, pytest.approx(0.5 / (c + 1) - 0.5)) for c in range(3)]
    with pytest.raises(ValueError, match="need \\[H, W, 3\\] uint8"):
        writers.image(0, 0, "bad", np.zeros((8, 8)), 0)


def test_goal_grid_tiles_samples_row_by_row():
    samples = np.stack([np.full((2, 2, 3), i, np.uint8) for i in range(5)])
    grid = host_loop.goal_grid(samples, columns=4)
    assert grid.shape == (4, 8, 3)
    assert grid[0, 6, 0] == 3 and grid[2, 0, 0] == 4 and grid[2, 2, 0] == 255  # blank cells white


@pytest.mark.parametrize("flags, message", [
    (["--episodes", "0"], "--episodes=0 must be >= 1"),
    (["--goals", "uniform"], "--goals uniform needs --episodes N"),
    (["--goals", "reach"], "--goals reach needs --episodes N"),
    (["--goals", "grid", "--episodes", "3"], "the grid sets the episodes"),
    (["--goals", "grid", "--grid-cells", "10"], "--grid-cells=10 must be divisible by 4"),
])
def test_evaluate_refuses_bad_options_before_any_work(tmp_path, flags, message, capsys):
    (tmp_path / "exports").mkdir()
    (tmp_path / "args.json").write_text(json.dumps({"task": "pointmass"}))
    with pytest.raises(SystemExit):
        evaluate.parse_args([str(tmp_path)] + flags)
    assert message in capsys.readouterr().err


def test_evaluate_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    with pytest.raises(SystemExit):
        evaluate.parse_args([str(tmp_path)])
    assert "args.json does not exist (not a run folder)" in capsys.readouterr().err


def test_evaluate_repeats_the_last_evaluation_and_fresh_episodes_run(tmp_path):
    """A point-mass quick run (2 chunks), then `experiments.evaluate` on its newest export:
    the repeated evaluation (another program than the run's) agrees with metrics.jsonl in
    every metric to evaluate.REPEAT_RTOL; fresh episodes towards
    uniform goals give one value per episode; the export is megabytes, not the carry."""
    from experiments import pointmass

    out = str(tmp_path / "run")
    pointmass.main(["--preset", "quick", "--seeds", "2", "--alpha", "-0.5", "0", "--env-steps", "2000", "--out", out])
    assert sorted(os.listdir(os.path.join(out, "exports")))[-1] == "2"
    assert os.path.isdir(os.path.join(out, "tensorboard", "alpha=-0.5_seed=1"))
    with open(os.path.join(out, "summary.json")) as f:
        compilations = json.load(f)["compilations"]
    compiles = {entry["name"]: entry["compiles"] for entry in compilations["by_function"]}
    # each program once over the run's 2 chunks: no retrace of the chunk between chunks
    assert compiles["train_chunk"] == compiles["init"] == compiles["evaluate"] == 1, compilations
    assert compilations["compile_s"] > 0 and compilations["programs"] >= 4
    result = evaluate.main([out])
    assert result["comparison"]["agrees_with_the_run"], result["comparison"]
    assert result["chunk"] == 2 and set(result["means"]["final_distance"]) == {"-0.5", "0"}
    fresh = evaluate.main([out, "--episodes", "6", "--goals", "uniform", "--checkpoint", "1"])
    assert np.asarray(fresh["per_episode"]["final_distance"]["0"]).shape == (2, 6)
    with pytest.raises(SystemExit, match="no export after chunk 7"):
        evaluate.main([out, "--checkpoint", "7", "--out", str(tmp_path / "x")])
    grid = evaluate.main([out, "--goals", "grid", "--grid-cells", "8"])  # Fig. 9b: 64 cells, 16 in the block
    per_cell = np.asarray(grid["per_episode"]["final_distance"]["-0.5"])
    assert per_cell.shape == (2, 48) and grid["grid_cells"] == 8
    folder = os.path.join(out, "evaluations", "000002_grid_8x8")
    with np.load(os.path.join(folder, "heatmap.npz")) as heatmap:
        cells = heatmap["grid"][0].reshape(2, 64)
    from envs_mjx import pointmass as pointmass_arena

    valid = pointmass_arena.valid_cell_mask(8)
    np.testing.assert_array_equal(cells[:, valid], per_cell)
    assert np.isnan(cells[:, ~valid]).all()
    assert os.path.getsize(os.path.join(folder, "heatmap.png")) > 0


def test_an_export_loads_back_bit_identical_and_acts_identically(tmp_path):
    import jax
    import jax.numpy as jnp

    from experiments import pointmass
    from experiments.runner import cli, policy_export
    from skewfit_jax import learner
    from skewfit_jax.sac import policy_action

    args = cli.parse_args(cli.build_parser("pointmass", "", [-0.5, 0.0]),
                          ["--preset", "quick", "--seeds", "2", "--out", str(tmp_path / "run")])
    task = pointmass.build_task(args)
    trainer = host_loop.make_trainer(task, args.alpha)
    carry = trainer.init(jax.random.PRNGKey(3), 2)
    snapshots = learner.over_runs(lambda run, _: learner.policy_snapshot(trainer.spec, run))(carry.runs, carry.clock)
    policy_export.save_export(str(tmp_path), 4, snapshots, {"env_steps": 0, "evaluation_index": 0}, keep=3)
    loaded, metadata, chunk = policy_export.load_export(str(tmp_path), trainer, 2)
    assert chunk == 4 and metadata["chunk"] == 4
    for saved_leaf, loaded_leaf in zip(jax.tree.leaves(snapshots), jax.tree.leaves(loaded), strict=True):
        assert saved_leaf.dtype == loaded_leaf.dtype
        np.testing.assert_array_equal(np.asarray(saved_leaf), np.asarray(loaded_leaf))
    assert policy_export.export_bytes(snapshots) < 2**20  # no optimiser state, no replay
    z = jax.random.normal(jax.random.PRNGKey(0), (16, task.model.latent_dim))
    act = jax.jit(lambda params: policy_action(params, z, z[::-1], None, True, trainer.sac_config))
    for a in range(2):
        for s in range(2):
            pick = lambda tree, a=a, s=s: jax.tree.map(lambda leaf: leaf[a, s], tree)  # noqa: E731
            np.testing.assert_array_equal(np.asarray(act(pick(snapshots.policy_params))),
                                          np.asarray(act(pick(loaded.policy_params))))
    with pytest.raises(SystemExit, match="no export after chunk 5 .* available: 4"):
        policy_export.load_export(str(tmp_path), trainer, 2, chunk=5)
    assert jnp.all(carry.runs.alpha[:, 0] == jnp.asarray([-0.5, 0.0]))


@pytest.mark.slow
def test_an_image_task_writes_videos_and_tensorboard_and_evaluates_with_video(tmp_path):
    """Pusher's quick preset cut to 2 chunks: a video per run for every evaluation and the
    final one, TensorBoard scalars and images per run; evaluate --video writes videos too."""
    from experiments import pusher

    out = str(tmp_path / "run")
    pusher.main(["--preset", "quick", "--seeds", "1", "--alpha", "-1", "0", "--env-steps", "1000", "--out", out])
    suffix = ".mp4" if videos.mp4_available() else ".gif"
    for folder in ("000001", "000002", "final"):
        assert sorted(os.listdir(os.path.join(out, "videos", folder))) == [
            f"alpha=-1_seed=0{suffix}", f"alpha=0_seed=0{suffix}"], folder
    clip = imageio.mimread(os.path.join(out, "videos", "final", f"alpha=-1_seed=0{suffix}"), memtest=False)
    assert len(clip) == 2 * 51  # 2 episodes of 50 steps + the first frame
    with np.load(os.path.join(out, "reached_goals.npz")) as reached:  # Figs. 11-13: every final episode
        assert reached["goals"].shape == reached["final_frames"].shape and reached["goals"].shape[:2] == (2, 1)
        assert reached["alphas"].tolist() == [-1.0, 0.0] and int(reached["env_steps"]) == 1000
        with open(os.path.join(out, "summary.json")) as f:
            final = json.load(f)["final_headline"]
        for a, alpha in enumerate(("-1", "0")):
            np.testing.assert_allclose(reached["final_metric"][a, 0].mean(), final[alpha]["mean"], rtol=1e-5)
    assert os.path.getsize(os.path.join(out, "reached_goals.png")) > 0
    scalars = tensorboard_log.read_scalars(os.path.join(out, "tensorboard", "alpha=-1_seed=0"))
    assert [step for step, _ in scalars["final_puck_distance"]] == [0, 500, 1000]
    result = evaluate.main([out, "--video"])
    assert result["comparison"]["agrees_with_the_run"], result["comparison"]
    assert len([n for n in os.listdir(os.path.join(out, "evaluations", "000002_eval_run")) if n.endswith(suffix)]) == 2


def test_the_custom_environment_example_is_an_image_task_whose_state_follows_its_frames():
    """experiments/reacher.py: registered like the built-in tasks; the fingertip of sim_state
    is the forward kinematics of the joints, and moving the arm changes the frame."""
    import jax
    import jax.numpy as jnp

    from experiments import reacher
    from experiments.runner import presets

    assert presets.IMAGE_TASKS["reacher"] is reacher.SETTINGS
    env = presets._make_env("reacher", 20)
    assert env.config.episode_length == 20 and env.image_shape == (48, 48, 3)
    start = jax.jit(env.reset)(jax.random.PRNGKey(0))
    moved = jax.jit(lambda s: jax.lax.fori_loop(0, 5, lambda _, x: env.step(x, jnp.array([1.0, -1.0])), s))(start)
    np.testing.assert_allclose(np.asarray(start.sim_state[:2]), [0.2, 0.0], atol=1e-5)  # arm stretched along x
    np.testing.assert_allclose(np.asarray(moved.sim_state[:2]), np.asarray(reacher.fingertip(moved.sim_state[2:])),
                               atol=1e-5)
    assert moved.sim_state[2] > 0.5 and moved.sim_state[3] < -0.5  # both joints followed their targets
    assert np.abs(np.asarray(moved.image, int) - np.asarray(start.image, int)).sum() > 1000
    assert float(moved.metrics["tip_distance"]) == pytest.approx(
        float(np.linalg.norm(np.asarray(moved.sim_state[:2] - moved.goal.sim_state[:2]))), rel=1e-5)
    with pytest.raises(ValueError, match="is a built-in task"):
        presets.register_image_task(presets.IMAGE_TASKS["door"], lambda episode_length: None)


@pytest.mark.slow
def test_experiments_evaluate_repeats_a_door_runs_evaluation_bit_for_bit(tmp_path):
    """Door's quick preset, 2 chunks: `experiments.evaluate` repeats chunk 1's evaluation from
    its export with the one `evaluate` program the run used, so on the same backend every
    metric equals metrics.jsonl's exactly."""
    from experiments import door

    out = str(tmp_path / "run")
    door.main(["--preset", "quick", "--seeds", "1", "--alpha", "-0.5", "0", "--env-steps", "1000",
               "--checkpoint-every", "100", "--video-every", "0", "--out", out])
    result = evaluate.main([out, "--checkpoint", "1"])
    assert result["chunk"] == 1 and result["comparison"]["identical_to_the_run"], result["comparison"]
