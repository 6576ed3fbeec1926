"""Directory locks: one process at a time writes a run directory, a sweep root or a report.

A lock is an exclusive ``flock`` on a file in the directory (``DirLock``), held while the
block runs. The kernel releases it on any exit of its holder, SIGKILL and crashes included, so a
lock is never stuck. While held, the file names the holder (``<pid> <host>``); a clean release
empties it. A free lock whose file still names a process was therefore left by one that did not
release it, and the next holder takes it over with a note that says what is true of that pid
(``holder_state``):

- ``not running``: no such process (or a zombie: it ended, its parent has not reaped it): it
  was killed or crashed;
- ``still running``: a live process with that pid does not hold the lock (the lock file was
  copied along with its directory, or the pid was reused after the holder ended);
- on another host: this machine cannot see that process.

A lock held by a live process refuses the second one in one line naming that pid
(``common.UserError``, exit 2)."""

from __future__ import annotations

import os
import socket
import sys

from launchers import common

NOT_RUNNING, RUNNING, ELSEWHERE = "not running", "still running", "on another host"


def holder_state(pid: str, host: str | None = None) -> str:
    """What is true of the process ``pid`` (as a lock file names it, on ``host``) now:
    ``NOT_RUNNING``, ``RUNNING`` or ``ELSEWHERE`` (another host than this one)."""
    if host and host != socket.gethostname():
        return ELSEWHERE
    try:
        number = int(pid)
    except ValueError:
        return NOT_RUNNING
    if number <= 0:
        return NOT_RUNNING
    try:
        os.kill(number, 0)
    except ProcessLookupError:
        return NOT_RUNNING
    except PermissionError:  # another user's live process
        return RUNNING
    try:  # a zombie has ended: only its exit status waits for its parent
        with open(f"/proc/{number}/stat") as f:
            if f.read().rsplit(")", 1)[-1].split()[:1] == ["Z"]:
                return NOT_RUNNING
    except OSError:
        pass
    return RUNNING


def takeover_note(where: str, holder: str, what: str, pid: str, host: str | None) -> str:
    """The note printed when a lock left by ``pid`` (a ``holder``) is taken over."""
    state = holder_state(pid, host)
    if state == NOT_RUNNING:
        why = (f"the previous {holder} (pid {pid}) ended without releasing {what} (killed or "
               f"crashed: pid {pid} is not running)")
    elif state == RUNNING:
        why = (f"the lock file names pid {pid}, which is still running but does not hold the "
               f"lock (the file was copied with the directory, or the pid was reused after "
               f"the {holder} that wrote it ended)")
    else:
        why = (f"the lock file names pid {pid} on host {host}, which this machine cannot see; "
               f"the lock is free, so no {holder} holds {what}")
    return f"note: {where}: {why}; taking it over"


class DirLock:
    """``with DirLock(directory, name, ...):`` holds the exclusive lock ``directory/name``
    (the directory is created). ``busy(pid)``: the UserError text when another live process
    holds it; ``holder`` ("training process") and ``what`` ("the run") word the takeover
    note."""

    def __init__(self, directory: str, name: str, *, holder: str, what: str, busy):
        self.directory = directory
        self.path = os.path.join(directory, name)
        self.holder, self.what, self.busy = holder, what, busy
        self._fd: int | None = None

    @staticmethod
    def _read(fd: int) -> list[str]:
        return os.pread(fd, 512, 0).decode(errors="replace").split()

    def __enter__(self):
        import fcntl

        os.makedirs(self.directory, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._read(fd)
            os.close(fd)
            raise common.UserError(self.busy(holder[0] if holder else "?")) from None
        except BaseException:
            os.close(fd)
            raise
        previous = self._read(fd)
        if previous:
            print(takeover_note(self.directory, self.holder, self.what, previous[0],
                                previous[1] if len(previous) > 1 else None), file=sys.stderr)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)  # a clean release: nothing left to take over
            finally:
                os.close(self._fd)  # releases the flock
                self._fd = None
