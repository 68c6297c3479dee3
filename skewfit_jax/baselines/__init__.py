"""The mechanisms of the paper's comparison methods (Fig. 2), as pure functions on latents.

    count_bonus.py     #Exploration (Tang et al. 2017): SimHash codes, counts, β / √n
    icm.py             ICM (Pathak et al. 2017): forward / inverse models, curiosity reward
    diverse_goals.py   DISCERN's diverse goal buffer (Warde-Farley et al. 2019)
    discern_reward.py  DISCERN's learned reward: an embedding trained against decoys
    goal_gan.py        AutoGoal GAN (Florensa et al. 2018): labels, LSGAN, the goal set

Each module ends with its `METHOD`, a `skewfit_jax.method.Method`: the functions through
which the learner's iteration (`skewfit_jax.learner.iteration`) runs it. `registry.py` maps
the names `LearnerConfig` accepts (`goal_source`, `exploration_bonus`, `reward`) to them and
combines a configuration's parts (`registry.method_of`); each method's settings are the
config dataclass its module defines, a field of `LearnerConfig`; the command line's
`--method`: `experiments/runner/methods.py`.

Adding a method: a module here with its mechanism and its `METHOD` (the `Method` fields it
needs, `skewfit_jax.method`), and its entry in the registry table of its kind; a method with
settings adds its config dataclass as a `LearnerConfig` field, and a `--method` choice is an
entry of `experiments/runner/methods.py`'s DEFINITIONS.
"""
