"""Files of a run directory: atomic writes, and what a killed writer leaves.

Every atomic write in smerl_dmc and the launchers goes through ``atomic_path`` (a writer that
needs a file name, e.g. rerun's) or ``atomic_open`` (a file object): the content is written to
``.<name>.<random>.tmp`` beside its target and renamed over the target, so a reader sees the old
file or the new one, never half of one. ``temp_beside(path)`` creates that file with the
permissions a plain ``open(path, "w")`` would give (``0o666 & ~umask``; ``tempfile.mkstemp``
alone gives 0600 whatever the umask). A writer killed between the two steps leaves the temporary
file behind; ``remove_stale_temps(directory)`` deletes them (the training launcher does so on
start, while it holds the run directory's lock, so no live writer owns one).

``fault_point()`` is where a test may hold a write open: when the environment variable
``SMERL_DMC_FAULT_SLEEP_IN_WRITE`` is set (to seconds), it sleeps that long between writing a
temporary file and renaming it, so that a kill lands inside the write. It is unset in normal use.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterator
from typing import IO

TEMP_SUFFIX = ".tmp"
FAULT_SLEEP_ENV = "SMERL_DMC_FAULT_SLEEP_IN_WRITE"


def current_umask() -> int:
    """The process's umask (read from /proc where possible, so it is never changed meanwhile)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def temp_beside(path: str | os.PathLike) -> tuple[int, str]:
    """``(fd, tmp_path)`` of a new ``.<name>.<random>.tmp`` file in ``path``'s directory, with
    the permissions ``open(path, "w")`` would give under the current umask."""
    path = os.path.abspath(os.fspath(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=TEMP_SUFFIX,
                               dir=os.path.dirname(path))
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


def is_temp_name(name: str) -> bool:
    """Whether ``name`` is a temporary file of ``temp_beside`` (``.<name>.<random>.tmp``)."""
    return name.startswith(".") and name.endswith(TEMP_SUFFIX) and name.count(".") >= 3


def remove_stale_temps(directory: str | os.PathLike) -> list[str]:
    """Deletes the temporary files of interrupted atomic writes in ``directory`` (not below it);
    returns their paths. Call it only while no writer of that directory runs."""
    removed = []
    try:
        names = os.listdir(directory)
    except FileNotFoundError:
        return removed
    for name in sorted(names):
        path = os.path.join(directory, name)
        if is_temp_name(name) and os.path.isfile(path):
            os.unlink(path)
            removed.append(path)
    return removed


def fault_point() -> None:
    """Sleeps ``$SMERL_DMC_FAULT_SLEEP_IN_WRITE`` seconds when it is set (tests only)."""
    value = os.environ.get(FAULT_SLEEP_ENV)
    if value:
        time.sleep(float(value))


class NotADirectory(ValueError):
    """An output directory that cannot exist: it, or a directory above it, is a file."""


def check_output_dir(directory: str | os.PathLike) -> None:
    """Checks, before any work, that files can be written into ``directory`` (created later if
    missing): the directory, or the nearest one above it that exists, must be a directory
    (``NotADirectory`` naming the file in the way), and a file must be creatable in it (a
    temporary file is created and removed at once; an OSError names ``directory``: a read-only
    disk, a missing permission)."""
    directory = os.path.abspath(os.fspath(directory))
    existing = directory
    while not os.path.lexists(existing) and os.path.dirname(existing) != existing:
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        where = "is a file" if existing == directory else f"is under {existing}, a file"
        raise NotADirectory(f"{directory} {where}, not a directory")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write-check.", suffix=TEMP_SUFFIX, dir=existing)
    except OSError as err:
        raise OSError(err.errno, err.strerror, directory) from None
    os.close(fd)
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = False) -> Iterator[str]:
    """Yields the name of a new temporary file beside ``path`` (parent directories are created)
    for the block to write; when the block ends normally the file is renamed over ``path``, when
    it raises the file is removed. ``durable``: fsync the file and, after the rename, its
    directory (a checkpoint survives a power cut). An OSError names ``path``, not the temp."""
    path = os.path.abspath(os.fspath(path))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = temp_beside(path)
    os.close(fd)
    try:
        yield tmp
        if durable:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fault_point()
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.strerror:
            raise OSError(err.errno, err.strerror, path) from None
        raise
    if durable:  # make the rename itself durable
        try:
            dir_fd = os.open(os.path.dirname(path), os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dir_fd)
        except OSError:
            pass
        finally:
            os.close(dir_fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", *, newline: str | None = None,
                durable: bool = False) -> Iterator[IO]:
    """``atomic_path`` with the temporary file open in ``mode`` ("w" or "wb")."""
    with atomic_path(path, durable=durable) as tmp:
        with open(tmp, mode, newline=newline) as f:
            yield f
