"""The paper's comparison methods (Fig. 2) as changes to an image task's learner config.

    --method skewfit   (default) Skew-Fit at every α < 0 and RIG at α = 0, one program
    --method her       RIG + HER (Andrychowicz et al. 2017): exploration goals from the VAE
                       prior, HER's "future" relabelling with k = 4, no prior-sampled relabels

A method is data: the `LearnerConfig` fields it sets, where each value comes from, and
whether the α axis means anything for it (a method without skewing trains α = 0 only). The
task builder applies it once (`apply`), and summary.json records it (`record`, in notes).
The other systems of the paper's comparison (AutoGoal GAN, DISCERN, DISCERN-g, ICM,
#Exploration) need mechanisms the learner does not have yet; they are not listed here.
"""

from __future__ import annotations

import argparse
import dataclasses

METHODS = ("skewfit", "her")  # the --method choices (tests/test_methods.py checks they are all defined)


@dataclasses.dataclass(frozen=True)
class Method:
    """name: the --method value; title: as the paper names it; changes: LearnerConfig field ->
    value; sources: field -> where the value comes from; skews: whether α < 0 applies."""

    name: str
    title: str
    changes: dict
    sources: dict
    skews: bool


HER_FUTURE_K = 4  # HER's "future" strategy: k relabelled goals per transition kept

DEFINITIONS = {
    "skewfit": Method(
        name="skewfit", title="RIG + Skew-Fit (α < 0) and RIG (α = 0)", changes={},
        sources={"*": "the task's preset and --protocol (SPEC: the paper's settings, or the authors' release)"},
        skews=True),
    "her": Method(
        name="her", title="RIG + HER",
        changes={"relabel_fractions": (1.0 / (1 + HER_FUTURE_K), 0.0, HER_FUTURE_K / (1 + HER_FUTURE_K)),
                 "goal_source": "prior"},
        sources={
            "relabel_fractions": f"HER (Andrychowicz et al. 2017), 'future' with k = {HER_FUTURE_K}: a transition "
                                 "keeps its own goal with probability 1 / (1 + k) = 0.2 and is relabelled with a "
                                 "later state of its episode otherwise (0.8); none from p_phi or the prior, as the "
                                 "Skew-Fit paper's E.1 describes the baseline (no public config of it exists)",
            "goal_source": "RIG (Nair et al. 2018): exploration goals from the VAE prior N(0, I), decoded",
        },
        skews=False),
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


def apply(config, args: argparse.Namespace):
    """config (a `LearnerConfig`) with the method's changes (validated again by LearnerConfig)."""
    return dataclasses.replace(config, **method_of(args).changes)


def record(args: argparse.Namespace) -> dict:
    """What summary.json's notes say of the method: its name, title, settings and their sources."""
    method = method_of(args)
    return {"name": method.name, "title": method.title,
            "settings": {field: list(value) if isinstance(value, tuple) else value
                         for field, value in method.changes.items()},
            "sources": dict(method.sources)}
