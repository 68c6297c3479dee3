"""A run folder survives what a long job meets: damaged checkpoints, a second writer, SIGTERM
(also during a checkpoint write) and a torn metrics line; an interrupted and resumed run
ends with the same metrics as an uninterrupted one, bit for bit.

The runs are the point-mass quick preset cut to 4 chunks of 1,000 env steps, 1 seed per alpha,
a checkpoint after every chunk.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from experiments import pointmass, run_folder

ARGS = ["--preset", "quick", "--seeds", "1", "--alpha", "-0.5", "0", "--env-steps", "4000", "--checkpoint-every", "1"]


def rows_of(folder):
    with open(os.path.join(folder, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run."""
    folder = str(tmp_path_factory.mktemp("reference") / "run")
    pointmass.main(ARGS + ["--out", folder])
    return folder


@pytest.fixture(scope="module")
def after_two_chunks(tmp_path_factory):
    """A run stopped (SIGTERM, from inside) right after its second chunk's checkpoint."""
    folder = str(tmp_path_factory.mktemp("stopped") / "run")
    from experiments import host_loop

    real_save = host_loop.checkpoint.save_checkpoint

    def save_then_stop(directory, step, *args, **kwargs):
        real_save(directory, step, *args, **kwargs)
        if step == 2 and os.path.basename(str(directory)) == "checkpoints":  # not the export of chunk 2
            os.kill(os.getpid(), signal.SIGTERM)

    host_loop.checkpoint.save_checkpoint = save_then_stop
    try:
        with pytest.raises(SystemExit) as stopped:
            pointmass.main(ARGS + ["--out", folder])
    finally:
        host_loop.checkpoint.save_checkpoint = real_save
    assert stopped.value.code == 128 + signal.SIGTERM
    return folder


def copy_of(folder, tmp_path):
    target = str(tmp_path / "run")
    shutil.copytree(folder, target)
    return target


@pytest.mark.slow
def test_sigterm_during_a_checkpoint_write_finishes_it_and_the_resumed_run_matches(after_two_chunks, reference,
                                                                                   tmp_path, capsys):
    folder = copy_of(after_two_chunks, tmp_path)
    from skewfit_jax import checkpoint

    # The signal came in the middle of saving checkpoint 2: it was completed first, and the
    # run stopped there with nothing more written.
    assert checkpoint.all_steps(os.path.join(folder, "checkpoints")) == [1, 2]
    assert max(row["chunk"] for row in rows_of(folder)) == 2
    assert not os.path.exists(os.path.join(folder, run_folder.LOCK_NAME))  # released on exit
    pointmass.main(["--resume", folder])
    assert rows_of(folder) == rows_of(reference)


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["flip", "delete"])
def test_a_damaged_newest_checkpoint_falls_back_and_the_run_still_matches(after_two_chunks, reference, tmp_path,
                                                                          capsys, damage):
    folder = copy_of(after_two_chunks, tmp_path)
    step_dir = os.path.join(folder, "checkpoints", "2", "carry")
    files = [os.path.join(root, name) for root, _, names in os.walk(step_dir) for name in names]
    victim = max(files, key=os.path.getsize)
    if damage == "flip":
        with open(victim, "r+b") as f:
            f.seek(os.path.getsize(victim) // 2)
            chunk = f.read(64)
            f.seek(os.path.getsize(victim) // 2)
            f.write(bytes(b ^ 0xFF for b in chunk))
    else:
        os.remove(victim)
    capsys.readouterr()
    pointmass.main(["--resume", folder])
    printed = capsys.readouterr().out
    assert "checkpoint 2 in" in printed and "trying the previous one" in printed
    assert "resumed from" in printed and "checkpoints/1: 1/4 chunks done" in printed
    assert rows_of(folder) == rows_of(reference)
    assert os.path.isdir(os.path.join(folder, "checkpoints", "corrupt", "2"))


@pytest.mark.slow
def test_a_torn_last_metrics_line_is_dropped_on_resume(after_two_chunks, reference, tmp_path, capsys):
    folder = copy_of(after_two_chunks, tmp_path)
    with open(os.path.join(folder, "metrics.jsonl"), "a") as f:
        f.write('{"chunk": 3, "env_steps": 30')  # a kill in the middle of a write
    capsys.readouterr()
    pointmass.main(["--resume", folder])
    assert "dropped a torn last line" in capsys.readouterr().out
    assert rows_of(folder) == rows_of(reference)


def test_a_damaged_metrics_line_before_the_last_is_a_clear_error(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"chunk": 0}\nnot json\n{"chunk": 1}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl, line 2: not a JSON row"):
        run_folder.read_rows(str(path))


@pytest.mark.slow
def test_a_second_writer_is_refused_and_a_stale_lock_taken_over(after_two_chunks, tmp_path, capsys):
    folder = copy_of(after_two_chunks, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = os.path.join(folder, run_folder.LOCK_NAME)
        import socket

        with open(lock, "w") as f:
            json.dump({"pid": holder.pid, "host": socket.gethostname(), "started": "then"}, f)
        with pytest.raises(SystemExit, match=rf"in use by process {holder.pid} on .* since then"):
            pointmass.main(["--resume", folder])
        assert max(row["chunk"] for row in rows_of(folder)) == 2  # nothing was touched
    finally:
        holder.kill()
        holder.wait()
    # The holder is gone: its lock is stale and the next writer takes it over.
    capsys.readouterr()
    pointmass.main(["--resume", folder])
    assert f"took over a stale lock of process {holder.pid}" in capsys.readouterr().out


@pytest.mark.slow
def test_sigterm_mid_run_saves_and_exits_143(reference, tmp_path):
    folder = str(tmp_path / "run")
    process = subprocess.Popen([sys.executable, "-m", "experiments.pointmass", *ARGS, "--out", folder],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    deadline = time.time() + 600
    for line in process.stdout:
        lines.append(line)
        if "chunk 1/4" in line or time.time() > deadline:
            break
    process.send_signal(signal.SIGTERM)
    output = "".join(lines) + process.communicate(timeout=300)[0]
    assert process.returncode == 128 + signal.SIGTERM, output[-2000:]
    assert "stopped by SIGTERM" in output and "continue with --resume" in output
    assert "Traceback" not in output
    pointmass.main(["--resume", folder])
    assert rows_of(folder) == rows_of(reference)


@pytest.mark.slow
def test_sigterm_inside_the_first_chunk_says_there_is_nothing_to_resume(tmp_path, capsys, monkeypatch):
    """The signal lands after the first chunk's program took the carry and before it returned:
    no checkpoint exists yet, and the run says so instead of pointing at one."""
    from experiments import host_loop

    def stopping_runner(spec, train, evaluate):
        def run(carry):
            train(carry)  # donates the carry
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here
        return run

    monkeypatch.setattr(host_loop.learner, "chunk_runner", stopping_runner)
    folder = str(tmp_path / "run")
    with pytest.raises(SystemExit) as stopped:
        pointmass.main(ARGS + ["--out", folder])
    assert stopped.value.code == 128 + signal.SIGTERM
    output = capsys.readouterr().out
    assert "before any checkpoint was written: nothing to resume" in output, output[-2000:]
    assert "(None chunks)" not in output and "continue with --resume" not in output


# ----------------------------------------------------------------------------- units (fast)


def test_run_lock_refuses_a_live_holder_and_takes_over_a_dead_ones(tmp_path):
    first = run_folder.RunLock.acquire(str(tmp_path), report=lambda message: None)
    with pytest.raises(SystemExit, match=rf"in use by process {os.getpid()} on "):
        run_folder.RunLock.acquire(str(tmp_path), report=lambda message: None)
    first.release()
    assert not (tmp_path / run_folder.LOCK_NAME).exists()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    import socket

    (tmp_path / run_folder.LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    messages = []
    run_folder.RunLock.acquire(str(tmp_path), report=messages.append).release()
    assert messages == [f"{tmp_path}: took over a stale lock of process {dead.pid} (no longer running)"]


def test_a_signal_inside_a_deferred_block_waits_for_its_end():
    finished = []
    with run_folder.StopSignals() as stop:
        with pytest.raises(run_folder.Stopped) as stopped:
            with stop.deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                finished.append(True)  # the block ran to its end
        assert finished == [True] and stopped.value.exit_status == 143
        with pytest.raises(run_folder.Stopped):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_rows_are_appended_whole_and_a_torn_last_line_is_dropped(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    run_folder.append_rows(path, [{"chunk": 0}, {"chunk": 1}])
    with open(path, "a") as f:
        f.write('{"chunk": 2, "env')
    messages = []
    assert run_folder.read_rows(path, report=messages.append) == [{"chunk": 0}, {"chunk": 1}]
    assert len(messages) == 1 and "torn last line 3" in messages[0]
