"""Checkpoints restore a scanned training carry bit for bit (SAC on a toy task, typed
and raw PRNG keys, a uint8 frame buffer, counters, nested flax dataclasses)."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from skewfit_jax.checkpoint import latest_step, restore_checkpoint, save_checkpoint
from skewfit_jax.sac import SACBatch, SACConfig, SACState, init_sac, sac_update

CONFIG = SACConfig(policy_hidden_sizes=(16, 16), q_hidden_sizes=(16, 16))
DIM, REPLAY_SIZE, BATCH, FRAMES, UPDATES_PER_CHUNK = 2, 512, 64, 128, 25


@struct.dataclass
class Counters:
    frames_written: jax.Array  # [] int32
    noise_key: jax.Array  # [] key<rbg>: a typed key with a non-default impl


@struct.dataclass
class LoopCarry:
    sac: SACState
    rng: jax.Array  # [] key<fry>
    frame_rng: jax.Array  # [2] uint32 raw key
    frames: jax.Array  # [FRAMES, 48, 48, 3] uint8, ~0.9 MB
    counters: Counters
    last_q_loss: jax.Array  # [] float32


def make_replay() -> SACBatch:
    """Random transitions of the point task s' = clip(s + 0.1 a), r = -‖g - s'‖."""
    keys = jax.random.split(jax.random.key(0), 3)
    obs = jax.random.uniform(keys[0], (REPLAY_SIZE, DIM), minval=-1, maxval=1)
    goal = jax.random.uniform(keys[1], (REPLAY_SIZE, DIM), minval=-1, maxval=1)
    action = jax.random.uniform(keys[2], (REPLAY_SIZE, DIM), minval=-1, maxval=1)
    next_obs = jnp.clip(obs + 0.1 * action, -1, 1)
    return SACBatch(obs, action, next_obs, goal, -jnp.linalg.norm(goal - next_obs, axis=-1))


REPLAY = make_replay()


def make_carry(seed: int) -> LoopCarry:
    return LoopCarry(
        sac=init_sac(jax.random.key(seed), DIM, DIM, DIM, CONFIG),
        rng=jax.random.key(seed + 1),
        frame_rng=jax.random.PRNGKey(seed + 2),
        frames=jnp.zeros((FRAMES, 48, 48, 3), jnp.uint8),
        counters=Counters(jnp.zeros((), jnp.int32), jax.random.key(seed + 3, impl="rbg")),
        last_q_loss=jnp.zeros((), jnp.float32),
    )


def train_step(carry: LoopCarry, _) -> tuple[LoopCarry, jax.Array]:
    rng, index_rng, update_rng = jax.random.split(carry.rng, 3)
    frame_rng, frame_key = jax.random.split(carry.frame_rng)
    noise_key, noise_sample_key = jax.random.split(carry.counters.noise_key)
    indices = jax.random.randint(index_rng, (BATCH,), 0, REPLAY_SIZE)
    sac, metrics = sac_update(carry.sac, jax.tree.map(lambda x: x[indices], REPLAY), update_rng)
    frame = jax.random.randint(frame_key, (48, 48, 3), 0, 256).astype(jnp.uint8)
    noise = jax.random.bits(noise_sample_key, (), jnp.uint8)
    slot = carry.counters.frames_written % FRAMES
    frames = carry.frames.at[slot].set(frame + noise)
    carry = LoopCarry(
        sac=sac,
        rng=rng,
        frame_rng=frame_rng,
        frames=frames,
        counters=Counters(carry.counters.frames_written + 1, noise_key),
        last_q_loss=metrics["q_loss"],
    )
    return carry, metrics["q_loss"]


@functools.partial(jax.jit, static_argnames="num_updates")
def train(carry: LoopCarry, num_updates: int) -> tuple[LoopCarry, jax.Array]:
    """num_updates scanned train steps; returns the carry and the last q_loss."""
    carry, q_losses = jax.lax.scan(train_step, carry, None, length=num_updates)
    return carry, q_losses[-1]


def raw(leaf) -> np.ndarray:
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return np.asarray(leaf)


def assert_bit_identical(actual, expected) -> None:
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        assert a.dtype == e.dtype and a.shape == e.shape, (a.dtype, e.dtype, a.shape, e.shape)
        np.testing.assert_array_equal(raw(a), raw(e))


@pytest.mark.slow  # the learner's resume is checked in the fast tier too (test_learner.py)
def test_training_resumed_from_checkpoint_is_bit_identical(tmp_path):
    start = make_carry(seed=7)
    straight, straight_loss = train(start, 2 * UPDATES_PER_CHUNK)  # one scan of 2N

    half, _ = train(start, UPDATES_PER_CHUNK)
    save_checkpoint(tmp_path, 1, half, {"updates": UPDATES_PER_CHUNK, "note": "half"})
    del half
    assert latest_step(tmp_path) == 1
    target_like = jax.eval_shape(make_carry, 0)  # a fresh, abstract structure
    restored, metadata = restore_checkpoint(tmp_path, latest_step(tmp_path), target_like)
    assert metadata == {"updates": UPDATES_PER_CHUNK, "note": "half"}
    assert restored.sac.config == CONFIG  # static data comes from the target
    resumed, resumed_loss = train(restored, UPDATES_PER_CHUNK)

    assert_bit_identical(resumed, straight)
    np.testing.assert_array_equal(resumed_loss, straight_loss)
    assert int(resumed.sac.num_updates) == 2 * UPDATES_PER_CHUNK
    assert int(resumed.counters.frames_written) == 2 * UPDATES_PER_CHUNK
    # The run really moved: a restore that returned the initial carry would fail above.
    assert not np.array_equal(raw(straight.rng), raw(start.rng))
    assert np.any(np.asarray(straight.frames) != 0)


def test_typed_and_raw_keys_survive(tmp_path):
    carry = make_carry(seed=3)
    save_checkpoint(tmp_path, 0, carry, {})
    restored, _ = restore_checkpoint(tmp_path, 0, jax.eval_shape(make_carry, 0))
    assert restored.rng.dtype == carry.rng.dtype and str(restored.rng.dtype) == "key<fry>"
    assert str(restored.counters.noise_key.dtype) == "key<rbg>"
    assert jax.random.key_impl(restored.counters.noise_key) == jax.random.key_impl(carry.counters.noise_key)
    assert restored.frame_rng.dtype == jnp.uint32 and restored.frame_rng.shape == (2,)
    for draw_from in (lambda c: c.rng, lambda c: c.counters.noise_key, lambda c: c.frame_rng):
        np.testing.assert_array_equal(
            jax.random.normal(draw_from(restored), (5,)), jax.random.normal(draw_from(carry), (5,))
        )
    assert_bit_identical(restored, carry)


def test_keeps_last_n_and_ignores_partial_writes(tmp_path):
    assert latest_step(tmp_path / "missing") is None
    carry = {"counter": jnp.int32(0), "buffer": jnp.zeros((1000,), jnp.uint8)}
    for step in range(1, 6):
        carry = {"counter": jnp.int32(step), "buffer": jnp.full((1000,), step, jnp.uint8)}
        save_checkpoint(tmp_path, step, carry, {"step": step}, keep=2)
    assert sorted(os.listdir(tmp_path)) == ["4", "5"]
    assert latest_step(tmp_path) == 5
    restored, metadata = restore_checkpoint(tmp_path, 4, jax.eval_shape(lambda: carry))
    assert int(restored["counter"]) == 4 and metadata == {"step": 4}
    assert np.all(np.asarray(restored["buffer"]) == 4)
    with pytest.raises(ValueError, match="step=2 is not in"):
        restore_checkpoint(tmp_path, 2, jax.eval_shape(lambda: carry))
    # A save interrupted before orbax's final rename leaves a tmp directory only.
    os.makedirs(tmp_path / "9.orbax-checkpoint-tmp-123")
    assert latest_step(tmp_path) == 5


def test_rejects_bad_steps_metadata_and_mismatched_targets(tmp_path):
    carry = {"key": jax.random.key(0, impl="rbg"), "x": jnp.arange(3.0)}
    save_checkpoint(tmp_path, 10, carry, {"ok": True})
    with pytest.raises(ValueError, match="step=10 must be larger"):
        save_checkpoint(tmp_path, 10, carry, {})
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        save_checkpoint(tmp_path, 11, carry, {"array": np.zeros(2)})
    with pytest.raises(ValueError, match="keep=0"):
        save_checkpoint(tmp_path, 11, carry, {}, keep=0)
    wrong_shape = {"key": carry["key"], "x": jnp.arange(4.0)}
    with pytest.raises(ValueError, match=r"leaf \['x'\]: checkpoint has shape=\[3\]"):
        restore_checkpoint(tmp_path, 10, jax.eval_shape(lambda: wrong_shape))
    wrong_dtype = {"key": carry["key"], "x": jnp.arange(3)}
    with pytest.raises(ValueError, match=r"leaf \['x'\]: checkpoint has dtype='float32'"):
        restore_checkpoint(tmp_path, 10, jax.eval_shape(lambda: wrong_dtype))
    wrong_impl = {"key": jax.random.key(0, impl="threefry2x32"), "x": carry["x"]}
    with pytest.raises(ValueError, match=r"leaf \['key'\]: checkpoint has dtype='key<rbg>'"):
        restore_checkpoint(tmp_path, 10, jax.eval_shape(lambda: wrong_impl))
    extra_leaf = {**carry, "y": jnp.zeros(())}
    with pytest.raises(ValueError, match="holds 2 leaves but target_like has 3"):
        restore_checkpoint(tmp_path, 10, jax.eval_shape(lambda: extra_leaf))


# ----------------------------------------------------------------------------- integrity

from skewfit_jax.checkpoint import CorruptCheckpoint, all_steps, restore_newest_valid  # noqa: E402


def _step_carry(step):
    """Incompressible leaves, so the arrays' data files are the checkpoint's largest."""
    return {"counter": jnp.int32(step),
            "buffer": jax.random.randint(jax.random.key(step), (50_000,), 0, 256).astype(jnp.uint8),
            "weights": jax.random.normal(jax.random.key(100 + step), (4096,))}


def _three_steps(tmp_path):
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, _step_carry(step), {"step": step}, keep=3)
    return jax.eval_shape(lambda: _step_carry(0))


def _largest_array_file(step_dir):
    files = [os.path.join(root, name) for root, _, names in os.walk(os.path.join(step_dir, "carry")) for name in names]
    return max(files, key=os.path.getsize)


def _flip_bytes(path, count=64):
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) // 2)
        chunk = f.read(count)
        f.seek(os.path.getsize(path) // 2)
        f.write(bytes(b ^ 0xFF for b in chunk))


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_damaged_newest_checkpoint_is_refused_and_the_previous_one_restored(tmp_path, damage):
    target = _three_steps(tmp_path)
    victim = _largest_array_file(tmp_path / "3")
    size = os.path.getsize(victim)
    if damage == "flip":
        _flip_bytes(victim)
        assert os.path.getsize(victim) == size  # the same size: only a checksum can tell
    elif damage == "truncate":
        with open(victim, "r+b") as f:
            f.truncate(size // 2)
    else:
        os.remove(victim)
    with pytest.raises(CorruptCheckpoint, match=r"checkpoint 3 in .*: "):
        restore_checkpoint(tmp_path, 3, target)
    messages = []
    carry, metadata, step = restore_newest_valid(tmp_path, target, report=messages.append)
    assert step == 2 and metadata == {"step": 2} and int(carry["counter"]) == 2
    assert_bit_identical(carry, _step_carry(2))
    assert len(messages) == 1 and "checkpoint 3" in messages[0] and "\n" not in messages[0]
    assert all_steps(tmp_path) == [1, 2] and os.path.isdir(tmp_path / "corrupt" / "3")
    # The run continues: the next save (step 3 again) is not blocked by the moved one.
    save_checkpoint(tmp_path, 3, _step_carry(3), {"step": 3}, keep=3)
    assert all_steps(tmp_path) == [1, 2, 3]


def test_every_checkpoint_damaged_is_a_clear_error(tmp_path):
    target = _three_steps(tmp_path)
    for step in (1, 2, 3):
        _flip_bytes(_largest_array_file(tmp_path / str(step)))
    with pytest.raises(CorruptCheckpoint, match="every checkpoint in .* failed its checks"):
        restore_newest_valid(tmp_path, target, report=lambda message: None)


def test_retention_never_deletes_the_protected_step(tmp_path):
    carry = {"x": jnp.zeros((3,))}
    for step in range(1, 6):
        save_checkpoint(tmp_path, step, carry, {}, keep=2, protect=1)
    assert all_steps(tmp_path) == [1, 4, 5]


def test_another_configuration_is_not_mistaken_for_corruption(tmp_path):
    _three_steps(tmp_path)
    wrong = jax.eval_shape(lambda: {"counter": jnp.int32(0), "buffer": jnp.zeros((7,), jnp.uint8),
                                    "weights": jnp.zeros((4096,), jnp.float32)})
    with pytest.raises(ValueError, match=r"leaf \['buffer'\]: checkpoint has shape") as raised:
        restore_newest_valid(tmp_path, wrong, report=lambda message: None)
    assert not isinstance(raised.value, CorruptCheckpoint) and all_steps(tmp_path) == [1, 2, 3]
