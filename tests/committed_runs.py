"""Helpers shared by the tests that evaluate a committed run: its path and a copy of the files
evaluation needs (never the committed directory itself, which a test must not write into)."""

import os
import shutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: SMERL seed 0 of the nav2d paper-budget runs
NAV2D_SMERL = os.path.join(ROOT, "results", "nav2d_paper", "smerl-s0")


def copy_run(tmp_path, committed: str = NAV2D_SMERL) -> str:
    """A copy of ``committed``'s config, final, code and policy in ``tmp_path/<its name>``."""
    wd = tmp_path / os.path.basename(committed)
    for name in ("config.json", "final.json", "code.json", "checkpoints/policy.pt"):
        os.makedirs(os.path.dirname(wd / name), exist_ok=True)
        shutil.copy(os.path.join(committed, name), wd / name)
    return str(wd)
