"""The paper's text against the authors' release: one switch, and each setting on its own.

    python -m experiments.door --protocol release ...            every setting as released
    python -m experiments.door --protocol paper --density-estimator mean_log_weight ...

`--protocol paper` (the default) follows the paper's text (docs/settings.md) in every setting but
one, where its text and its results disagree: half of each batch's relabelled goals come
from the exploration goal source, as in the release that produced the paper's figures, not
from the VAE prior that E.7 names (`--relabel-goals prior` gives the text's). On Door (3 + 3
seeds on a GPU, docs/results.md) the text's prior relabels end at 0.17 rad against RIG's
0.33, far from Fig. 2's ~0.05; the exploration source ends at 0.030 against 0.190, Skew-Fit
below RIG at every evaluation from 40K steps, as in Fig. 2. `--protocol release` follows the
authors' release (rlkit + multiworld; docs/settings.md, 'Release protocol'). Every setting below also has its own flag,
which overrides the protocol's value; the resolved settings are recorded in summary.json
under "protocol".

| setting | paper's text | release | flag |
|---|---|---|---|
| data-only collection before epoch 0 | none | 10,000 env steps (no SAC, no VAE, no evaluation, prior goals) | `--pre-collection-steps` |
| run length (Door / Pusher / Pickup) | 170 / 1000 / 750 epochs | the same after the pre-collection: 95K / 510K / 385K steps | `--env-steps` |
| VAE schedule | E.7: Door 1, Pusher and Pickup 2; skewed from epoch 10 | Door and Pickup 1 thinned to every 3rd epoch after 300, Pusher 2; skewed from the refresh of epoch 12 | `--vae-schedule` |
| evaluation | this project's: 10 episodes on envs of their own, a fixed set of 100 goals in turn | every epoch; Door 5 episodes on the exploration envs, goals drawn from 1,000 presampled; Pusher 10 episodes, fresh uniform goals; Pickup 10 episodes from 500 presampled (75 % in hand) | `--evaluation` |
| density estimator (K = 10) | log-mean-exp of the importance weights | mean of the log-weights | `--density-estimator` |
| 50 % relabelled goals | the exploration goal source (the text, E.7: the VAE prior N(0, I), `--relabel-goals prior`) | the exploration goal source | `--relabel-goals` |
| −α·log π in the soft target | yes | no (added to rlkit 8 days after the release commit) | `--soft-target-entropy` |
| decoder output | sigmoid (the paper is silent) | linear, clamped to [0, 1] | `--vae-decoder-output` |
| image stored with a rollout goal (re-encoded at refreshes) | the goal's own image (buffer frame, or decoded prior sample) | the decoded goal latent | `--rollout-goal-images` |
"""

from __future__ import annotations

import argparse
import dataclasses

PROTOCOLS: tuple[str, ...] = ("paper", "release")
VAE_SCHEDULES: tuple[str, ...] = ("paper", "release")
EVALUATIONS: tuple[str, ...] = ("fixed", "release")
RELABEL_GOALS: tuple[str, ...] = ("prior", "exploration")
ON_OFF: tuple[str, ...] = ("on", "off")
RELEASE_PRE_COLLECTION_ENV_STEPS = 10_000


@dataclasses.dataclass(frozen=True)
class ProtocolSettings:
    """The settings a protocol fixes (module docstring); flags override them one by one."""

    name: str
    pre_collection_steps: int
    vae_schedule: str
    evaluation: str
    density_estimator: str
    relabel_goals: str
    soft_target_entropy: str
    vae_decoder_output: str
    rollout_goal_images: str


PAPER = ProtocolSettings(name="paper", pre_collection_steps=0, vae_schedule="paper", evaluation="fixed",
                         density_estimator="logmeanexp", relabel_goals="exploration", soft_target_entropy="on",
                         vae_decoder_output="sigmoid", rollout_goal_images="source")
RELEASE = ProtocolSettings(name="release", pre_collection_steps=RELEASE_PRE_COLLECTION_ENV_STEPS,
                           vae_schedule="release", evaluation="release", density_estimator="mean_log_weight",
                           relabel_goals="exploration", soft_target_entropy="off", vae_decoder_output="clamp",
                           rollout_goal_images="decoded")
BY_NAME = {"paper": PAPER, "release": RELEASE}
OVERRIDABLE = tuple(f.name for f in dataclasses.fields(ProtocolSettings) if f.name != "name")


DENSITY_ESTIMATORS: tuple[str, ...] = ("logmeanexp", "mean_log_weight")  # skewfit_jax.skew
DECODER_OUTPUTS: tuple[str, ...] = ("clamp", "sigmoid")  # skewfit_jax.vae_conv
ROLLOUT_GOAL_IMAGES: tuple[str, ...] = ("source", "decoded")  # skewfit_jax.learner_config


def add_protocol_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """`--protocol` and one flag per setting (default: the protocol's value). No JAX import."""
    parser.add_argument("--protocol", choices=PROTOCOLS, default="paper",
                        help="paper: the paper's text, relabelling from the exploration goal source as its results "
                             "did (default); release: the authors' rlkit release. Each setting below overrides the "
                             "protocol's value")
    parser.add_argument("--pre-collection-steps", type=int, default=None,
                        help="env steps collected before epoch 0 with no training (paper 0, release 10000)")
    parser.add_argument("--vae-schedule", choices=VAE_SCHEDULES, default=None,
                        help="paper: E.7's schedules 1 / 2; release: rlkit's custom_schedule(_2), skewed from "
                             "epoch 12")
    parser.add_argument("--evaluation", choices=EVALUATIONS, default=None,
                        help="fixed: 10 episodes on envs of their own over a fixed goal set in turn (paper); "
                             "release: the release's episodes, goals and envs per task")
    parser.add_argument("--density-estimator", choices=DENSITY_ESTIMATORS, default=None,
                        help="log p̂ from K = 10 importance weights: logmeanexp (paper) or mean_log_weight (release)")
    parser.add_argument("--relabel-goals", choices=RELABEL_GOALS, default=None,
                        help="the 50%% sampled relabelled goals: exploration (both protocols' default: the "
                             "exploration goal source, as in the release that made the paper's figures) or prior "
                             "(the VAE prior, as the paper's E.7 reads)")
    parser.add_argument("--soft-target-entropy", choices=ON_OFF, default=None,
                        help="include -alpha log pi(a'|s') in SAC's target (paper on, release off)")
    parser.add_argument("--vae-decoder-output", choices=DECODER_OUTPUTS, default=None,
                        help="sigmoid (paper: unspecified; default) or clamp (release: linear output clipped to "
                             "[0, 1])")
    parser.add_argument("--rollout-goal-images", choices=ROLLOUT_GOAL_IMAGES, default=None,
                        help="the image stored with a rollout goal and re-encoded at every refresh: source (the "
                             "goal's own frame or decoded prior sample; paper) or decoded (release)")
    return parser


def resolve(args) -> ProtocolSettings:
    """The protocol's settings with every flag the user gave applied; validated."""
    base = BY_NAME[getattr(args, "protocol", "paper") or "paper"]
    changes = {name: getattr(args, name) for name in OVERRIDABLE if getattr(args, name, None) is not None}
    settings = dataclasses.replace(base, **changes)
    if settings.pre_collection_steps < 0:
        raise ValueError(f"--pre-collection-steps={settings.pre_collection_steps} must be >= 0")
    return settings


def as_record(settings: ProtocolSettings, args) -> dict:
    """summary.json's "protocol": the resolved settings and which of them a flag changed."""
    record = dataclasses.asdict(settings)
    record["overridden"] = sorted(name for name in OVERRIDABLE if getattr(args, name, None) is not None)
    return record
