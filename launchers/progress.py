"""Live progress of the launchers that run other launchers (sweep, reproduce) and of evaluate.

Each run's own process already logs its progress (``launchers.train``: a line every
``config.log_every`` steps into ``ROOT/logs/<name>.log``, one row per episode and per log
interval into ``DIR/metrics.csv``; ``launchers.evaluate``: one line per level into
``<name>.eval-<condition>.log``). A grid's parent reads those files back, every ``every``
seconds and once more when the phase ends, and prints one line per run that moved on since its
last line, then one line for the whole phase (``GridMonitor``):

    sac_k-s0    12000/20000 env steps (60%)  410 steps/s  eta 0m20s
    training: 32000/100000 env steps (32%), 1/5 runs finished; 790 steps/s in all, stage eta 1m26s

``LevelLines`` prints ``launchers.evaluate``'s level lines in level order (worker processes
finish levels out of order), each with the condition's ETA:

    [eval nav2d/smerl/s0 barrier_plus] level 3/23 (-0.2): z=1 return -7.41 | 5/23 levels
    done, 12s, eta 0m40s                                                      (one line)

What is printed is read from files the runs write anyway: nothing here writes a file or
changes a number.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import sys
import threading
import time

# How often a grid's parent prints its runs' progress (seconds), unless told otherwise.
DEFAULT_EVERY = 30.0


def format_eta(seconds: float | None) -> str:
    """``1h02m`` / ``3m05s``; ``?`` when unknown."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = max(0, int(round(seconds)))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s"


def _write(text: str, out=None) -> None:
    """One write (lines of two threads do not interleave within a block)."""
    out = out or sys.stderr
    out.write(text if text.endswith("\n") else text + "\n")
    out.flush()


def metrics_progress(workdir: str, tail_bytes: int = 16384) -> tuple[int | None, float | None]:
    """``(env steps, steps/s)`` of the last complete row of ``DIR/metrics.csv`` (steps/s of the
    last row that has it: the log interval's, or the episode's); ``(None, None)`` before the
    first row. Reads the header and the file's tail only."""
    path = os.path.join(workdir, "metrics.csv")
    try:
        with open(path, "rb") as f:
            header = next(csv.reader([f.readline().decode("utf-8", "replace")]), [])
            f.seek(0, os.SEEK_END)
            size = f.tell()
            start = max(0, size - tail_bytes)
            f.seek(start)
            tail = f.read().decode("utf-8", "replace")
    except OSError:
        return None, None
    if "env_steps" not in header:
        return None, None
    lines = tail.splitlines()
    if start > 0 and lines:
        lines = lines[1:]  # (the first line of the tail may be cut)
    if tail and not tail.endswith("\n") and lines:
        lines = lines[:-1]  # (a row being written)
    col = header.index("env_steps")
    sps_col = header.index("steps_per_second") if "steps_per_second" in header else None
    steps = sps = None
    for row in reversed(list(csv.reader(io.StringIO("\n".join(lines))))):
        if len(row) != len(header) or row == header:
            continue
        try:
            value = int(float(row[col]))
        except ValueError:
            continue
        steps = value if steps is None else steps
        if sps_col is not None and row[sps_col] not in ("", "nan"):
            try:
                sps = float(row[sps_col])
            except ValueError:
                continue
            break
    return steps, sps


def run_total_steps(run) -> int | None:
    """The env-step budget of a ``grid.Run``: its config.json's, else its ``total_steps``
    override, else its method's preset (None when none can be read)."""
    try:
        with open(os.path.join(run.workdir, "config.json")) as f:
            return int(json.load(f)["total_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        if "total_steps" in run.overrides:
            return int(float(str(run.overrides["total_steps"]).replace("_", "")))
        from launchers import configs

        return int(configs.get_config(run.task, run.method).total_steps)
    except (ValueError, KeyError, TypeError, AttributeError):
        return None


def condition_levels(run, condition: str) -> int | None:
    """How many levels the evaluation of ``run`` on ``condition`` has (None when unknown)."""
    try:
        import tasks
        from launchers import configs

        with open(os.path.join(run.workdir, "config.json")) as f:
            robot = (json.load(f).get("env") or {}).get("robot", "dm")
        perturbation, _ = configs.eval_conditions(run.task)[condition]
        return len(tasks.levels(run.task, perturbation, robot))
    except Exception:  # noqa: BLE001 (a count for a progress line: unknown is fine)
        return None


# The part of launchers.evaluate's level line a grid's parent reads back (LevelLines.line).
_LEVELS_DONE = re.compile(r"\| (\d+)/(\d+) levels done.*?eta (\S+)")


class GridMonitor:
    """Prints the progress of a grid phase from a background thread (``with`` block).

    ``kind``: ``train`` (``items``: ``grid.Run``s; progress from each run's metrics.csv) or
    ``evaluate`` (``items``: ``(run, condition, log)``; progress from the evaluation's log, read
    from where it ended when the phase began). ``every``: seconds between reports (None or
    <= 0: only the one at the end of the phase). ``stage_eta=False``: no stage ETA (evaluations
    that run between trainings, whose pace says nothing of when they will all be done)."""

    def __init__(self, kind: str, items, every: float | None, out=None, stage_eta: bool = True):
        self.kind, self.every, self.out, self.stage_eta = kind, every, out, stage_eta
        self.t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = None
        self.items = []
        for item in items:
            if kind == "train":
                run = item
                steps, _ = metrics_progress(run.workdir)
                self.items.append({"name": run.name, "workdir": run.workdir,
                                   "total": run_total_steps(run), "start": steps or 0,
                                   "printed": steps})
            else:
                run, condition, log = item
                try:
                    offset = os.path.getsize(log)
                except OSError:
                    offset = 0
                self.items.append({"name": f"{run.name} {condition}", "log": log,
                                   "offset": offset, "file": run.eval_file(condition),
                                   "levels": condition_levels(run, condition), "done": 0,
                                   "eta": None, "printed": 0})
        self.width = max([len(i["name"]) for i in self.items] + [3])

    # ------------------------------------------------------------------ the thread
    def __enter__(self):
        if self.items and self.every and self.every > 0:
            self._thread = threading.Thread(target=self._loop, daemon=True,
                                            name=f"progress-{self.kind}")
            self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if exc_type is None and self.items:
            self.report()
        return False

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            try:
                self.report()
            except Exception:  # noqa: BLE001 (a progress line must never stop a grid)
                pass

    # ------------------------------------------------------------------ the lines
    def report(self) -> None:
        lines = self._train_lines() if self.kind == "train" else self._eval_lines()
        if lines:
            _write("\n".join(lines), self.out)

    def _train_lines(self) -> list[str]:
        now = time.perf_counter()
        lines, done_steps, start_steps, finished, known = [], 0, 0, 0, True
        total_steps = 0
        for it in self.items:
            steps, sps = metrics_progress(it["workdir"])
            total = it["total"]
            is_done = os.path.exists(os.path.join(it["workdir"], "final.json"))
            if is_done and total is not None:
                steps = total
            finished += is_done
            if steps is not None and steps < it["start"]:
                # The run resumed from a checkpoint older than its last metrics row (a grid
                # restarted after a stop rewinds metrics.csv to the checkpoint): the steps after
                # the checkpoint are retrained, so the stage's rate counts from there.
                it["start"] = steps
            if total is None:
                known = False
            else:
                total_steps += total
                done_steps += min(steps or 0, total)
                start_steps += min(it["start"], total)
            state = "finished" if is_done else steps
            if steps is None or state == it["printed"]:
                continue
            it["printed"] = state
            of = f"{steps}/{total}" if total else f"{steps}"
            pct = f" ({100 * steps / total:.0f}%)" if total else ""
            if is_done:
                lines.append(f"  {it['name']:<{self.width}}  {of} env steps{pct}  finished")
                continue
            rate = f"{sps:.0f} steps/s" if sps else "? steps/s"
            eta = (total - steps) / sps if (sps and total) else None
            lines.append(f"  {it['name']:<{self.width}}  {of} env steps{pct}  {rate}  "
                         f"eta {format_eta(eta)}")
        if not lines:
            return []
        elapsed = now - self.t0
        summary = f"  training: {finished}/{len(self.items)} runs finished"
        if known and total_steps:
            rate = (done_steps - start_steps) / elapsed if elapsed > 0 else 0.0
            eta = (total_steps - done_steps) / rate if rate > 0 else None
            summary = (f"  training: {done_steps}/{total_steps} env steps "
                       f"({100 * done_steps / total_steps:.0f}%), {finished}/{len(self.items)} "
                       f"runs finished; {rate:.0f} steps/s in all, stage eta {format_eta(eta)}")
        return lines + [summary]

    def _eval_lines(self) -> list[str]:
        now = time.perf_counter()
        lines, finished, levels_done, levels_total, known = [], 0, 0, 0, True
        for it in self.items:
            is_done = os.path.exists(it["file"])
            try:
                with open(it["log"], "rb") as f:
                    f.seek(it["offset"])
                    text = f.read().decode("utf-8", "replace")
            except OSError:
                text = ""
            matches = _LEVELS_DONE.findall(text)
            if matches:
                done, total, eta = matches[-1]
                it["done"], it["eta"] = int(done), eta
                it["levels"] = it["levels"] or int(total)
            if is_done and it["levels"]:
                it["done"] = it["levels"]
            finished += is_done
            if it["levels"] is None:
                known = False
            else:
                levels_total += it["levels"]
                levels_done += min(it["done"], it["levels"])
            state = "finished" if is_done else it["done"]
            if state == it["printed"]:
                continue
            it["printed"] = state
            of = f"{it['done']}/{it['levels'] or '?'} levels"
            if is_done:
                lines.append(f"  {it['name']:<{self.width}}  {of}  finished")
            else:
                lines.append(f"  {it['name']:<{self.width}}  {of}  eta {it['eta'] or '?'}")
        if not lines:
            return []
        summary = f"  evaluation: {finished}/{len(self.items)} (run, condition) pairs finished"
        if known and levels_total and not self.stage_eta:
            summary += f", {levels_done}/{levels_total} levels"
        elif known and levels_total:
            # (not before a pair finished or a tenth of the levels: until then the pace is
            # mostly the evaluations' start-up)
            elapsed = now - self.t0
            rate = levels_done / elapsed if elapsed > 0 else 0.0
            eta = ((levels_total - levels_done) / rate
                   if rate > 0 and (finished or levels_done >= 0.1 * levels_total) else None)
            summary += (f", {levels_done}/{levels_total} levels; stage eta {format_eta(eta)}")
        return lines + [summary]


class LevelLines:
    """``launchers.evaluate``'s progress callback: one line per level, in level order (a level
    finished by a worker waits for the levels before it), each with how many levels are done
    and the condition's ETA (from the levels' pace since the first finished)."""

    def __init__(self, label: str, levels, workers: int = 1, out=None):
        self.label, self.levels, self.out = label, [float(x) for x in levels], out
        self.workers = max(1, int(workers))
        self.results: dict[int, dict] = {}
        self.next = 0
        self.t0 = self.t_first = time.perf_counter()
        self.finished = 0

    def _index(self, level: float) -> int:
        for i, x in enumerate(self.levels):
            if x == level and i not in self.results:
                return i
        return min(set(range(len(self.levels))) - set(self.results), default=0)

    def eta(self, now: float) -> float | None:
        """Seconds left: once more levels than workers are done, at the pace of the levels
        finished since the first (the workers' start-up left out); before that, as if every
        level took as long as the first ones did, start-up included (an over-estimate)."""
        left = len(self.levels) - self.finished
        if self.finished == 0:
            return None
        if self.finished > self.workers and now > self.t_first:
            return left * (now - self.t_first) / (self.finished - 1)
        return (now - self.t0) * left / max(self.finished, self.workers)

    def line(self, i: int, now: float) -> str:
        r, n = self.results[i], len(self.levels)
        return (f"[eval {self.label}] level {i + 1}/{n} ({r['level']:g}): "
                f"z={r['selected_latent']} return {r['reported_return']:.2f} "
                f"| {self.finished}/{n} levels done, {now - self.t0:.0f}s, "
                f"eta {format_eta(self.eta(now))}")

    def __call__(self, done: int, total: int, result: dict) -> None:
        now = time.perf_counter()
        if self.finished == 0:
            self.t_first = now
        self.finished += 1
        self.results[self._index(float(result["level"]))] = result
        lines = []
        while self.next in self.results:
            lines.append(self.line(self.next, now))
            self.next += 1
        if lines:
            _write("\n".join(lines), self.out)
