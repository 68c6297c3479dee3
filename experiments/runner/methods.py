"""The paper's comparison methods (Fig. 2) as changes to an image task's learner config.

    --method skewfit       (default) Skew-Fit at every α < 0 and RIG at α = 0, one program
    --method rig           RIG alone (α = 0; the same program as skewfit's α = 0 runs)
    --method her           RIG + HER: prior goals, HER's "future" relabelling with k = 4
    --method count         RIG + #Exploration: SimHash count bonus β / √n on the latents
    --method icm           RIG + ICM: the forward model's error as a bonus
    --method discern-g     RIG + DISCERN-g: goals from DISCERN's diverse goal buffer
    --method discern       RIG + DISCERN: DISCERN-g and DISCERN's learned reward
    --method autogoal-gan  RIG + AutoGoal GAN: goals of intermediate difficulty from an LSGAN

A method is data: the `LearnerConfig` fields it sets, where each value comes from, and
whether the α axis means anything for it (a method without skewing trains α = 0 only); a
method whose settings depend on the task (the goal GAN's set, sized from the episodes it
gets) derives them from the task's config (`derive`). The task builder applies it once
(`apply`), and summary.json records it (`record`, in notes).
The mechanisms are in `skewfit_jax/baselines/`; every other setting (the VAE, SAC, the
relabelling fractions, the protocol's choices) is the task's, as for RIG, so that a method
differs from RIG by its mechanism only.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable

METHODS = ("skewfit", "rig", "her", "count", "icm", "discern-g", "discern", "autogoal-gan")  # the --method choices (tests/test_methods.py checks they are all defined)


@dataclasses.dataclass(frozen=True)
class Method:
    """name: the --method value; title: as the paper names it; changes: LearnerConfig field ->
    value; sources: field -> where the value comes from; skews: whether α < 0 applies;
    derive: the task's LearnerConfig -> further field -> value changes (None: none)."""

    name: str
    title: str
    changes: dict
    sources: dict
    skews: bool
    derive: Callable | None = None


HER_FUTURE_K = 4  # HER's "future" strategy: k relabelled goals per transition kept

ERL = "the authors' export of the baseline (jcoreyes/erl, experiments/murtaza/multiworld/skew_fit/*/baselines)"
ERL_DISCERN = ("the authors' export's DISCERN config (jcoreyes/erl, experiments/references/discern/door.py: "
               "goal_buffer_size 1024, p_add_non_diverse 0.05, p_replace swept at 0.01). Nothing in that export "
               "reads it: its DiverseGoals algorithm (rlkit/torch/vae/discern_diverse_algorithm.py) is constructed "
               "nowhere and the config's use_discern_sampling is read nowhere")
DISCERN_G_SOURCES = {
    "goal_source": "DISCERN (Warde-Farley et al. 2019): exploration goals uniform over a fixed-size buffer of past "
                   "latents kept diverse by a replacement rule on summed pairwise distances, the rule the "
                   "authors' export's DiverseGoals class codes, without its two bugs (it compares the wrong "
                   "incumbent and replaces 95 % of the time: skewfit_jax/baselines/diverse_goals.py). The "
                   "Skew-Fit paper's E.1 calls DISCERN's goal sampling 'a non-parametric approach based on "
                   "clustering'; no clustering is done here, nor in the export's code",
    "relabel_goal_source": "chosen here: DISCERN-g's 50 % 'sampled' relabelled goals come from the same goal "
                           "buffer, as a method's goal distribution replaces p_phi for exploration and for "
                           "relabelling in the release (relabel_goal_source='exploration'). No source says "
                           "which: E.1 says nothing of relabelling, and the export's DISCERN door config leaves "
                           "the replay buffer's relabeling_goal_sampling_mode at its default, 'vae_prior' "
                           "(rlkit/data_management/online_vae_replay_buffer.py), besides not running DiverseGoals "
                           "at all. The alternative, relabelling from the VAE prior, is "
                           "LearnerConfig(relabel_goal_source='prior')",
    "goal_buffer.size": f"1024, {ERL_DISCERN}",
    "goal_buffer.p_replace": "0.01, the same config's sweep",
    "goal_buffer.p_add_non_diverse": "0.05, the same config",
    "goal_buffer (filling)": "every candidate is appended until the buffer is full, as DiverseGoals does",
}
GOAL_GAN_MIN_ATTEMPTS = 2  # the original's n_traj (rllab-curriculum, maze_gan.py; label_states_from_paths)
GOAL_GAN_ITERATIONS_PER_SET = 5  # the original's inner_iters


def goal_gan_sized(config) -> dict:
    """{"goal_gan": the GoalGANConfig} with gan_goals + replayed_goals sized so that each goal of a
    set gets GOAL_GAN_MIN_ATTEMPTS of the episodes the set gets (`goal_gan.goal_set_sizes`):
    the paper preset's Door (one env, 5 episodes an iteration) 25 episodes, 8 + 4 goals;
    Pusher and Pickup 50, 17 + 8."""
    from skewfit_jax.baselines import goal_gan

    settings = dataclasses.replace(config.goal_gan, min_attempts=GOAL_GAN_MIN_ATTEMPTS,
                                   iterations_per_goal_set=GOAL_GAN_ITERATIONS_PER_SET)
    episodes = config.num_envs * config.episodes_per_iteration * GOAL_GAN_ITERATIONS_PER_SET
    gan_goals, replayed_goals = goal_gan.goal_set_sizes(episodes, GOAL_GAN_MIN_ATTEMPTS)
    return {"goal_gan": dataclasses.replace(settings, gan_goals=gan_goals, replayed_goals=replayed_goals)}


DEFINITIONS = {
    "skewfit": Method(
        name="skewfit", title="RIG + Skew-Fit (α < 0) and RIG (α = 0)", changes={},
        sources={"*": "the task's preset and --protocol (docs/settings.md: the paper's settings, or the authors' "
                      "release)"},
        skews=True),
    "rig": Method(
        name="rig", title="RIG", changes={},
        sources={"*": "RIG (Nair et al. 2018) is Skew-Fit at α = 0: goals and VAE batches uniform over the buffer"},
        skews=False),
    "her": Method(
        name="her", title="RIG + HER",
        changes={"relabel_fractions": (1.0 / (1 + HER_FUTURE_K), 0.0, HER_FUTURE_K / (1 + HER_FUTURE_K)),
                 "goal_source": "prior"},
        sources={
            "relabel_fractions": f"HER (Andrychowicz et al. 2017), 'future' with k = {HER_FUTURE_K}: a transition "
                                 "keeps its own goal with probability 1 / (1 + k) = 0.2 and is relabelled with a "
                                 "later state of its episode otherwise (0.8); none from p_phi or the prior: the "
                                 "reading chosen here of the Skew-Fit paper's E.1, which says HER 'relabels goals "
                                 "based on states seen in the rest of the trajectory' and gives no fractions (no "
                                 "public config of it exists)",
            "goal_source": "RIG (Nair et al. 2018): exploration goals from the VAE prior N(0, I), decoded",
        },
        skews=False),
    "count": Method(
        name="count", title="RIG + #Exploration", changes={"exploration_bonus": "count"},
        sources={
            "exploration_bonus": "#Exploration (Tang et al. 2017): SimHash codes sgn(A z) of the latents, a fixed "
                                 "Gaussian A, bonus β / √n(code) of the transition's next latent added to the "
                                 "reward; the counts are those of the buffer's current latents at each SAC phase "
                                 "(the authors' export adds every refresh's codes to stale counts: "
                                 "skewfit_jax/baselines/count_bonus.py)",
            "count.bits": f"16, {ERL}",
            "count.scale": f"0.01, {ERL} (their sweep: 0.01 / 0.1 / 1 / 10)",
            "relabel_fractions": f"the task's, as RIG's ({ERL} relabels 0 / 0.5 / 0.5)",
        },
        skews=False),
    "icm": Method(
        name="icm", title="RIG + ICM", changes={"exploration_bonus": "icm"},
        sources={
            "exploration_bonus": "ICM (Pathak et al. 2017) on the latents: features φ(z), an inverse model "
                                 "(regression on the tanh actions) and a forward model; bonus η/2 ‖f(φ(z), a) − "
                                 "φ(z′)‖² added to the reward (no public config of this baseline exists)",
            "icm.forward_weight": "0.2, the original code's FORWARD_LOSS_WT (loss 0.8 inverse + 0.2 forward)",
            "icm.eta": "0.01, the original code's bonus scale",
            "icm.learning_rate": "1e-4, the step size the original ran with: its PREDICTION_LR_SCALE 10 "
                                 "multiplies the predictor's loss (src/a3c.py), not its learning rate as the "
                                 "constant's comment says, and its Adam (LEARNING_RATE 1e-4, the gradient "
                                 "clipped to global norm 40) takes steps of about the same size whatever the "
                                 "loss's scale; the reading of the comment, 1e-3, is ICMConfig(learning_rate=1e-3)",
            "icm.feature_dim, icm.hidden": "32 and 256, chosen here (the original: 288 conv features of 42 × 42 "
                                           "frames, 256 hidden units)",
        },
        skews=False),
    "discern-g": Method(
        name="discern-g", title="RIG + DISCERN-g",
        changes={"goal_source": "diverse_buffer", "relabel_goal_source": "exploration"},
        sources=DISCERN_G_SOURCES, skews=False),
    "discern": Method(
        name="discern", title="RIG + DISCERN",
        changes={"goal_source": "diverse_buffer", "relabel_goal_source": "exploration", "reward": "discern"},
        sources={
            **DISCERN_G_SOURCES,
            "reward": "DISCERN: max(0, ξ(z′)·ξ(g)) of an L2-normalised embedding ξ trained to pick an episode's "
                      "goal among decoys from the goal buffer given its final latent; it replaces the latent "
                      "distance on the relabelled transitions into an episode's last frame and is 0 on the others, "
                      "as DISCERN rewards the final step only (discern.reward_steps='final'; 'every' rewards every "
                      "transition: skewfit_jax/baselines/discern_reward.py)",
            "discern.*": "chosen here where the DISCERN paper gives no number for latents; inverse_temperature "
                         "K + 1 = 32 not checked against the paper (docstring of DiscernConfig)",
        },
        skews=False),
    "autogoal-gan": Method(
        name="autogoal-gan", title="RIG + AutoGoal GAN", changes={"goal_source": "goal_gan"},
        sources={
            "goal_source": "AutoGoal GAN (Florensa et al. 2018): a least-squares GAN over latents generates the "
                           "exploration goals, trained on goals labelled 1 exactly when their success rate lies in "
                           "[R_min, R_max]; generated and replayed old goals 2 : 1; an episode's goal taken from the "
                           "set without replacement (the original's UniformListStateGenerator, "
                           "with_replacement=False) (skewfit_jax/baselines/goal_gan.py)",
            "goal_gan.r_min, goal_gan.r_max": "0.1 and 0.9, the Goal GAN paper (its maze code labels 0 < R < 1, "
                                              "the same for 2-9 attempts)",
            "goal_gan.gan_goals, goal_gan.replayed_goals": "sized from the task (goal_gan_sized): as many goals as "
                                                            "the episodes of a set allow min_attempts each, 2 : 1 "
                                                            "like the original's 200 + 100",
            "goal_gan.min_attempts": f"{GOAL_GAN_MIN_ATTEMPTS}, the original's n_traj: label_states_from_paths "
                                     "labels only goals with at least n_traj paths; the others take no part in a "
                                     "label round",
            "goal_gan.iterations_per_goal_set": f"{GOAL_GAN_ITERATIONS_PER_SET}, the original's policy iterations "
                                                "per outer iteration (inner_iters)",
            "goal_gan.success_at": "'any_step', the original: its goal env ends an episode when the goal is "
                                   "reached (terminate_env=True) and labels by the path's sum of goal_reached; "
                                   "'final_step' is the alternative",
            "goal_gan.success_threshold": "1.0 (latent distance), chosen here: a unit of the VAE prior's standard "
                                          "deviation, as the original's ant maze uses terminal_eps 1",
            "goal_gan.goal_noise_norm, goal_gan.old_goal_min_distance": "0.71 and 0.3 in latent units: the "
                "original's goal_noise_level 0.5 per coordinate of a 2-D goal space (RMS norm 0.71) and coll_eps "
                "0.3, both relative to its ant maze's terminal_eps 1 = success_threshold here",
            "goal_gan (relabelling)": "not changed: the 50 % 'sampled' relabelled goals follow the protocol's "
                                      "--relabel-goals, the VAE prior (paper) or the GAN's goal set, uniform "
                                      "(release: the exploration goal source)",
            "goal_gan (pre-collection)": "chosen here: episodes of the release's pre-collection pursue prior goals "
                                         "and count for no goal; label rounds start after it",
        },
        skews=False, derive=goal_gan_sized),
}



def method_of(args: argparse.Namespace) -> Method:
    """The Method the parsed arguments ask for (runs saved before --method existed: skewfit)."""
    return DEFINITIONS[getattr(args, "method", "skewfit")]


def settle_alphas(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: list[str]) -> None:
    """A method that does not skew trains α = 0 only: without --alpha in argv the task's
    default alphas become [0.0]; an α < 0 given on the command line is a parser error."""
    method = method_of(args)
    if method.skews or args.resume:
        return
    if not any(token == "--alpha" or token.startswith("--alpha=") for token in argv):
        args.alpha = [0.0]
    elif any(alpha != 0.0 for alpha in args.alpha):
        parser.error(f"--method {method.name}: --alpha={args.alpha}: {method.title} does not skew its goal "
                     "distribution, so it trains α = 0 only (pass --alpha 0, or leave --alpha out)")


def changes_of(method: Method, config) -> dict:
    """The LearnerConfig changes of `method` on the task's config: its changes and its derived ones."""
    return {**method.changes, **(method.derive(config) if method.derive is not None else {})}


def apply(config, args: argparse.Namespace):
    """config (a `LearnerConfig`) with the method's changes (validated again by LearnerConfig)."""
    return dataclasses.replace(config, **changes_of(method_of(args), config))


def record(args: argparse.Namespace, config=None) -> dict:
    """What summary.json's notes say of the method: its name, title, settings (the derived ones
    too, taken from config, the applied LearnerConfig) and their sources."""
    method = method_of(args)
    settings = dict(method.changes)
    if method.derive is not None and config is not None:
        settings.update({field: getattr(config, field) for field in method.derive(config)})
    return {"name": method.name, "title": method.title,
            "settings": {field: (list(value) if isinstance(value, tuple) else
                                 dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value)
                         for field, value in settings.items()},
            "sources": dict(method.sources)}
