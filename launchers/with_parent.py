"""``python -m launchers.with_parent PARENT_PID PROGRAM ARGS...``: runs PROGRAM so that it dies
with its parent (the sweep, or the Ray worker) on Linux: no orphaned trainer keeps writing into a
run directory after the process that started it was killed (``PR_SET_PDEATHSIG``, then exec;
``smerl_dmc.processes``)."""

import os
import signal
import sys

from smerl_dmc import processes

if __name__ == "__main__":
    processes.set_parent_death_signal(signal.SIGTERM)  # (kept across the exec below)
    if os.getppid() != int(sys.argv[1]):  # the parent died before the prctl
        sys.exit(143)
    os.execv(sys.argv[2], sys.argv[2:])
