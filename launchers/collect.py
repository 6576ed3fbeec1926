"""Copy the small artefacts of finished runs into a results directory (for committing).

    python -m launchers.collect --root=~/runs/cheetah_goal --out=results/cheetah_goal

Per finished run directory (one holding ``final.json``) under ``--root``: ``config.json``,
``final.json``, ``code.json``, ``metrics.csv`` (gzip-compressed to ``metrics.csv.gz``; the report
reads either), ``eval/*.json``, ``checkpoints/policy.pt`` (the trained networks: enough to
evaluate, record or report again without retraining) and ``recordings/*.paths.npz`` (the report's
path figures). Never the training checkpoint ``latest.pt`` (it holds the replay buffer), TensorBoard
events or ``.rrd`` recordings. From the root itself: ``r_sac.json``, ``reproduce.json``,
``sweep.json``, ``logs/`` (but not an unfinished run's logs) and ``report/``. Unfinished runs are
skipped and named. Files are copied only when new or changed, so collecting again as more runs
finish is cheap.
"""

from __future__ import annotations

import filecmp
import glob
import gzip
import io
import os
import shutil
import sys

from absl import flags

from launchers import common
from smerl_dmc import files

FLAGS = flags.FLAGS

RUN_FILES = ("config.json", "final.json", "code.json", "checkpoints/policy.pt")
RUN_GLOBS = ("eval/*.json", "recordings/*.paths.npz")
ROOT_FILES = ("r_sac.json", "reproduce.json", "sweep.json")
ROOT_DIRS = ("logs", "report")


def _copy(src: str, dst: str) -> bool:
    if os.path.exists(dst) and filecmp.cmp(src, dst, shallow=False):
        return False
    with files.atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return True


def _gzip(src: str, dst: str) -> bool:
    """Compresses ``src`` to ``dst`` (mtime 0 in the header, so the bytes depend on the content
    only and an unchanged file is not rewritten)."""
    raw = io.BytesIO()
    with open(src, "rb") as f, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as z:
        z.write(f.read())
    data = raw.getvalue()
    if os.path.exists(dst):
        with open(dst, "rb") as f:
            if f.read() == data:
                return False
    with files.atomic_open(dst, "wb") as f:
        f.write(data)
    return True


def collect(root: str, out: str) -> dict:
    root, out = os.path.expanduser(root), os.path.expanduser(out)
    if not os.path.isdir(root):
        raise common.UserError(f"--root {root} is not a directory")
    if os.path.exists(out) and not os.path.isdir(out):
        raise common.UserError(f"--out {out} exists and is not a directory")
    if os.path.realpath(out) == os.path.realpath(root):
        raise common.UserError("--out must differ from --root")
    copied, finished, unfinished = 0, [], []
    for cfg in sorted(glob.glob(os.path.join(root, "*", "config.json"))):
        run = os.path.dirname(cfg)
        name = os.path.basename(run)
        if not os.path.exists(os.path.join(run, "final.json")):
            unfinished.append(name)
            continue
        finished.append(name)
        dst = os.path.join(out, name)
        for rel in RUN_FILES:
            if os.path.exists(os.path.join(run, rel)):
                copied += _copy(os.path.join(run, rel), os.path.join(dst, rel))
        for pattern in RUN_GLOBS:
            for src in sorted(glob.glob(os.path.join(run, pattern))):
                copied += _copy(src, os.path.join(dst, os.path.relpath(src, run)))
        metrics = os.path.join(run, "metrics.csv")
        if os.path.exists(metrics):
            os.makedirs(dst, exist_ok=True)
            copied += _gzip(metrics, os.path.join(dst, "metrics.csv.gz"))
    for rel in ROOT_FILES:
        if os.path.exists(os.path.join(root, rel)):
            copied += _copy(os.path.join(root, rel), os.path.join(out, rel))
    for d in ROOT_DIRS:
        for src in sorted(glob.glob(os.path.join(root, d, "**", "*"), recursive=True)):
            # an unfinished run's logs (<run>.log, <run>.eval-<condition>.log) wait for its end
            base = os.path.basename(src)
            if os.path.isfile(src) and not any(base == f"{u}.log" or base.startswith(f"{u}.eval-")
                                               for u in unfinished):
                copied += _copy(src, os.path.join(out, os.path.relpath(src, root)))
    print(f"collected {len(finished)} finished runs into {out} ({copied} files written)"
          + (f"; not finished, skipped: {', '.join(unfinished)}" if unfinished else ""),
          file=sys.stderr)
    return {"finished": finished, "unfinished": unfinished, "written": copied}


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("root", None, "a directory of run directories (a reproduce or sweep root)")
    flags.DEFINE_string("out", None, "the results directory to write")


def main(argv):
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.root or not FLAGS.out:
        raise common.UserError("--root and --out are required")
    collect(FLAGS.root, FLAGS.out)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
