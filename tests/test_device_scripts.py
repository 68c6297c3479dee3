"""The GPU session scripts in docs/bench/device, run here on CPU with a stand-in program.

queue.sh / run_queue.sh / watch.sh / collect.sh drive every device session (one detached queue
started in the first call, collected by later calls); a mistake in them costs device time that
cannot be had back, so their contract is tested here: programs run one after another, a failing
one does not stop the queue, names are not queued twice, each finished program is packed with its
outputs and exit status, and one still running at the end of a window is packed as `_partial`.
pack_cache.sh / setup.sh carry the compilation cache to a later session's machine, where it hits.
"""

import io
import os
import re
import shutil
import subprocess
import sys
import tarfile
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

STAND_IN_PROGRAM = textwrap.dedent(
    """
    import argparse, json, pathlib, sys, time
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=0.0)
    parser.add_argument("--fail", action="store_true")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True)
    for step in range(3):
        print(f"[stand_in] step {step}", flush=True)
        time.sleep(args.seconds / 3)
    if args.fail:
        sys.exit("stand_in: failing on purpose")
    (out / "summary.json").write_text(json.dumps({"steps": 3}))
    """
)


@pytest.fixture()
def device_tree(tmp_path):
    """A copy of the scripts in an empty 'repository root', with `python3` this interpreter."""
    shutil.copytree(REPO / "docs/bench/device", tmp_path / "docs/bench/device")
    (tmp_path / "stand_in.py").write_text(STAND_IN_PROGRAM)
    (tmp_path / "site/mujoco").mkdir(parents=True)  # marks the wheels as installed
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin/python3").symlink_to(sys.executable)
    (tmp_path / "out").mkdir()
    env = dict(os.environ, PATH=f"{tmp_path / 'bin'}:{os.environ['PATH']}", OUT=str(tmp_path / "out"),
               SKEWFIT_DEVICE_SITE=str(tmp_path / "site"), WATCH_POLL_S="1")
    return tmp_path, env


def _bash(root, env, *args, timeout=60):
    result = subprocess.run(["bash", *args], cwd=root, env=env, capture_output=True, text=True,
                            timeout=timeout)
    return result.returncode, result.stdout + result.stderr


def _empty(directory):
    """Delete the files in `directory` (the next call's fresh $OUT)."""
    for name in os.listdir(directory):
        os.remove(directory / name)


def _members(tarball):
    with tarfile.open(tarball) as tar:
        return set(tar.getnames())


def test_queue_runs_in_order_survives_a_failure_and_packs_each(device_tree):
    root, env = device_tree
    rc, text = _bash(root, env, "docs/bench/device/queue.sh", "first stand_in --seconds 1",
                     "broken stand_in --fail", "second stand_in")
    assert rc == 0, text
    rc, text = _bash(root, env, "docs/bench/device/queue.sh", "first stand_in")
    assert "first already queued or run: skipped" in text
    rc, text = _bash(root, env, "docs/bench/device/watch.sh", "30", "first", "broken", "second", "typo")
    assert "typo: never queued" in text
    runs = root / "runs"
    assert [(runs / f"{n}.exit").read_text().strip() for n in ("first", "broken", "second")] == ["0", "1", "0"]
    starts = [int((runs / f"{n}.start").read_text()) for n in ("first", "broken", "second")]
    assert starts == sorted(starts) and starts[1] >= (runs / "first.exit").stat().st_mtime // 1
    assert "failing on purpose" in (runs / "broken.log").read_text()
    out = root / "out"
    first = _members(out / "first.tar.gz")
    assert {"runs/first/summary.json", "runs/first.log", "runs/first.exit", "runs/queue.log"} <= first
    assert "runs/broken.exit" in _members(out / "broken.tar.gz")
    assert "runs/second/summary.json" in _members(out / "second.tar.gz")
    assert not (out / "typo.tar.gz").exists()
    queue_log = (runs / "queue.log").read_text()
    assert queue_log.index("end first: exit 0") < queue_log.index("start broken")
    assert "end broken: exit 1" in queue_log


def test_watch_packs_a_running_program_as_partial_at_the_end_of_its_window(device_tree):
    root, env = device_tree
    rc, text = _bash(root, env, "docs/bench/device/queue.sh", "slow stand_in --seconds 6", "after stand_in")
    assert rc == 0, text
    slow_log = root / "runs/slow.log"
    deadline = time.monotonic() + 30
    while not (slow_log.exists() and "[stand_in] step" in slow_log.read_text()):
        assert time.monotonic() < deadline, "the queued program never started"
        time.sleep(0.1)
    rc, text = _bash(root, env, "docs/bench/device/watch.sh", "1", "slow", "after")
    assert "slow: [stand_in] step" in text and "after: (queued)" in text
    assert "after: still queued, nothing to pack" in text
    assert "runs/slow.log" in _members(root / "out/slow_partial.tar.gz")
    assert not (root / "runs/slow.exit").exists()  # the window ended before the program
    rc, text = _bash(root, env, "docs/bench/device/watch.sh", "30", "slow", "after")
    assert (root / "runs/after.exit").read_text().strip() == "0"
    assert "runs/slow/summary.json" in _members(root / "out/slow.tar.gz")


CACHE_USER_PROGRAM = textwrap.dedent(
    """
    import os, jax, jax.numpy as jnp
    jax.config.update("jax_compilation_cache_dir", os.environ["SKEWFIT_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_log_compiles", True)  # cache hits are then logged as warnings
    print(jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)(jnp.arange(3.0)))
    """
)


def test_a_packed_compilation_cache_seeds_a_later_machine_and_hits(device_tree):
    root, env = device_tree  # sys.executable, not bin/python3: the program needs this venv's jax
    (root / "cache_user.py").write_text(CACHE_USER_PROGRAM)
    cache = root / "machine_tmp/skewfit_jax_cache"  # JAX's keys depend on this path: same on every machine
    env = dict(env, SKEWFIT_JAX_CACHE=str(cache))
    use_cache = f"source docs/bench/device/setup.sh && {sys.executable} cache_user.py"
    rc, text = _bash(root, env, "-c", use_cache)
    assert rc == 0, text
    assert "Persistent compilation cache hit" not in text and "seeded" not in text
    rc, text = _bash(root, env, "docs/bench/device/pack_cache.sh")
    assert rc == 0 and "bytes in $OUT/xla_cache.tar.gz" in text, text
    packed = _members(root / "out/xla_cache.tar.gz")
    assert any(name.endswith("-cache") for name in packed)

    shutil.rmtree(cache)  # a later session's fresh machine
    (root / ".xla_cache").mkdir()  # what that session extracts here and carries
    with tarfile.open(root / "out/xla_cache.tar.gz") as tar:
        tar.extractall(root / ".xla_cache")
    rc, text = _bash(root, env, "-c", use_cache)
    assert rc == 0, text
    assert re.search(r"compilation cache seeded from \.xla_cache: [1-9][0-9]* entries", text), text
    assert "Persistent compilation cache hit" in text
    rc, text = _bash(root, env, "-c", "source docs/bench/device/setup.sh")
    assert "seeded" not in text  # once per machine
    rc, text = _bash(root, env, "docs/bench/device/pack_cache.sh")
    packed_again = _members(root / "out/xla_cache.tar.gz")
    assert not any(name.endswith(".seeded") for name in packed_again)

    whole = (root / "out/xla_cache.tar.gz").read_bytes()
    _empty(root / "out")
    limit = len(whole) * 2 // 3  # a pack one and a half times a returned file's limit: two parts
    rc, text = _bash(root, dict(env, PACK_CACHE_LIMIT_BYTES=str(limit)), "docs/bench/device/pack_cache.sh")
    assert rc == 0 and "in 2 parts" in text, text
    assert sorted(os.listdir(root / "out")) == ["xla_cache.tar.gz.part0", "xla_cache.tar.gz.part1"]
    parts = [(root / "out" / f"xla_cache.tar.gz.part{i}").read_bytes() for i in range(2)]
    assert all(len(part) <= limit for part in parts)
    with tarfile.open(fileobj=io.BytesIO(b"".join(parts))) as tar:  # the parts rebuild the pack
        assert sorted(tar.getnames()) == sorted(packed_again)
    _empty(root / "out")
    rc, text = _bash(root, dict(env, PACK_CACHE_LIMIT_BYTES="10"), "docs/bench/device/pack_cache.sh")
    assert rc == 1 and "over 2, not kept" in text, text
    assert os.listdir(root / "out") == []
