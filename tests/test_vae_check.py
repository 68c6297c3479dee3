"""The conv VAE must carry information on task frames under the default loss convention,
and the release's code read literally (per-pixel mean, beta 20) must be seen to collapse
(`experiments.diagnostics.vae_check`; skewfit_jax/vae_conv.py docstring)."""

import jax
import numpy as np
import pytest

from envs_mjx.pusher import PusherEnv
from experiments.diagnostics import vae_check
from skewfit_jax.eval_goals import make_eval_goal_set


@pytest.fixture(scope="module")
def pusher_buffer():
    goals = make_eval_goal_set(PusherEnv(), jax.random.PRNGKey(5), 120)
    return vae_check.imbalanced_buffer(np.asarray(goals.image))


def test_imbalanced_buffer_repeats_the_first_tenth_ten_times():
    distinct = np.arange(40, dtype=np.uint8)[:, None, None, None] * np.ones((1, 48, 48, 3), np.uint8)
    buffer, is_common = vae_check.imbalanced_buffer(distinct)
    assert buffer.shape[0] == 4 * 10 + 36 and is_common.sum() == 40
    np.testing.assert_array_equal(np.unique(buffer[is_common][:, 0, 0, 0]), np.arange(4))
    np.testing.assert_array_equal(buffer[~is_common][:, 0, 0, 0], np.arange(4, 40))


@pytest.mark.slow
def test_default_convention_keeps_information_and_literal_release_collapses(pusher_buffer):
    buffer, is_common = pusher_buffer
    kept, _ = vae_check.train_and_measure(buffer, is_common, "release_as_run", 20.0, 4, -1.0, 150, 32)
    collapsed, _ = vae_check.train_and_measure(buffer, is_common, "per_pixel_mean", 20.0, 4, -1.0, 150, 32)
    # Shrinking the posterior below the prior only pays if the decoder uses z, so a KL of
    # nats (vs ~0 when collapsed) means the latents carry information about the frame.
    assert kept["kl"] > 2.0, kept
    assert kept["log_density_std"] > 2 * collapsed["log_density_std"], (kept, collapsed)
    assert collapsed["kl"] < 0.1 and collapsed["active_latent_dims"] == 0, collapsed
