"""A run folder survives what a long job meets: damaged checkpoints, a second writer, SIGINT
and SIGTERM (while a chunk's program runs, while compiling, repeated during a checkpoint
write) and a torn metrics line; an interrupted and resumed run ends with the same metrics as
an uninterrupted one.

The runs are the point-mass quick preset cut to 4 chunks of 1,000 env steps (6 for the
signal sent while a chunk runs), 1 seed per alpha.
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

from experiments import pointmass
from experiments.runner import run_folder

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
    from experiments.runner import host_loop

    real_save = host_loop.checkpoint.save_checkpoint

    def save_then_stop(directory, step, *args, **kwargs):
        if step == 2 and os.path.basename(str(directory)) == "checkpoints":  # not the export of chunk 2
            os.kill(os.getpid(), signal.SIGTERM)  # two signals while checkpoint 2 is being written
            os.kill(os.getpid(), signal.SIGTERM)
        real_save(directory, step, *args, **kwargs)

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
def test_two_sigterms_during_a_checkpoint_write_finish_it_and_the_resumed_run_matches(after_two_chunks, reference,
                                                                                      tmp_path, capsys):
    folder = copy_of(after_two_chunks, tmp_path)
    from skewfit_jax import checkpoint

    # Two signals came in while checkpoint 2 was being written: it was completed first, and
    # the run stopped there with nothing more written.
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


def start(args, env=None):
    """`python -m experiments.pointmass ARGS` as a user starts it, its output line by line."""
    return subprocess.Popen([sys.executable, "-m", "experiments.pointmass", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)


def read_until(process, text, lines, timeout=600):
    """Read the process's lines into `lines` until one contains `text`."""
    deadline = time.time() + timeout
    for line in process.stdout:
        lines.append(line)
        if text in line or time.time() > deadline:
            return
    raise AssertionError(f"the run ended before printing {text!r}:\n" + "".join(lines)[-3000:])


SIGNAL_ARGS = ["--preset", "quick", "--seeds", "1", "--alpha", "-0.5", "0", "--env-steps", "6000",
               "--checkpoint-every", "100"]  # no periodic checkpoint


def assert_rows_match(got, expected, evaluation_tolerance):
    """Row for row: the same keys, the training metrics and clocks bit for bit, the evaluation
    metrics bit for bit or (evaluation_tolerance) to that absolute difference."""
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert a.keys() == b.keys()
        for key in a:
            evaluation = key.startswith("final_") or key.startswith("buffer_")
            if evaluation and evaluation_tolerance and a[key] is not None:
                assert abs(a[key] - b[key]) <= evaluation_tolerance, (key, a, b)
            else:
                assert a[key] == b[key], (key, a, b)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_a_chunk_runs_saves_that_chunk_and_the_resumed_run_matches(tmp_path, signum):
    """The signal lands while chunk 3's program runs (sent just after chunk 2 is reported; the
    run says which chunk ran): that chunk finishes, is written and checkpointed, the run exits
    128 + signal, and --resume ends with the uninterrupted run's rows, bit for bit."""
    args = SIGNAL_ARGS
    reference = str(tmp_path / "reference")
    pointmass.main(args + ["--out", reference])
    folder = str(tmp_path / "run")
    process = start(args + ["--out", folder])
    lines = []
    read_until(process, "chunk 2/6", lines)
    time.sleep(0.3)  # past the end of that chunk's host work, into the next chunk's program (a second)
    process.send_signal(signum)
    output = "".join(lines) + process.communicate(timeout=600)[0]
    name = signal.Signals(signum).name
    assert process.returncode == 128 + signum, output[-3000:]
    assert "Traceback" not in output, output[-3000:]
    running = [line for line in output.splitlines() if f"] {name}: chunk " in line]
    assert len(running) == 1 and "is running" in running[0], output[-3000:]
    stopped_after = int(running[0].split(f"{name}: chunk ")[1].split("/")[0])
    assert stopped_after == 3
    assert f"stopped by {name}: saved the carry after {stopped_after} chunks" in output, output[-3000:]
    from skewfit_jax import checkpoint

    assert checkpoint.all_steps(os.path.join(folder, "checkpoints")) == [stopped_after]
    assert max(row["chunk"] for row in rows_of(folder)) == stopped_after
    assert not os.path.exists(os.path.join(folder, run_folder.LOCK_NAME))
    pointmass.main(["--resume", folder])
    assert_rows_match(rows_of(folder), rows_of(reference), 0.0)


@pytest.mark.slow
def test_a_signal_while_compiling_exits_at_once_with_one_line(tmp_path):
    env = dict(os.environ, SKEWFIT_JAX_CACHE=str(tmp_path / "cache"))  # a cold cache: the compile takes seconds
    folder = str(tmp_path / "run")
    process = start(ARGS + ["--out", folder], env=env)
    lines = []
    read_until(process, "replay buffer:", lines)  # the next steps: initialise the runs, compile
    process.send_signal(signal.SIGTERM)
    output = "".join(lines) + process.communicate(timeout=120)[0]
    assert process.returncode == 128 + signal.SIGTERM, output  # not a crash (-11 / 139)
    said = [line for line in output.splitlines() if "stopped by SIGTERM" in line]
    assert len(said) == 1 and "nothing was trained and no checkpoint written: start the run again" in said[0], output
    assert "Traceback" not in output and "compiled in" not in output, output
    assert not os.path.exists(os.path.join(folder, run_folder.LOCK_NAME))
    with pytest.raises(SystemExit, match=r"no checkpoint in .*checkpoints"):
        pointmass.main(["--resume", folder])


@pytest.mark.slow
def test_a_third_signal_ends_the_run_at_once_and_the_newest_checkpoint_resumes(reference, tmp_path):
    folder = str(tmp_path / "run")
    process = start(ARGS + ["--out", folder])
    lines = []
    read_until(process, "chunk 2/4", lines)  # its checkpoint follows; then chunk 3 runs
    from skewfit_jax import checkpoint

    wait_for(lambda: 2 in checkpoint.all_steps(os.path.join(folder, "checkpoints")), 60)
    time.sleep(0.2)  # chunk 3 runs now (about a second)
    process.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    output = "".join(lines) + process.communicate(timeout=300)[0]
    assert process.returncode == 128 + signal.SIGTERM, output[-3000:]
    assert "SIGTERM again: still finishing" in output, output[-3000:]
    assert "SIGTERM a third time: ending at once; the newest complete checkpoint (after 2 chunks)" in output
    assert "Traceback" not in output
    assert not os.path.exists(os.path.join(folder, run_folder.LOCK_NAME))
    pointmass.main(["--resume", folder])
    assert rows_of(folder) == rows_of(reference)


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


def wait_for(condition, seconds=5.0):
    deadline = time.time() + seconds
    while not condition() and time.time() < deadline:
        time.sleep(0.01)


def test_signals_while_deferred_are_noted_and_said_never_raised():
    said = []
    # The handlers before (a pytest-xdist worker ignores SIGINT): put back on leaving.
    before = {signum: signal.getsignal(signum) for signum in (signal.SIGTERM, signal.SIGINT)}
    with run_folder.StopSignals(report=said.append) as stop:
        stop.deferred(lambda: "chunk 3/9 is running", lambda: "checkpoint 2 is on disk")
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested == signal.SIGTERM  # noted before the next line, in this thread
        os.kill(os.getpid(), signal.SIGINT)
        wait_for(lambda: len(said) == 2)
        assert stop.requested == signal.SIGTERM  # the first one is the request
    assert said[0].startswith("SIGTERM: chunk 3/9 is running; once it is done its results and a checkpoint are "
                              "written and the process exits with 143")
    assert said[1].startswith("SIGINT again: still finishing (chunk 3/9 is running)")
    assert {signum: signal.getsignal(signum) for signum in before} == before


STOP_SCRIPT = """
import os, signal, sys, time
from experiments.runner.run_folder import StopSignals
with StopSignals(report=lambda line: print(line, flush=True), before_exit=lambda: print("released", flush=True)) as stop:
    if sys.argv[1] == "at_once":
        stop.at_once(lambda name: f"stopped by {name} while compiling")
    else:
        stop.deferred(lambda: "chunk 1/2 is running", lambda: "nothing on disk")
    print("ready", flush=True)
    time.sleep(30)  # stands for a call into XLA that does not return
print("not reached", flush=True)
"""


@pytest.mark.parametrize("mode, signals, said", [
    ("at_once", 1, ["stopped by SIGTERM while compiling"]),
    ("deferred", 3, ["SIGTERM: chunk 1/2 is running", "SIGTERM again", "SIGTERM a third time: ending at once; nothing "
                                                                        "on disk"])])
def test_at_once_and_the_third_signal_end_the_process_with_128_plus_the_signal(mode, signals, said):
    process = subprocess.Popen([sys.executable, "-c", STOP_SCRIPT, mode], stdout=subprocess.PIPE, text=True,
                               cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert process.stdout.readline().strip() == "ready"
    started = time.time()
    for _ in range(signals):
        process.send_signal(signal.SIGTERM)
        time.sleep(0.1)
    output = process.communicate(timeout=20)[0]
    assert process.returncode == 128 + signal.SIGTERM and time.time() - started < 10, output
    lines = output.splitlines()
    assert [line for line in lines if line != "released"] == [line for line in lines if line != "released"][:len(said)]
    assert all(line.startswith(prefix) for line, prefix in zip([x for x in lines if x != "released"], said)), lines
    assert lines[-1] == "released" and "not reached" not in output


def test_rows_are_appended_whole_and_a_torn_last_line_is_dropped(tmp_path):
    path = str(tmp_path / "metrics.jsonl")
    run_folder.append_rows(path, [{"chunk": 0}, {"chunk": 1}])
    with open(path, "a") as f:
        f.write('{"chunk": 2, "env')
    messages = []
    assert run_folder.read_rows(path, report=messages.append) == [{"chunk": 0}, {"chunk": 1}]
    assert len(messages) == 1 and "torn last line 3" in messages[0]
