"""Policy + VAE exports of a run folder: `exports/<chunk>/`, one per evaluation.

An export is each run's `learner.PolicySnapshot` taken just before that chunk's evaluation
(the observation model without its optimiser state, the policy's parameters, the run's key,
the env states the evaluation started from): megabytes, against gigabytes for a resume
checkpoint (the replay buffers). It is written with `skewfit_jax.checkpoint` (CRC-checked,
atomic, the newest `keep` kept) and loads on any device: a run trained on a GPU is
evaluated on a CPU (`python -m experiments.evaluate RUN_DIR`).

    save_export(run_dir, chunk, snapshots, metadata, keep)
    drop_exports_after(run_dir, chunk)                      # on resume from chunk's checkpoint
    snapshots, metadata, chunk = load_export(run_dir, trainer, num_seeds, chunk=None)

metadata: chunk, env_steps, evaluation_index (the run's evaluation number; the goals are
drawn from it), alphas, seeds.
"""

from __future__ import annotations

import os

from skewfit_jax import checkpoint

EXPORTS = "exports"


def export_dir(run_dir: str) -> str:
    return os.path.join(run_dir, EXPORTS)


def export_bytes(snapshots) -> int:
    import jax

    return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(snapshots)
               if hasattr(leaf, "dtype") and not jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key))


def has_exports(run_dir: str) -> bool:
    """Whether the run folder holds at least one export."""
    directory = export_dir(run_dir)
    return os.path.isdir(directory) and bool(checkpoint.all_steps(directory))


def save_export(run_dir: str, chunk: int, snapshots, metadata: dict, keep: int) -> None:
    checkpoint.save_checkpoint(export_dir(run_dir), chunk, snapshots, {**metadata, "chunk": chunk}, keep=keep)


def drop_exports_after(run_dir: str, chunk: int) -> list[int]:
    """Delete the exports after `chunk` (a run resuming from chunk's checkpoint redoes those
    chunks and writes them again); returns the chunks dropped."""
    import shutil

    directory = export_dir(run_dir)
    dropped = [step for step in (checkpoint.all_steps(directory) if os.path.isdir(directory) else []) if step > chunk]
    for step in dropped:
        shutil.rmtree(os.path.join(directory, str(step)))
    return dropped


def load_export(run_dir: str, trainer, num_seeds: int, chunk: int | None = None):
    """(snapshots [A, S], metadata, chunk) of the export after `chunk` (default: the newest).
    Raises SystemExit with the chunks available when there is none such."""
    directory = export_dir(run_dir)
    available = checkpoint.all_steps(directory) if os.path.isdir(directory) else []
    if not available:
        raise SystemExit(f"{run_dir}: no policy export in {directory} (runs write one at every evaluation)")
    if chunk is None:
        chunk = available[-1]
    elif chunk not in available:
        raise SystemExit(f"--checkpoint {chunk}: no export after chunk {chunk} in {directory}; "
                         f"available: {', '.join(map(str, available))}")
    target = trainer.snapshot_like(num_seeds)
    try:
        snapshots, metadata = checkpoint.restore_checkpoint(directory, chunk, target)
    except checkpoint.CorruptCheckpoint as error:
        raise SystemExit(f"{directory}/{chunk}: {error}") from None
    except ValueError as error:
        raise SystemExit(f"{directory}/{chunk} does not fit this run's configuration: {error}") from None
    return snapshots, metadata, chunk
