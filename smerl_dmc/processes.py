"""Child processes that die with their parent.

A worker (an evaluation worker, a sweep's trainer) that outlives a killed parent keeps its memory
and goes on computing for nobody; a trainer would even go on writing into a run directory. Two
mechanisms end it when its parent ends, SIGKILL of the parent included:

- Linux ``prctl(PR_SET_PDEATHSIG, sig)``: the kernel sends ``sig`` to this process when the
  thread that started it ends (it survives ``exec``, so ``launchers.with_parent`` sets it and then
  execs the program);
- a watchdog thread that polls ``os.getppid()`` and ends the process once its parent changed
  (the process was re-parented: its parent is gone), for systems without ``prctl``.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Asks the kernel to send ``sig`` to this process when its parent ends (Linux only);
    whether it could."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(int(sig)), ctypes.c_ulong(0),
                          ctypes.c_ulong(0), ctypes.c_ulong(0)) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent_pid: int, interval: float) -> None:
    while True:
        time.sleep(interval)
        if os.getppid() != parent_pid:
            os._exit(1)  # the parent is gone: nobody reads this process's results


def die_with_parent(parent_pid: int, *, sig: int = signal.SIGKILL, watchdog: bool = True,
                    interval: float = 0.5) -> None:
    """Makes this process end when ``parent_pid`` (its parent) ends: the parent-death signal,
    and (``watchdog``) a daemon thread polling ``os.getppid()`` every ``interval`` seconds. A
    parent that is already gone ends this process at once."""
    set_parent_death_signal(sig)
    if os.getppid() != parent_pid:  # the parent died before the signal was set
        os._exit(1)
    if watchdog:
        threading.Thread(target=_watch, args=(parent_pid, interval), daemon=True,
                         name="die-with-parent").start()
