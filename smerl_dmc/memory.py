"""How much memory this machine has, and byte counts people can read.

``physical_memory()`` is what a run's memory estimate is compared with (``launchers.runs``
refuses a run that would need more than ``MAX_FRACTION`` of it): the machine's physical memory
(``os.sysconf``, else ``/proc/meminfo``), or the memory limit of this process's cgroup where
that is smaller (a container).
"""

from __future__ import annotations

import os

#: the largest share of physical memory one run may plan to use; the environment variable
#: ``SMERL_DMC_MAX_MEMORY_FRACTION`` (a number > 0) replaces it
MAX_FRACTION = 0.5
FRACTION_ENV = "SMERL_DMC_MAX_MEMORY_FRACTION"

_CGROUP_LIMITS = ("/sys/fs/cgroup/memory.max",                     # cgroup v2
                  "/sys/fs/cgroup/memory/memory.limit_in_bytes")   # cgroup v1


def _sysconf_memory() -> int | None:
    try:
        pages, size = os.sysconf("SC_PHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return pages * size if pages > 0 and size > 0 else None


def _meminfo_memory(path: str = "/proc/meminfo") -> int | None:
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_limit() -> int | None:
    for path in _CGROUP_LIMITS:
        try:
            with open(path) as f:
                text = f.read().strip()
        except OSError:
            continue
        if text.isdigit():
            return int(text)  # ("max": no limit)
    return None


def physical_memory() -> int | None:
    """Bytes of memory this process can have: physical memory, or its cgroup's limit where
    smaller; None where neither can be read."""
    total = _sysconf_memory() or _meminfo_memory()
    limit = _cgroup_limit()
    if total is None:
        return limit
    return min(total, limit) if limit else total


def max_fraction() -> float:
    """``MAX_FRACTION``, or the number ``$SMERL_DMC_MAX_MEMORY_FRACTION`` gives
    (ValueError for one that is not a number > 0)."""
    text = os.environ.get(FRACTION_ENV)
    if not text:
        return MAX_FRACTION
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise ValueError(f"${FRACTION_ENV}={text!r} is not a number > 0")
    return value


def format_bytes(n: float) -> str:
    """``1536`` -> ``1.5 KiB``; binary units, one decimal."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"
