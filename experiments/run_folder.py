"""What keeps a run folder consistent when the job is killed: one writer at a time, rows
written whole, and signals that wait for a checkpoint to be complete.

    lock = RunLock.acquire(out)        out/.lock holds {pid, host, started}; a second writer
                                       is refused, a stale lock (its process is gone) taken over
    append_rows(path, rows)            one os.write per row, on an O_APPEND descriptor, fsynced
    read_rows(path, report)            a torn last line (a kill mid-write) is dropped and said
                                       so; any other bad line raises naming the file and line
    with StopSignals() as stop:        SIGINT and SIGTERM raise `Stopped` at the next safe point;
        with stop.deferred(): ...      inside, they wait until the block (a checkpoint) is done
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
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
    def acquire(cls, folder: str, report=print) -> "RunLock":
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


def write_rows(path: str, rows: list[dict]) -> None:
    """Replace a JSON-lines file atomically (a temporary file, fsync, rename)."""
    temporary = f"{path}.tmp"
    with open(temporary, "w") as f:
        f.write("".join(json.dumps(row) + "\n" for row in rows))
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


class Stopped(Exception):
    """SIGINT or SIGTERM arrived; `exit_status` is the conventional 128 + signal number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.exit_status = 128 + signum


class StopSignals:
    """Turn SIGINT / SIGTERM into `Stopped`, deferred while a `deferred()` block runs."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self._deferring = False
        self._pending: int | None = None
        self._previous = {}

    def _handle(self, signum, frame):
        if self._deferring:
            self._pending = self._pending or signum
            return
        raise Stopped(signum)

    def __enter__(self) -> "StopSignals":
        for signum in self.SIGNALS:
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    @contextlib.contextmanager
    def deferred(self):
        """Signals arriving inside wait until the block ends, then raise `Stopped`."""
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
        if self._pending is not None:
            signum, self._pending = self._pending, None
            raise Stopped(signum)

    @property
    def pending(self) -> int | None:
        return self._pending
