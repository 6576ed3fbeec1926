"""Copy the small artefacts of finished runs into a results directory (for committing).

    python -m launchers.collect --root=~/runs/cheetah_goal --out=results/cheetah_goal

Per finished run directory (one holding ``final.json``) under ``--root``: ``config.json``,
``final.json``, ``code.json``, ``metrics.csv`` (gzip-compressed to ``metrics.csv.gz``; the report
reads either; a run that holds ``metrics.csv.gz`` already, a collected run put back into a root to
continue a grid beside it, has it copied as it is), ``eval/*.json``, ``checkpoints/policy.pt`` (the
trained networks: enough to evaluate, record or report again without retraining) and
``recordings/*.paths.npz`` (the report's path figures). Never the training checkpoint ``latest.pt``
(it holds the replay buffer), TensorBoard events or ``.rrd`` recordings. From the root itself:
``r_sac.json``, ``reproduce.json``, ``sweep.json``, ``logs/`` (but not an unfinished or incomplete
run's logs) and ``report/``. Unfinished runs are skipped and named. Files are copied only when new
or changed, so collecting again as more runs finish is cheap.

A run's ``final.json`` is copied last, after every other file of the run: a collected run that
has it is whole (a full disk mid-copy leaves a run without ``final.json``, which nothing takes for
finished, and the error names the file). A finished run that lacks a file every finished run has
(``REQUIRED``: ``checkpoints/policy.pt``, ``metrics.csv``, ``config.json``) or whose
``final.json`` is not a JSON object is incomplete: it is not collected, and is named in one line
saying what is missing and how to recover; ``main`` then exits 1 after collecting every complete
run (docs/errors.md).
"""

from __future__ import annotations

import filecmp
import glob
import gzip
import io
import json
import os
import shutil
import sys

from absl import flags

from launchers import common
from smerl_dmc import files

FLAGS = flags.FLAGS

RUN_FILES = ("config.json", "code.json", "checkpoints/policy.pt")  # final.json: copied last
REQUIRED = ("config.json", "metrics.csv", "checkpoints/policy.pt")  # every finished run has them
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


def _metrics(run: str) -> str | None:
    """The run's metrics file: ``metrics.csv``, else the ``metrics.csv.gz`` of a run collected
    before; None where it has neither."""
    for name in ("metrics.csv", "metrics.csv.gz"):
        if os.path.isfile(os.path.join(run, name)):
            return os.path.join(run, name)
    return None


def incomplete(run: str) -> str | None:
    """What a finished run directory (one with ``final.json``) lacks to be collected, with what
    to do; None when it is whole."""
    missing = [rel for rel in REQUIRED if not (
        _metrics(run) if rel == "metrics.csv" else os.path.isfile(os.path.join(run, rel)))]
    if missing:
        verb = "is" if len(missing) == 1 else "are"
        what = f"final.json is there but {', '.join(missing)} {verb} missing"
        if "checkpoints/policy.pt" in missing \
                and os.path.isfile(os.path.join(run, "checkpoints", "latest.pt")):
            return (f"{what}; launchers.train --workdir={run} --resume rebuilds policy.pt from "
                    "checkpoints/latest.pt")
        return f"{what}; put the missing files back from a copy of the run, or train it again"
    try:
        with open(os.path.join(run, "final.json")) as f:
            final = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        final = e
    if not isinstance(final, dict):
        return (f"final.json is not a finished run's summary (a JSON object); delete it and run "
                f"launchers.train --workdir={run} --resume to write it again")
    return None


def collect(root: str, out: str) -> dict:
    """Collects every finished, complete run of ``root`` into ``out``; returns
    ``{"finished", "unfinished", "incomplete", "written"}`` (``incomplete``: ``{run: what it
    lacks}``, not collected)."""
    root, out = os.path.expanduser(root), os.path.expanduser(out)
    if not os.path.isdir(root):
        raise common.UserError(f"--root {root} is not a directory")
    if os.path.exists(out) and not os.path.isdir(out):
        raise common.UserError(f"--out {out} exists and is not a directory")
    if os.path.realpath(out) == os.path.realpath(root):
        raise common.UserError("--out must differ from --root")
    copied, finished, unfinished, skipped = 0, [], [], {}
    for cfg in sorted(glob.glob(os.path.join(root, "*", "config.json"))):
        run = os.path.dirname(cfg)
        name = os.path.basename(run)
        if not os.path.exists(os.path.join(run, "final.json")):
            unfinished.append(name)
            continue
        dst = os.path.join(out, name)
        lacks = incomplete(run)
        if lacks is not None:
            skipped[name] = lacks
            earlier = (f" ({os.path.join(dst, 'final.json')} is left from an earlier collect: "
                       "delete it)" if os.path.exists(os.path.join(dst, "final.json")) else "")
            print(f"skipped {name}: {lacks}{earlier}", file=sys.stderr)
            continue
        finished.append(name)
        for rel in RUN_FILES:
            if os.path.exists(os.path.join(run, rel)):
                copied += _copy(os.path.join(run, rel), os.path.join(dst, rel))
        for pattern in RUN_GLOBS:
            for src in sorted(glob.glob(os.path.join(run, pattern))):
                copied += _copy(src, os.path.join(dst, os.path.relpath(src, run)))
        os.makedirs(dst, exist_ok=True)
        metrics = _metrics(run)
        copied += (_copy if metrics.endswith(".gz") else _gzip)(
            metrics, os.path.join(dst, "metrics.csv.gz"))
        # last: a collected run with final.json holds every other file
        copied += _copy(os.path.join(run, "final.json"), os.path.join(dst, "final.json"))
    for rel in ROOT_FILES:
        if os.path.exists(os.path.join(root, rel)):
            copied += _copy(os.path.join(root, rel), os.path.join(out, rel))
    waiting = unfinished + list(skipped)
    for d in ROOT_DIRS:
        for src in sorted(glob.glob(os.path.join(root, d, "**", "*"), recursive=True)):
            # an unfinished run's logs (<run>.log, <run>.eval-<condition>.log) wait for its end
            base = os.path.basename(src)
            if os.path.isfile(src) and not any(base == f"{u}.log" or base.startswith(f"{u}.eval-")
                                               for u in waiting):
                copied += _copy(src, os.path.join(out, os.path.relpath(src, root)))
    print(f"collected {len(finished)} finished runs into {out} ({copied} files written)"
          + (f"; not finished, skipped: {', '.join(unfinished)}" if unfinished else "")
          + (f"; incomplete, skipped: {', '.join(skipped)}" if skipped else ""),
          file=sys.stderr)
    return {"finished": finished, "unfinished": unfinished, "incomplete": skipped,
            "written": copied}


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("root", None, "a directory of run directories (a reproduce or sweep root)")
    flags.DEFINE_string("out", None, "the results directory to write")


def main(argv):
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.root or not FLAGS.out:
        raise common.UserError("--root and --out are required")
    got = collect(FLAGS.root, FLAGS.out)
    if got["incomplete"]:
        n = len(got["incomplete"])
        raise common.RunFailed(
            f"{n} finished run{'s' if n > 1 else ''} {'are' if n > 1 else 'is'} incomplete and "
            f"{'were' if n > 1 else 'was'} not collected: {', '.join(got['incomplete'])} (each "
            f"named above with what to do); the {len(got['finished'])} complete runs are "
            f"collected in {FLAGS.out}")


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
