"""Methods as plug-ins (`skewfit_jax.method`, `skewfit_jax.baselines.registry`): what a
configuration selects, how parts combine, a method registered from outside, and an iteration
that names no method."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import jax.numpy as jnp
import pytest

from skewfit_jax import learner_config as lc
from skewfit_jax.baselines import count_bonus, discern_reward, diverse_goals, goal_gan, icm, registry
from skewfit_jax.method import SKEW_FIT, Method, combine

ROOT = Path(__file__).resolve().parent.parent


def test_the_default_settings_select_skew_fit_and_a_comparison_method_its_own_functions():
    assert lc.LearnerConfig().method is SKEW_FIT and lc.LearnerConfig(goal_source="prior").method is SKEW_FIT
    assert lc.LearnerConfig(exploration_bonus="icm").method is icm.METHOD
    method = lc.LearnerConfig(goal_source="diverse_buffer", reward="discern", exploration_bonus="count").method
    assert method.exploration_goals is diverse_goals.held_goals and method.relabel_goals is diverse_goals.relabel_goals
    assert method.bonus is count_bonus.bonus and method.base_reward is discern_reward.base_reward
    assert method.after_rollout is diverse_goals.after_rollout and not method.tracks_episode_distances
    gan = lc.LearnerConfig(goal_source="goal_gan", goal_gan=goal_gan.GoalGANConfig(gan_goals=2, replayed_goals=1))
    assert gan.method.tracks_episode_distances and [r.flag for r in gan.method.rounds] == ["gan"]


def test_combined_parts_chain_their_steps_in_order_and_refuse_two_of_one_kind():
    calls = []

    def step(tag):
        def train_on_block(spec, run, state, batches, rng):
            calls.append(tag)
            return {**state, tag: True}, {tag: 1.0}
        return train_on_block

    first, second = Method(name="a", train_on_block=step("a")), Method(name="b", train_on_block=step("b"))
    combined = combine(SKEW_FIT, first, SKEW_FIT, second)
    state, metrics = combined.train_on_block(None, None, {}, None, None)
    assert calls == ["a", "b"] and state == {"a": True, "b": True} and metrics == {"a": 1.0, "b": 1.0}
    assert combine(SKEW_FIT, first) is first and combine() is SKEW_FIT
    with pytest.raises(ValueError, match="each set exploration_goals"):
        combine(diverse_goals.METHOD, goal_gan.METHOD)


def test_a_method_registered_from_outside_runs_through_the_iterations_reward(monkeypatch):
    """One Method and its registry entry are all a new exploration bonus needs."""
    from skewfit_jax.learner import iteration

    def constant_bonus(spec, run):
        return lambda state, batches: jnp.full_like(batches.reward, 0.25)

    monkeypatch.setitem(registry.EXPLORATION_BONUSES, "constant", Method(name="constant", bonus=constant_bonus))
    config = lc.LearnerConfig(exploration_bonus="constant", reward_scale=2.0)
    spec = argparse.Namespace(config=config, method=config.method)
    batches = argparse.Namespace(reward=-jnp.arange(4.0))
    reward, metrics = iteration.reward_function(spec, None)({}, batches)
    assert jnp.allclose(reward, 2.0 * batches.reward + 0.25)
    assert float(metrics["exploration_bonus"]) == 0.25 and float(metrics["relabelled_reward"]) == -1.5
    with pytest.raises(ValueError, match="exploration_bonus='vime' must be one of"):
        lc.LearnerConfig(exploration_bonus="vime")


def test_the_iteration_names_no_method():
    text = (ROOT / "skewfit_jax" / "learner" / "iteration.py").read_text()
    names = [name for table in (registry.GOAL_SOURCES, registry.EXPLORATION_BONUSES, registry.REWARDS)
             for name, method in table.items() if method is not SKEW_FIT]
    found = [name for name in names + ["baselines", "goal_buffer", "icm", "discern"]
             if re.search(rf"\b{name}\b", text)]
    assert found == []
