"""The paper's text against the release (`experiments.runner.protocol`): each setting reaches the
configuration, and each changes in the learner what it should.

The learner checks use the point-mass learner with a marker model: the identity encoder
and MLP VAE of `make_state_observation_model`, except that prior goals are the constant
(7, 7) (far outside the corridor [-1, 1]²) and a goal latent decodes to latent + 0.5, so
every stored goal says where it came from.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.pointmass_env import PointMassEnv
from experiments import door, pickup, pusher
from experiments.runner import cli, presets, protocol
from skewfit_jax import learner, observation_models, replay
from skewfit_jax import learner_config as lc
from skewfit_jax.goal_distribution import relabel_goal_sampler
from skewfit_jax.sac import SACConfig

PRIOR_MARKER = 7.0
DECODE_OFFSET = 0.5


def parse(*flags: str) -> argparse.Namespace:
    return cli.parse_args(presets.parser("door", ""), ["--out", "unused", *flags])


# ----------------------------------------------------------------------------- configuration


def test_the_switch_sets_every_setting_and_a_flag_overrides_one():
    assert protocol.resolve(parse()) == protocol.PAPER
    assert protocol.resolve(parse("--protocol", "release")) == protocol.RELEASE
    mixed = protocol.resolve(parse("--protocol", "release", "--density-estimator", "logmeanexp"))
    assert mixed == dataclasses.replace(protocol.RELEASE, density_estimator="logmeanexp")
    record = protocol.as_record(mixed, parse("--protocol", "release", "--density-estimator", "logmeanexp"))
    assert record["name"] == "release" and record["overridden"] == ["density_estimator"]
    with pytest.raises(SystemExit):
        parse("--relabel-goals", "buffer")
    with pytest.raises(SystemExit):
        parse("--pre-collection-steps", "-5")


def test_density_dtype_reaches_the_model_density_pass():
    """`--density-dtype bfloat16` makes the task model's density passes multiply in bfloat16
    (`log_density`, and `posterior_log_density`, the learner's); the default and every other
    pass of the model stay float32."""
    def dot_dtypes(fn, *args):
        found = set()

        def walk(inner):
            for eqn in inner.eqns:
                if eqn.primitive.name == "dot_general":
                    found.add(str(eqn.invars[0].aval.dtype))
                for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                    walk(sub)

        walk(jax.make_jaxpr(fn)(*args).jaxpr)
        return found

    _, _, density, _ = presets.image_task_configs(door.SETTINGS, "quick", None, protocol.PAPER)
    images = jnp.zeros((3, 48, 48, 3), jnp.uint8)
    for flags, expected in [((), "float32"), (("--density-dtype", "bfloat16"), "bfloat16")]:
        args = parse(*flags)
        model, _, recorded = presets.image_model(door.SETTINGS, args, protocol.resolve(args), density)
        assert recorded == {**density, "density_dtype": expected}  # what summary.json's notes record
        state = model.init(jax.random.PRNGKey(0))
        assert dot_dtypes(lambda s, x, model=model: model.log_density(s, x, jax.random.PRNGKey(1)), state, images) == {expected}
        means, log_vars = model.encode_posterior(state, images)  # the learner's pass: the refresh's posterior
        assert dot_dtypes(lambda s, x, m, v, model=model: model.posterior_log_density(
            s, x, m, v, jnp.arange(3), jax.random.PRNGKey(1)), state, images, means, log_vars) == {expected}
        assert dot_dtypes(model.encode, state, images) == {"float32"}
    with pytest.raises(SystemExit):
        parse("--density-dtype", "float16")
    task = presets.build_image_task("door", parse("--preset", "quick", "--density-dtype", "bfloat16"))
    assert task.notes["density"]["density_dtype"] == "bfloat16" and task.notes["vae_config"]["latent_dim"] == 16


def test_release_settings_reach_the_door_configuration():
    config, sac_config, density, total = presets.image_task_configs(door.SETTINGS, "paper", 5, protocol.RELEASE)
    assert total == 95_000 and config.pre_collection_env_steps == 10_000
    assert config.vae_schedule == lc.release_schedule("door")
    assert config.skew_start_env_steps == 16_000  # the refresh that ends release epoch 11
    assert (config.eval_on_exploration_envs, config.num_eval_envs, config.eval_goal_order) == (True, 5, "sample")
    assert (config.relabel_goal_source, config.rollout_goal_images) == ("exploration", "decoded")
    assert sac_config.soft_target_entropy is False and density["density_estimator"] == "mean_log_weight"
    paper_config, paper_sac, paper_density, paper_total = presets.image_task_configs(door.SETTINGS, "paper", 5,
                                                                                    protocol.PAPER)
    assert paper_total == 85_000 and paper_config.pre_collection_env_steps == 0
    assert paper_config.vae_schedule == lc.paper_schedule(1) and paper_config.skew_start_env_steps == 5_000
    assert (paper_config.eval_on_exploration_envs, paper_config.num_eval_envs,
            paper_config.eval_goal_order) == (False, 10, "cycle")
    # the relabel source of the paper's results (the release), not of its text: --relabel-goals prior
    assert (paper_config.relabel_goal_source, paper_config.rollout_goal_images) == ("exploration", "source")
    text = dataclasses.replace(protocol.PAPER, relabel_goals="prior")
    assert protocol.resolve(parse("--relabel-goals", "prior")) == text
    assert presets.image_task_configs(door.SETTINGS, "paper", 5, text)[0].relabel_goal_source == "prior"
    assert paper_sac.soft_target_entropy is True and paper_density["density_estimator"] == "logmeanexp"


@pytest.mark.parametrize("module, total, order, episodes", [(pusher, 510_000, "fresh", 10),
                                                            (pickup, 385_000, "sample", 10)])
def test_release_lengths_and_evaluation_of_pusher_and_pickup(module, total, order, episodes):
    config, _, _, steps = presets.image_task_configs(module.SETTINGS, "paper", None, protocol.RELEASE)
    assert steps == total
    assert (config.eval_goal_order, config.num_eval_envs, config.eval_on_exploration_envs) == (order, episodes, False)
    assert config.vae_schedule == lc.release_schedule(module.SETTINGS.name)


def test_quick_presets_shrink_the_release_timeline():
    config, _, _, total = presets.image_task_configs(door.SETTINGS, "quick", None, protocol.RELEASE)
    assert (config.pre_collection_env_steps, total, config.skew_start_env_steps) == (500, 3_500, 2_500)


def test_release_vae_schedule_counts_epochs_from_zero():
    schedule = lc.release_schedule("door")  # rlkit: e < 10: 1000; e < 300: 200; then e % 3 == 0
    assert [schedule.batches_at_epoch_end(e + 1) for e in (0, 9, 10, 299, 300, 301, 302, 303)] == \
        [1000, 1000, 200, 200, 200, 0, 0, 200]
    schedule = lc.release_schedule("pusher")  # e < 100: 200; then e % 2 == 0
    assert [schedule.batches_at_epoch_end(e + 1) for e in (99, 100, 101, 102)] == [200, 200, 0, 200]
    # Epochs start after the pre-collection: nothing is due before it.
    due = [int(learner.vae_batches_due(schedule, 1, s, s + 500, 10_000)) for s in (0, 9_500, 10_000, 14_500)]
    assert due == [0, 0, 1000, 1000]


# ----------------------------------------------------------------------------- the learner


def marker_model() -> observation_models.ObservationModel:
    model = observation_models.make_state_observation_model()
    return model._replace(
        sample_prior_goals=lambda state, rng, n: jnp.full((n, 2), PRIOR_MARKER, jnp.float32),
        decode_goals=lambda state, latents: latents + DECODE_OFFSET)


def small_config(**changes) -> lc.LearnerConfig:
    settings = dict(
        num_envs=2, episode_length=25, episodes_per_iteration=2, iterations_per_evaluation=1, replay_capacity=2600,
        sac_batch_size=32, sac_updates_per_env_step=1, sac_updates_per_block=50, min_env_steps_before_training=100,
        goal_source="skewed_buffer", vae_batch_size=32,
        vae_schedule=lc.VAESchedule(epoch_env_steps=100, mle_epochs=1, mle_batches=5, skew_batches=5,
                                    skew_start_epoch=2),
        num_eval_envs=4)
    settings.update(changes)
    return lc.LearnerConfig(**settings)


def make_trainer(config, eval_goal_sampler=None):
    env = PointMassEnv()
    return learner.make_train(config, env, marker_model(), SACConfig(policy_hidden_sizes=(16,), q_hidden_sizes=(16,)),
                              env.eval_goal_set(jax.random.PRNGKey(7), 8), [-0.5, 0.0],
                              eval_goal_sampler=eval_goal_sampler)


def test_the_goal_gans_label_rounds_count_their_iterations_from_the_end_of_the_pre_collection():
    """A pre-collection of 3 iterations, a label round every 2nd iteration after it: of the
    iterations 0 … 9 the flag is on at the ends of 4, 6 and 8 (the 2nd, 4th and 6th after the
    pre-collection), and SAC runs from iteration 3 on."""
    from skewfit_jax.baselines.goal_gan import GoalGANConfig
    from skewfit_jax.learner.carry import Clock
    from skewfit_jax.learner.schedule import phase_flags

    config = small_config(pre_collection_env_steps=300, goal_source="goal_gan",
                          goal_gan=GoalGANConfig(gan_goals=1, replayed_goals=1, iterations_per_goal_set=2))
    spec = argparse.Namespace(config=config)  # phase_flags reads the static settings only
    flags = [phase_flags(spec, Clock(iteration=jnp.asarray(i), env_steps=jnp.asarray(100 * i),
                                     vae_phases=jnp.asarray(0))) for i in range(10)]
    assert [i for i, f in enumerate(flags) if bool(f["gan"])] == [4, 6, 8]
    assert [i for i, f in enumerate(flags) if bool(f["sac"])] == list(range(3, 10))


def test_make_train_refuses_a_model_with_only_one_of_the_posterior_functions():
    """The refresh stores what the density pass reads: encode_posterior without
    posterior_log_density (or the other way round) is refused before anything is built."""
    env = PointMassEnv()
    model = marker_model()
    encode_posterior = lambda state, observations: (observations, jnp.zeros_like(observations))  # noqa: E731
    posterior_log_density = lambda *args: jnp.zeros(())  # noqa: E731
    for one_of_them in (model._replace(encode_posterior=encode_posterior),
                        model._replace(posterior_log_density=posterior_log_density)):
        with pytest.raises(ValueError, match="encode_posterior and posterior_log_density come together"):
            learner.make_train(small_config(), env, one_of_them,
                               SACConfig(policy_hidden_sizes=(16,), q_hidden_sizes=(16,)),
                               env.eval_goal_set(jax.random.PRNGKey(7), 8), [-0.5, 0.0])


@pytest.fixture(scope="module")
def release_like():
    """Pre-collection of 200 steps (2 iterations), decoded goal images, evaluation on the
    exploration envs with sampled goals; 4 chunks of one iteration."""
    trainer = make_trainer(small_config(pre_collection_env_steps=200, rollout_goal_images="decoded",
                                        relabel_goal_source="exploration", eval_on_exploration_envs=True,
                                        eval_goal_order="sample"))
    carry = trainer.init(jax.random.PRNGKey(0), 2)
    chunks = []
    for _ in range(4):
        before = np.asarray(carry.runs.env_state.episode_id)
        carry, outputs = trainer.run_chunk(carry)
        chunks.append((jax.device_get(outputs), np.asarray(before)))
    return trainer, carry, chunks


def test_pre_collection_trains_nothing_evaluates_nothing_and_explores_with_prior_goals(release_like):
    trainer, carry, chunks = release_like
    evaluated = [bool(outputs.evaluated) for outputs, _ in chunks]
    sac = [bool(outputs.phase_flags["sac"][0]) for outputs, _ in chunks]
    vae = [bool(outputs.phase_flags["vae"][0]) for outputs, _ in chunks]
    skewed = [bool(outputs.phase_flags["skew"][0]) for outputs, _ in chunks]
    # min_env_steps_before_training = 100 alone would train in the first iteration.
    assert (evaluated, sac, vae, skewed) == ([False, True, True, True], [False, False, True, True],
                                             [False, False, True, True], [False, False, False, True])
    assert chunks[0][0].evaluation is None
    assert learner.summarise_chunk(chunks[0][0])[1] is None  # the host writes no evaluation row
    # The episodes of the pre-collection (4 per env) pursued prior goals, the later ones buffer goals.
    run = jax.tree.map(lambda leaf: leaf[0, 0], carry.runs)
    for env in range(2):
        episode_ids = np.unique(np.asarray(run.replay.episode_ids[:, env]))
        for episode in episode_ids[episode_ids >= 0]:
            stored = np.asarray(run.replay.goal_observations[episode % run.replay.episode_slots_per_env, env])
            # Decoded goal images: a prior goal's is 7 + 0.5; a buffer goal's is its latent + 0.5.
            if episode < 4:
                np.testing.assert_allclose(stored, PRIOR_MARKER + DECODE_OFFSET)
            else:
                assert np.all(np.abs(stored - DECODE_OFFSET) <= 1.0 + 1e-6), (episode, stored)


def test_decoded_goal_images_are_re_encoded_at_each_refresh(release_like):
    _, carry, _ = release_like
    run = jax.tree.map(lambda leaf: leaf[0, 0], carry.runs)
    # The identity encoder: after the refresh every goal latent is its stored (decoded) image.
    np.testing.assert_allclose(np.asarray(run.replay.goal_latents), np.asarray(run.replay.goal_observations))


def test_evaluation_on_the_exploration_envs_runs_rounds_of_episodes_there(release_like):
    _, carry, chunks = release_like
    assert carry.runs.eval_env_state is None
    episode_ids = [before for _, before in chunks] + [np.asarray(carry.runs.env_state.episode_id)]
    # Per env and chunk: 2 rollout episodes, plus 4 / 2 = 2 evaluation rounds once evaluated.
    for chunk, (outputs, _) in enumerate(chunks):
        expected = 2 + (2 if bool(outputs.evaluated) else 0)
        np.testing.assert_array_equal(episode_ids[chunk + 1] - episode_ids[chunk], expected)


def test_relabel_source_prior_or_exploration(release_like):
    trainer, carry, _ = release_like
    run = jax.tree.map(lambda leaf: leaf[0, 0], carry.runs)
    spec = trainer.spec
    exploration = relabel_goal_sampler(spec, run, carry.clock)(jax.random.PRNGKey(1), 64)
    latents = np.asarray(replay.flat_latents(run.replay))
    assert all(np.any(np.all(latents == goal, axis=1)) for goal in np.asarray(exploration))  # buffer latents
    prior_spec = spec._replace(config=dataclasses.replace(spec.config, relabel_goal_source="prior"))
    prior = relabel_goal_sampler(prior_spec, run, carry.clock)(jax.random.PRNGKey(1), 64)
    np.testing.assert_array_equal(np.asarray(prior), PRIOR_MARKER)


@pytest.mark.slow
def test_source_goal_images_are_the_buffer_frames():
    trainer = make_trainer(small_config())
    carry = trainer.init(jax.random.PRNGKey(0), 1)
    for _ in range(2):
        carry, _ = trainer.run_chunk(carry)
    run = jax.tree.map(lambda leaf: leaf[0, 0], carry.runs)
    frames = np.asarray(replay.flat_frames(run.replay))
    goals = np.asarray(run.replay.goal_observations)[:4].reshape(-1, 2)  # episodes 0-3 of both envs
    first_episodes = goals[:2]  # episode 0: nothing written yet, a prior goal: 7 + 0.5
    np.testing.assert_allclose(first_episodes, PRIOR_MARKER + DECODE_OFFSET)
    for goal in goals[2:]:  # later episodes: the frame of the buffer slot drawn as the goal
        assert np.any(np.all(frames == goal, axis=1)), goal


@pytest.fixture(scope="module")
def evaluation_setup():
    env = PointMassEnv()
    trainer = make_trainer(small_config(), eval_goal_sampler=env.sample_goal)
    return trainer, trainer.init(jax.random.PRNGKey(0), 2)


@pytest.mark.parametrize("order", ["cycle", "sample", "fresh"])
def test_evaluation_goal_orders(order, evaluation_setup):
    trainer, carry = evaluation_setup
    spec = trainer.spec._replace(config=dataclasses.replace(trainer.spec.config, eval_goal_order=order))
    goal_set = np.asarray(spec.eval_goals.sim_state)

    def goals_of(a, s, evaluations):
        rng = carry.runs.rng[a, s]
        return np.asarray(learner.evaluation_goals(spec, rng, jnp.asarray(evaluations, jnp.int32)).sim_state)

    first, second = goals_of(0, 0, 0), goals_of(0, 0, 1)
    assert first.shape == (4, 2)
    np.testing.assert_array_equal(goals_of(1, 0, 0), first)  # every alpha of a seed: the same goals
    if order == "cycle":
        np.testing.assert_array_equal(first, goal_set[:4])
        np.testing.assert_array_equal(second, goal_set[4:8])
        np.testing.assert_array_equal(goals_of(0, 1, 0), first)  # and every seed
    else:
        assert not np.array_equal(first, second) and not np.array_equal(goals_of(0, 1, 0), first)
        in_set = [bool(np.any(np.all(goal_set == goal, axis=1))) for goal in first]
        assert all(in_set) if order == "sample" else not any(in_set)


def test_fresh_goals_need_a_sampler():
    with pytest.raises(ValueError, match="eval_goal_order='fresh' needs"):
        make_trainer(small_config(eval_goal_order="fresh"))


def test_config_rejects_bad_protocol_settings():
    with pytest.raises(ValueError, match=r"pre_collection_env_steps=150 must be a multiple of env_steps_per_iteration"):
        small_config(pre_collection_env_steps=150)
    with pytest.raises(ValueError, match=r"num_eval_envs=3 must be a multiple of num_envs=2"):
        small_config(eval_on_exploration_envs=True, num_eval_envs=3)
    with pytest.raises(ValueError, match=r"relabel_goal_source='buffer'"):
        small_config(relabel_goal_source="buffer")
