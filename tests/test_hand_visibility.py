"""`python -m experiments.diagnostics.hand_visibility`: the hand's pixels and latents, plain scene against the arm."""

import json

import numpy as np
import pytest

from experiments.diagnostics import hand_visibility


def test_moves_shift_one_coordinate_each_within_its_range():
    qpos = np.array([[0.0, 0.5, 0.24, 0.82], [-0.1, 0.64, 0.1, 0.0]], np.float32)
    moves = hand_visibility.moved_states(qpos)
    assert set(moves) == {"hand_x", "hand_y", "hand_z", "door_angle"}
    for axis, name in enumerate(("hand_x", "hand_y", "hand_z", "door_angle")):
        others = [i for i in range(4) if i != axis]
        np.testing.assert_array_equal(moves[name][:, others], qpos[:, others])
    np.testing.assert_allclose(moves["hand_x"][:, 0], [0.02, -0.08], atol=1e-7)
    np.testing.assert_allclose(moves["hand_z"][:, 2], [0.25, 0.12], atol=1e-7)  # clipped at the box's top
    np.testing.assert_allclose(moves["door_angle"][:, 3], [0.83, 0.05], atol=1e-7)


def test_bad_arguments_are_refused(tmp_path, capsys):
    for argv, field in ((["--goals", "10"], "--goals=10"), (["--probes", "500", "--goals", "200"], "--probes=500")):
        with pytest.raises(SystemExit):
            hand_visibility.main(["--out", str(tmp_path)] + argv)
        assert field in capsys.readouterr().err


@pytest.mark.slow
def test_the_arm_enlarges_the_hand_in_the_frames(tmp_path):
    summary = hand_visibility.main(["--out", str(tmp_path), "--goals", "128", "--batches", "4", "--probes", "8"])
    with open(tmp_path / "hand_visibility.json") as f:
        assert json.load(f)["scenes"].keys() == {"plain", "arm"}
    plain, arm = summary["scenes"]["plain"], summary["scenes"]["arm"]
    assert arm["hand_pixels"] > 2 * plain["hand_pixels"] > 0
    for move in ("hand_x", "hand_y", "hand_z"):
        assert arm["changed_pixels"][move] > plain["changed_pixels"][move] > 0
    assert arm["changed_pixels"]["door_angle"] > 0 and plain["latent_distance"]["two_random_goals"] > 0
