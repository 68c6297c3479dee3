"""Which `Method` (`skewfit_jax.method`) a `LearnerConfig` builds: the registry of the methods.

A configuration selects one part of each kind by name, and `method_of` combines them in the
order goal source, exploration bonus, reward:

    GOAL_SOURCES         LearnerConfig.goal_source         where exploration (and "exploration"
                                                           relabelled) goals come from
    EXPLORATION_BONUSES  LearnerConfig.exploration_bonus   a bonus added to every relabelled reward
    REWARDS              LearnerConfig.reward              the reward before the bonus

`SKEW_FIT` (nothing added) is the learner's own: the skewed buffer or the VAE prior
("skewed_buffer", "prior": `skewfit_jax.goal_distribution`), no bonus, the latent distance.
The keys of these tables are the values LearnerConfig accepts.
"""

from __future__ import annotations

import functools

from skewfit_jax.baselines import count_bonus, discern_reward, diverse_goals, goal_gan, icm
from skewfit_jax.method import SKEW_FIT, Method, combine

GOAL_SOURCES: dict[str, Method] = {
    "skewed_buffer": SKEW_FIT,
    "prior": SKEW_FIT,
    "diverse_buffer": diverse_goals.METHOD,  # DISCERN's diverse goal buffer
    "goal_gan": goal_gan.METHOD,  # AutoGoal GAN's goal set
}
EXPLORATION_BONUSES: dict[str, Method] = {
    "none": SKEW_FIT,
    "count": count_bonus.METHOD,  # #Exploration's SimHash counts
    "icm": icm.METHOD,  # ICM's curiosity
}
REWARDS: dict[str, Method] = {
    "latent_distance": SKEW_FIT,
    "discern": discern_reward.METHOD,  # DISCERN's learned reward
}


@functools.lru_cache(maxsize=64)
def method_of(config) -> Method:
    """The Method of a LearnerConfig: its goal source's, exploration bonus's and reward's parts."""
    return combine(GOAL_SOURCES[config.goal_source], EXPLORATION_BONUSES[config.exploration_bonus],
                   REWARDS[config.reward])
