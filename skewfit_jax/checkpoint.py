"""Save and restore an arbitrary carry pytree with orbax-checkpoint, bit for bit.

On disk, `<directory>/<step>/` holds three orbax items:
    carry     the leaves as a flat {"leaf_000000": array, ...} dict (StandardSave)
    manifest  JSON: for every leaf, its key path, dtype, shape and PRNG impl
    metadata  JSON: the caller's dict (e.g. config, wall time, metrics)

Restoring needs a `target_like` with the carry's tree structure whose leaves have
`.shape` and `.dtype` (a `jax.eval_shape` result, or a concrete carry). The leaves
are restored into that structure in flatten order; the manifest is checked against
the target first and any difference (leaf count, key path, shape, dtype, PRNG impl)
raises ValueError naming the leaf. Static pytree data (e.g. a flax.struct field
with pytree_node=False, such as SACConfig) comes from the target, not the disk.

Zero-size leaves (mjx.Data holds several) carry no bytes; orbax refuses to save them,
so they are recorded in the manifest only and rebuilt as zeros of the target's shape and
dtype on restore.

Leaves may be jax.Arrays, numpy arrays, typed PRNG key arrays (`jax.random.key`),
raw uint32 keys (`jax.random.PRNGKey`, ordinary arrays) or Python scalars
(saved as `jnp.asarray(x)`, which is what `jax.eval_shape` reports for them).
Every leaf comes back as a jax.Array with the saved bytes, dtype and shape, placed
on the target leaf's sharding when it has one and on `jax.devices()[0]` otherwise.

Typed PRNG keys: orbax 0.12.13 can store them natively (it writes key_data and
re-wraps using the abstract target's dtype), but older releases raise on them. This
module does not depend on that: typed keys are converted with
`jax.random.key_data` before saving (plain uint32 on disk), their impl name is
recorded in the manifest, and on restore the uint32 data is re-wrapped with
`jax.random.wrap_key_data(data, impl=<target impl>)` after checking that the
target's impl equals the saved one.

Atomicity comes from orbax's CheckpointManager: a step is written to a temporary
directory and renamed to `<step>` only once complete, so `latest_step` never sees a
partial checkpoint. Saving is synchronous: the files are complete when `save_checkpoint`
returns. Retention: after each save only the newest `keep` steps are kept, and never the
`protect`ed one (the step a run resumed from: the newest known to be good).

Integrity: the manifest holds a CRC-32 of every leaf's bytes. `restore_checkpoint` checks
them after reading, so flipped bytes, a truncated or missing file all raise
`CorruptCheckpoint` (one line naming the step and what failed) instead of restoring
garbage or tracebacks of the storage layer. `restore_newest_valid` walks back from the
newest step to the newest one that restores and verifies, and moves the ones it skipped
to `<directory>/corrupt/` (kept for inspection, out of the way of new steps).
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

MANIFEST_FORMAT = 2
_CARRY, _MANIFEST, _METADATA = "carry", "manifest", "metadata"
CORRUPT_DIR = "corrupt"


class CorruptCheckpoint(ValueError):
    """A checkpoint whose files are missing, unreadable or do not match their checksums."""


def leaf_checksum(value) -> int:
    """CRC-32 of an array's bytes (typed PRNG keys: of their key data), as a Python int."""
    if _is_typed_key(value.dtype):
        value = jax.random.key_data(value)
    return zlib.crc32(np.ascontiguousarray(np.asarray(value)).tobytes()) & 0xFFFFFFFF


def _is_typed_key(dtype) -> bool:
    return jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _key_impl_name(key_like) -> str:
    """Impl name ("threefry2x32", "rbg", ...) of a typed key array or its abstract twin."""
    names = []

    def probe(keys):
        names.append(str(jax.random.key_impl(keys)))
        return jax.random.key_data(keys)

    jax.eval_shape(probe, key_like)
    return names[0]


def _as_array_like(leaf):
    """Leaves with .shape and .dtype pass through; Python/numpy scalars become arrays."""
    if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
        return leaf
    if isinstance(leaf, (bool, int, float, complex, np.generic)):
        return jnp.asarray(leaf)
    raise ValueError(
        f"carry leaf of type {type(leaf).__name__} is not an array or a scalar; "
        "checkpointed carries may hold only arrays, PRNG keys and scalars"
    )


def _is_empty(leaf) -> bool:
    """Zero-size leaves (e.g. mjx.Data's empty contact arrays) hold no bytes: orbax refuses
    to save them, so they are recorded in the manifest only and rebuilt on restore."""
    return int(np.prod(leaf.shape)) == 0


def _empty_leaf(target_leaf):
    """A zero-size jax.Array with the target's shape and dtype, on its placement."""
    placement = _restore_placement(target_leaf)
    if _is_typed_key(target_leaf.dtype):
        data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(target_leaf.shape, target_leaf.dtype))
        keys = jax.random.wrap_key_data(jnp.zeros(data.shape, data.dtype), impl=_key_impl_name(target_leaf))
        return jax.device_put(keys, placement)
    return jax.device_put(jnp.zeros(target_leaf.shape, target_leaf.dtype), placement)


def _leaf_record(path: str, leaf) -> dict:
    return {
        "path": path,
        "dtype": str(leaf.dtype),
        "shape": [int(d) for d in leaf.shape],
        "key_impl": _key_impl_name(leaf) if _is_typed_key(leaf.dtype) else None,
    }


def _flatten(tree) -> tuple[list[str], list[Any], Any]:
    paths_and_leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    paths = [jax.tree_util.keystr(path) for path, _ in paths_and_leaves]
    leaves = [_as_array_like(leaf) for _, leaf in paths_and_leaves]
    return paths, leaves, treedef


def _leaf_name(index: int) -> str:
    return f"leaf_{index:06d}"


def _manager(directory: str, keep: int | None) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(os.path.abspath(os.fspath(directory)), options=options)


def _check_step(step) -> int:
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"step={step!r} must be a Python int >= 0")
    return int(step)


def save_checkpoint(directory, step: int, carry, metadata: dict, keep: int = 3, protect: int | None = None) -> None:
    """Write `carry` and `metadata` as checkpoint `step`, then keep the newest `keep`.

    Args:
      directory: checkpoint root (created if missing); one sub-directory per step.
      step: int >= 0, larger than every step already in `directory`.
      carry: any pytree of arrays / PRNG keys / scalars (see module docstring).
      metadata: a JSON-serialisable dict with string keys.
      keep: how many of the newest steps to retain, >= 1.
      protect: a step never deleted by the retention (the last one known to be good).
    """
    step = _check_step(step)
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"keep={keep!r} must be a Python int >= 1")
    if not isinstance(metadata, dict) or not all(isinstance(k, str) for k in metadata):
        raise ValueError(f"metadata must be a dict with str keys; got {type(metadata).__name__}")
    try:
        json.dumps(metadata)
    except (TypeError, ValueError) as error:
        raise ValueError(f"metadata is not JSON-serialisable: {error}") from error

    paths, leaves, _ = _flatten(carry)
    if not leaves:
        raise ValueError("carry has no leaves; there is nothing to checkpoint")
    manifest = {
        "format": MANIFEST_FORMAT,
        "leaves": [{**_leaf_record(path, leaf), "crc32": None if _is_empty(leaf) else leaf_checksum(leaf)}
                   for path, leaf in zip(paths, leaves)],
    }
    stored = {
        _leaf_name(i): jax.random.key_data(leaf) if _is_typed_key(leaf.dtype) else leaf
        for i, leaf in enumerate(leaves)
        if not _is_empty(leaf)  # zero-size leaves: orbax refuses them; rebuilt from the manifest
    }
    if not stored:
        stored = {"no_data": np.zeros((1,), np.int8)}  # every leaf is empty: orbax needs one item
    manager = _manager(directory, None)
    try:
        existing = manager.all_steps()
        if existing and step <= max(existing):
            raise ValueError(
                f"step={step} must be larger than the newest step {max(existing)} "
                f"already in {directory!s}"
            )
        saved = manager.save(
            step,
            args=ocp.args.Composite(
                **{
                    _CARRY: ocp.args.StandardSave(stored),
                    _MANIFEST: ocp.args.JsonSave(manifest),
                    _METADATA: ocp.args.JsonSave(metadata),
                }
            ),
        )
        manager.wait_until_finished()
        if not saved:
            raise RuntimeError(f"orbax declined to save step {step} in {directory!s}")
        for old in sorted(manager.all_steps())[:-keep]:
            if old != protect:
                manager.delete(old)
    finally:
        manager.close()


def all_steps(directory) -> list[int]:
    """The complete steps in `directory`, oldest first ([] if none)."""
    if not os.path.isdir(directory):
        return []
    manager = _manager(directory, None)
    try:
        return sorted(manager.all_steps())
    finally:
        manager.close()


def latest_step(directory) -> int | None:
    """The newest complete step in `directory`, or None if it holds none."""
    if not os.path.isdir(directory):
        return None
    manager = _manager(directory, None)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def _restore_placement(target_leaf):
    sharding = getattr(target_leaf, "sharding", None)
    if sharding is None:
        return jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return sharding


def _check_against_manifest(manifest: dict, paths, target_leaves) -> None:
    if manifest.get("format") != MANIFEST_FORMAT:
        raise ValueError(
            f"checkpoint manifest format {manifest.get('format')!r} is not {MANIFEST_FORMAT}"
        )
    saved = manifest["leaves"]
    if len(saved) != len(target_leaves):
        raise ValueError(
            f"checkpoint holds {len(saved)} leaves but target_like has {len(target_leaves)}"
        )
    for record, path, leaf in zip(saved, paths, target_leaves):
        expected = _leaf_record(path, leaf)
        for field in ("path", "shape", "dtype", "key_impl"):
            if record[field] != expected[field]:
                raise ValueError(
                    f"leaf {path}: checkpoint has {field}={record[field]!r} "
                    f"(at path {record['path']}) but target_like has {expected[field]!r}"
                )


def restore_checkpoint(directory, step: int, target_like) -> tuple[Any, dict]:
    """Restore checkpoint `step` into the structure of `target_like`.

    Args:
      directory: checkpoint root given to `save_checkpoint`.
      step: an existing step (e.g. `latest_step(directory)`).
      target_like: pytree with the carry's structure; leaves with .shape/.dtype
        (jax.ShapeDtypeStruct from jax.eval_shape, or arrays).
    Returns:
      (carry, metadata): the carry with `target_like`'s tree structure and the
      saved leaves bit for bit; the metadata dict given at save time.
    """
    step = _check_step(step)
    paths, target_leaves, treedef = _flatten(target_like)
    manager = _manager(directory, None)
    try:
        if step not in manager.all_steps():
            raise ValueError(
                f"step={step} is not in {directory!s}; available: {sorted(manager.all_steps())}"
            )
        try:
            header = manager.restore(
                step,
                args=ocp.args.Composite(
                    **{_MANIFEST: ocp.args.JsonRestore(), _METADATA: ocp.args.JsonRestore()}
                ),
            )
        except Exception as error:  # noqa: BLE001 (orbax / tensorstore raise many kinds)
            raise CorruptCheckpoint(f"checkpoint {step} in {directory!s}: its manifest or metadata cannot be "
                                    f"read ({_one_line(error)})") from None
        if not isinstance(header.get(_MANIFEST), dict) or header[_MANIFEST].get("format") != MANIFEST_FORMAT:
            found = header.get(_MANIFEST, {}).get("format") if isinstance(header.get(_MANIFEST), dict) else None
            raise ValueError(f"checkpoint {step} in {directory!s} has manifest format {found!r}, this version "
                             f"reads {MANIFEST_FORMAT} (written by another version of skewfit-jax)")
        _check_against_manifest(header[_MANIFEST], paths, target_leaves)

        abstract = {}
        for i, leaf in enumerate(target_leaves):
            if _is_empty(leaf):
                continue
            placement = _restore_placement(leaf)
            if _is_typed_key(leaf.dtype):
                if len(placement.device_set) != 1:
                    raise ValueError(
                        f"leaf {paths[i]}: typed PRNG keys sharded over "
                        f"{len(placement.device_set)} devices are not supported"
                    )
                data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(leaf.shape, leaf.dtype))
                (device,) = placement.device_set
                abstract[_leaf_name(i)] = jax.ShapeDtypeStruct(
                    data.shape, data.dtype, sharding=jax.sharding.SingleDeviceSharding(device)
                )
            else:
                abstract[_leaf_name(i)] = jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=placement)
        if not abstract:
            abstract = {"no_data": jax.ShapeDtypeStruct((1,), np.int8)}
        try:
            stored = manager.restore(
                step, args=ocp.args.Composite(**{_CARRY: ocp.args.StandardRestore(abstract)})
            )[_CARRY]
        except Exception as error:  # noqa: BLE001
            raise CorruptCheckpoint(f"checkpoint {step} in {directory!s}: its arrays cannot be read "
                                    f"({_one_line(error)})") from None
    finally:
        manager.close()

    for i, record in enumerate(header[_MANIFEST]["leaves"]):
        if record.get("crc32") is not None and leaf_checksum(stored[_leaf_name(i)]) != record["crc32"]:
            raise CorruptCheckpoint(f"checkpoint {step} in {directory!s}: leaf {record['path']} does not match "
                                    "its checksum (the file's bytes changed after it was written)")

    restored_leaves = []
    for i, leaf in enumerate(target_leaves):
        if _is_empty(leaf):
            restored_leaves.append(_empty_leaf(leaf))
            continue
        value = stored[_leaf_name(i)]
        if _is_typed_key(leaf.dtype):
            value = jax.random.wrap_key_data(value, impl=_key_impl_name(leaf))
        restored_leaves.append(value)
    return jax.tree_util.tree_unflatten(treedef, restored_leaves), header[_METADATA]


def _one_line(error: Exception) -> str:
    text = " ".join(str(error).split())
    return (text[:200] + "...") if len(text) > 200 else text or type(error).__name__


def restore_newest_valid(directory, target_like, report=print) -> tuple[Any, dict, int]:
    """Restore the newest step that reads and verifies: (carry, metadata, step).

    Steps that fail (`CorruptCheckpoint`) are reported in one line each and moved to
    `<directory>/corrupt/<step>`; a mismatch with `target_like` (another configuration)
    is not corruption and raises ValueError at once. Raises `CorruptCheckpoint` if no
    step is left."""
    steps = all_steps(directory)
    if not steps:
        raise CorruptCheckpoint(f"no checkpoint in {directory!s}")
    for step in reversed(steps):
        try:
            carry, metadata = restore_checkpoint(directory, step, target_like)
            return carry, metadata, step
        except CorruptCheckpoint as error:
            quarantine = os.path.join(directory, CORRUPT_DIR)
            os.makedirs(quarantine, exist_ok=True)
            shutil.move(os.path.join(directory, str(step)), os.path.join(quarantine, str(step)))
            report(f"{error}; moved it to {os.path.join(quarantine, str(step))} and trying the previous one")
    raise CorruptCheckpoint(f"every checkpoint in {directory!s} failed its checks (moved to "
                            f"{os.path.join(directory, CORRUPT_DIR)})")
