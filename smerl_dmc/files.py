"""Files of a run directory: temporary files for atomic writes, and what a killed writer leaves.

Every atomic write in smerl_dmc and the launchers writes ``.<name>.<random>.tmp`` beside its
target and renames it over the target. ``temp_beside(path)`` creates that file with the
permissions a plain ``open(path, "w")`` would give (``0o666 & ~umask``; ``tempfile.mkstemp``
alone gives 0600 whatever the umask). A writer killed between the two steps leaves the temporary
file behind; ``remove_stale_temps(directory)`` deletes them (the training launcher does so on
start, while it holds the run directory's lock, so no live writer owns one).

``fault_point()`` is where a test may hold a write open: when the environment variable
``SMERL_DMC_FAULT_SLEEP_IN_WRITE`` is set (to seconds), it sleeps that long between writing a
temporary file and renaming it, so that a kill lands inside the write. It is unset in normal use.
"""

from __future__ import annotations

import os
import tempfile
import time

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
