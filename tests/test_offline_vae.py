"""`python -m experiments.offline_vae` (paper Fig. 8): the readout, the statistics, the skewed
training and a whole small run."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import offline_vae, plot_results
from skewfit_jax import vae_conv


def test_the_nearest_atlas_frame_and_its_distance_are_found_for_every_query():
    rng = np.random.default_rng(0)
    atlas = jnp.asarray(rng.uniform(size=(300, 48, 48, 3)), jnp.float32)
    picked = rng.integers(0, 300, size=70)
    queries = atlas[picked] + 0.01 * jnp.asarray(rng.normal(size=(70, 48, 48, 3)), jnp.float32)
    index, distance = offline_vae.nearest_atlas_frames(atlas, queries, chunk=32)
    np.testing.assert_array_equal(index, picked)
    np.testing.assert_allclose(distance, 0.01, rtol=0.05)  # the RMS of the added noise


def test_angle_statistics_count_open_doors_and_bin_entropy():
    closed = offline_vae.angle_statistics(np.zeros(100))
    assert closed["open_fraction"] == 0.0 and closed["angle_entropy"] == 0.0
    assert closed["angle_histogram"][0] == 1.0
    uniform = offline_vae.angle_statistics(np.linspace(0.0, 0.83, 800, endpoint=False))
    assert uniform["angle_entropy"] == pytest.approx(np.log(offline_vae.ANGLE_BINS), abs=1e-6)
    assert uniform["open_fraction"] == pytest.approx(np.mean(np.linspace(0.0, 0.83, 800, endpoint=False) > 0.1))
    none_read = offline_vae.angle_statistics(np.zeros(0))
    assert none_read["open_fraction"] is None and none_read["angle_entropy"] is None


def test_skewed_training_up_weights_the_rare_images():
    """90 copies of a dark frame and 10 frames with a bright square each, at 10 places: after
    one uniform epoch the Skew-Fit weights (alpha = -1) put more mass on each rare frame than
    on each common copy, while MLE keeps uniform weights."""
    images = np.full((100, 48, 48, 3), 20, np.uint8)
    for k in range(10):
        images[90 + k, 4 * k:4 * k + 12, 30 - 2 * k:42 - 2 * k] = 235
    images = jnp.asarray(images)
    vae = vae_conv.make_conv_vae(vae_conv.ConvVAEConfig(latent_dim=4, beta=1.0))
    _, history, weights = offline_vae.train(vae, images, jax.random.PRNGKey(0), -1.0, num_epochs=2,
                                            batches_per_epoch=30, batch_size=32)
    assert weights[90:].mean() > 2.0 * weights[:90].mean()
    assert history[1]["effective_sample_fraction"] < history[0]["effective_sample_fraction"] == pytest.approx(1.0)
    _, _, mle_weights = offline_vae.train(vae, images, jax.random.PRNGKey(0), 0.0, num_epochs=2,
                                          batches_per_epoch=5, batch_size=32)
    np.testing.assert_allclose(mle_weights, 1.0 / 100, rtol=1e-5)


def test_bad_arguments_are_refused(tmp_path, capsys):
    for argv, field in ((["--alpha", "0"], "--alpha=0.0"), (["--epochs", "1"], "--epochs=1"),
                        (["--seeds", "0"], "--seeds=0")):
        with pytest.raises(SystemExit):
            offline_vae.main(["--out", str(tmp_path)] + argv)
        assert field in capsys.readouterr().err


@pytest.mark.slow
def test_a_small_run_writes_its_figure_and_numbers(tmp_path):
    summary = offline_vae.main(["--out", str(tmp_path), "--envs", "10", "--steps", "40", "--epochs", "2",
                                "--batches-per-epoch", "10", "--seeds", "1", "--samples", "8", "--atlas-size", "100"])
    with open(tmp_path / "offline_vae.json") as f:
        written = json.load(f)
    assert written["data"]["frames"] == 400 == summary["data"]["frames"]
    assert written["data"]["readout_median_error_rad"] < 0.05
    assert set(written["methods"]) == {"skew_fit", "mle"}
    assert len(written["runs"]["skew_fit"][0]["history"]) == 2
    with open(tmp_path / "offline_vae.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with np.load(tmp_path / "prior_samples.npz") as samples:
        assert samples["skew_fit"].shape == (8, 48, 48, 3) and samples["mle"].dtype == np.uint8
    results = tmp_path / "results"
    shutil.copytree(tmp_path, results / "door_offline_vae", ignore=shutil.ignore_patterns("results"))
    drawn = plot_results.main([str(results), "--out", str(tmp_path / "figures")])
    assert drawn[0]["task"] == "door_offline_vae"
    with open(drawn[0]["figure"], "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
