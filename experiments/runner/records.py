"""What a run writes of its chunks: metrics.jsonl rows, the checks on them, summary.json."""

from __future__ import annotations

import numpy as np

from experiments.runner.plots import evaluation_metric_names
from experiments.runner.task import Task, jsonable


def chunk_rows(chunk: int, env_steps: int, alphas, num_seeds: int, evaluation: dict | None, train: dict) -> list[dict]:
    """One row per run; `evaluated` False (and no evaluation fields) for a pre-collection chunk."""
    rows = []
    for a, alpha in enumerate(alphas):
        for s in range(num_seeds):
            row = {"chunk": chunk, "env_steps": env_steps, "seed": s, "alpha": alpha,
                   "evaluated": evaluation is not None}
            row.update({name: jsonable(float(v[a, s])) for name, v in sorted((evaluation or {}).items())})
            row.update({f"train/{name}": jsonable(float(v[a, s])) for name, v in sorted(train.items())})
            rows.append(row)
    return rows


def check_finite(train: dict, chunk: int, fewest_valid_slots: float | None = None) -> None:
    if fewest_valid_slots is not None and fewest_valid_slots < 1:
        raise FloatingPointError(f"chunk {chunk}: a skew refresh found no valid slot (the skewed distribution "
                                 "is empty); its weights must not be used")
    bad = train.get("skew_nonfinite_log_density")
    if bad is not None and np.nan_to_num(bad).max() > 0:
        raise FloatingPointError(f"chunk {chunk}: {np.nan_to_num(bad).max():.0f} non-finite log-densities in the "
                                 "skew refresh: the VAE diverged")
    for name in ("sac_q_loss", "vae_loss"):
        values = train.get(name)
        if values is not None and np.any(np.isinf(values)):
            raise FloatingPointError(f"chunk {chunk}: {name} is infinite: {values.tolist()}")


def format_evaluation(evaluation: dict, name: str, alphas) -> str:
    values = evaluation[name]
    return ", ".join(f"α={alpha:g} {values[a].mean():.4f}±{values[a].std():.4f}" for a, alpha in enumerate(alphas))


def make_summary(task: Task, args, rows, alphas, num_seeds, wall_seconds, compile_seconds, settings, buffer_bytes,
                 trainer) -> dict:
    evaluated = [row for row in rows if row.get("evaluated", True)]
    if not evaluated:
        raise ValueError("no chunk of this run was evaluated (a pre-collection as long as the run?)")
    last_chunk = max(row["chunk"] for row in evaluated)
    final = [row for row in rows if row["chunk"] == last_chunk]
    eval_names = evaluation_metric_names(final)
    per_run = {}
    for row in final:
        per_run.setdefault(f"{row['alpha']:g}", {})[str(row["seed"])] = {k: row.get(k) for k in eval_names}

    def values_of(chosen: list[dict], alpha: float) -> np.ndarray:
        """The headline of the chosen rows of one alpha ([S] float64; NaN, stored as None, kept as NaN)."""
        return np.array([np.nan if row.get(task.headline_metric) is None else row[task.headline_metric]
                         for row in chosen if row["alpha"] == alpha], np.float64)

    headline = {}
    for alpha in alphas:
        values = values_of(final, alpha)
        headline[f"{alpha:g}"] = {"mean": float(values.mean()), "std": float(values.std()), "per_seed": values.tolist()}
    first_evaluated = min(row["chunk"] for row in evaluated)
    untrained = [row for row in rows if row["chunk"] == first_evaluated]
    return {
        "task": task.name,
        "preset": args.preset,
        "headline_metric": task.headline_metric,
        "env_steps_per_run": final[0]["env_steps"],
        "final_headline": headline,
        "untrained_headline": {f"{alpha:g}": float(values_of(untrained, alpha).mean()) for alpha in alphas},
        "final_metrics": per_run,
        "alphas": alphas,
        "seeds": num_seeds,
        "wall_seconds": wall_seconds,
        "compile_seconds": compile_seconds,
        "replay_bytes_per_run": buffer_bytes,
        "runtime": {**settings, "devices_used": len(trainer.spec.devices or (None,))},
        "args": vars(args),
        "learner_config": jsonable(task.learner_config),
        "sac_config": jsonable(task.sac_config),
        "precision_policy": precision_policy(settings.get("matmul_precision"), task.learner_config, task.sac_config),
        "observation_model": task.model.name,
        "protocol": task.protocol,
        "env_config": jsonable(task.env.config),
        "notes": task.notes,
    }


def precision_policy(process_precision: str | None, learner_config, sac_config) -> dict:
    """The matmul / convolution precision each phase was traced at (`runtime.MATMUL_PRECISIONS`;
    a phase's own setting, else the process's `--matmul-precision`)."""
    def own_or_process(value):
        return process_precision if value is None else value

    return {"process": process_precision,
            "vae_training": own_or_process(learner_config.vae_matmul_precision),
            "refresh_and_density": own_or_process(learner_config.refresh_matmul_precision),
            "sac_networks": own_or_process(sac_config.network_precision),
            "rollout_encoder_and_renderer": process_precision}
