"""What keeps a run folder consistent when the job is killed: one writer at a time, rows
written whole, and signals that wait for a checkpoint to be complete.

    lock = RunLock.acquire(out)        out/.lock holds {pid, host, started}; a second writer
                                       is refused, a stale lock (its process is gone) taken over
    append_rows(path, rows)            one os.write per row, on an O_APPEND descriptor, fsynced
    write_rows / write_json            a whole file replaced atomically (temporary file, rename)
    read_rows(path, report)            a torn last line (a kill mid-write) is dropped and said
                                       so; any other bad line raises naming the file and line
    with StopSignals() as stop:        SIGINT / SIGTERM: at start-up the process ends at once with
                                       one line; while training the chunk in flight finishes, is
                                       written and checkpointed, and the run exits 128 + signal
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys
import threading
import time

LOCK_NAME = ".lock"


class RunFolderInUse(SystemExit):
    pass


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunLock:
    """An exclusive lock on a run folder, taken with O_EXCL."""

    def __init__(self, path: str):
        self.path = path

    @classmethod
    def acquire(cls, folder: str, report=print) -> RunLock:
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, LOCK_NAME)
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        for _ in range(2):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = cls._holder(path)
                same_host = holder.get("host") == record["host"]
                pid = holder.get("pid")
                if same_host and isinstance(pid, int) and not _process_alive(pid):
                    report(f"{folder}: took over a stale lock of process {pid} (no longer running)")
                    os.remove(path)
                    continue
                raise RunFolderInUse(
                    f"{folder} is in use by process {pid} on {holder.get('host')} since {holder.get('started')} "
                    f"({path}); wait for it to end, or delete that file if the process is gone") from None
            with os.fdopen(fd, "w") as f:
                json.dump(record, f)
            return cls(path)
        raise RunFolderInUse(f"{folder}: could not take the lock {path}")

    @staticmethod
    def _holder(path: str) -> dict:
        try:
            with open(path) as f:
                return json.load(f)
        except (OSError, ValueError):
            return {}

    def release(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            if self._holder(self.path).get("pid") == os.getpid():
                os.remove(self.path)


def append_rows(path: str, rows: list[dict]) -> None:
    """Append rows to a JSON-lines file, one write per row, then fsync."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for row in rows:
            os.write(fd, (json.dumps(row) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def read_rows(path: str, report=print) -> list[dict]:
    """Rows of a JSON-lines file ([] if absent). A last line without its newline or not
    JSON (a write cut off by a kill) is dropped, with a message; a bad line before the
    last raises ValueError naming the file and the line."""
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        text = f.read()
    lines = text.split("\n")
    complete, last = lines[:-1], lines[-1]  # `last` is "" when the file ends with a newline
    rows = []
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as error:
            if number == len(complete) and not last:
                report(f"{path}: dropped a torn last line {number} ({error.msg}); it was cut off mid-write")
                return rows
            raise ValueError(f"{path}, line {number}: not a JSON row ({error.msg}); the file is damaged") from None
    if last.strip():
        report(f"{path}: dropped a torn last line {len(complete) + 1} (no newline: cut off mid-write)")
    return rows


def write_json(path: str, value) -> None:
    """Replace a JSON file atomically (a temporary file, fsync, rename): a kill leaves the old
    file or the new one, never half of one."""
    temporary = f"{path}.tmp"
    with open(temporary, "w") as f:
        json.dump(value, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def write_rows(path: str, rows: list[dict]) -> None:
    """Replace a JSON-lines file atomically (a temporary file, fsync, rename)."""
    temporary = f"{path}.tmp"
    with open(temporary, "w") as f:
        f.write("".join(json.dumps(row) + "\n" for row in rows))
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


class Stopped(Exception):
    """Raised by the host loop once a stop a signal asked for is done; `exit_status` is the
    conventional 128 + signal number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.exit_status = 128 + signum


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class StopSignals:
    """SIGINT and SIGTERM, handled where a run can keep what it has done.

    A thread of its own reads the signals (`signal.set_wakeup_fd`), so a signal is seen at
    once even while the main thread is inside XLA (a compile, a chunk's program): it says
    what happens and, where that is the mode, ends the process. The Python handler, which
    runs in the main thread, only notes the signal in `requested`, and nothing is ever
    raised inside a call that has taken the carry. Two modes:

    - `at_once(why)` (start-up, the final outputs, `experiments.evaluate`): a signal ends the
      process at once with exit status 128 + signal, after printing `why(name)` (one line)
      and calling `before_exit` (e.g. release the run folder's lock). A compile in flight is
      abandoned; the process never unwinds through XLA's threads.
    - `deferred(activity, kept)` (training): the first signal is noted (`requested`) and
      said so, naming `activity()` (what is in flight); the caller finishes it, writes and
      checkpoints it, and exits. A second signal is said to wait for that; a third ends the
      process at once, printing `kept()` (what is on disk).

        with StopSignals(report) as stop:
            stop.at_once(lambda name: f"stopped by {name} while compiling")
            ...
            stop.deferred(lambda: "chunk 3 is running", lambda: "checkpoint 2 is on disk")
            for chunk in ...:
                ...
                if stop.requested is not None: save, then raise Stopped(stop.requested)
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, report=print, before_exit=None):
        self._report = report
        self.before_exit = before_exit  # called (once) before the process ends at once
        self._lock = threading.Lock()
        self._why = lambda name: f"stopped by {name}"
        self._activity = None  # deferred mode when set: () -> what is in flight
        self._kept = lambda: ""
        self._then = ""
        self.requested: int | None = None  # the first signal in deferred mode (set in the main thread)
        self.received = 0  # signals the watcher saw in deferred mode
        self._previous = {}
        self._previous_wakeup = -1
        self._pipe = None
        self._thread = None

    # -- modes
    def at_once(self, why) -> None:
        """From now on a signal ends the process at once: why(signal name) -> the line said."""
        with self._lock:
            self._why, self._activity = why, None

    def deferred(self, activity, kept, then: str = "its results and a checkpoint are written") -> None:
        """From now on a signal is noted in `requested` (activity() -> what is in flight, and
        `then`, what follows it, for the line said); a third ends the process at once, saying
        kept()."""
        with self._lock:
            self._activity, self._kept, self._then = activity, kept, then

    # -- the watcher
    def _on_signal(self, signum: int) -> None:
        name = signal_name(signum)
        with self._lock:
            if self._activity is None:
                self._exit_now(signum, self._why(name))
            self.received += 1
            if self.received == 1:
                self._report(f"{name}: {self._activity()}; once it is done {self._then} and the process exits "
                             f"with {128 + signum} (a second signal waits for that, a third ends it at once)")
            elif self.received == 2:
                self._report(f"{name} again: still finishing ({self._activity()}); a third signal ends the process "
                             "at once")
            else:
                self._exit_now(signum, f"{name} a third time: ending at once; {self._kept()}")

    def _note(self, signum, frame) -> None:
        """The Python handler (main thread, between two bytecodes): a request to stop, in
        deferred mode (in at_once mode the watcher ends the process)."""
        if self._activity is not None and self.requested is None:
            self.requested = signum

    def _exit_now(self, signum: int, line: str) -> None:
        try:
            self._report(line)
            if self.before_exit is not None:
                self.before_exit()
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            os._exit(128 + signum)

    def _watch(self, read_fd: int) -> None:
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in self.SIGNALS:
                    self._on_signal(signum)

    def __enter__(self) -> StopSignals:
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        self._pipe = (read_fd, write_fd)
        for signum in self.SIGNALS:  # the C handler writes the fd; the Python handler notes the signal
            self._previous[signum] = signal.signal(signum, self._note)
        self._previous_wakeup = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._watch, args=(read_fd,), name="stop-signals", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        signal.set_wakeup_fd(self._previous_wakeup)
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        read_fd, write_fd = self._pipe
        os.close(write_fd)  # the watcher reads end-of-file and returns
        self._thread.join(timeout=5)
        os.close(read_fd)
