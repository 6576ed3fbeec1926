"""Per-episode metrics: a running-mean accumulator and a CSV writer.

``EnvironmentLoop`` (smerl_dmc.loop) produces one flat dict per finished episode, e.g.::

    episode, env_steps, episode_length, latent, task_return, gate_open, intrinsic_return,
    episode_discriminator_accuracy, terminated, updates, critic_loss, actor_loss,
    temperature_loss, temperature, discriminator_loss, discriminator_accuracy, q_mean,
    reward_mean, gate_fraction, steps_per_second, wall_time

(loss columns are means over the episode's gradient steps, NaN before learning starts).
``CsvLogger`` appends such rows to ``metrics.csv``; a row with new keys rewrites the file
atomically with the widened header.

TensorBoard (``tensorboard --logdir RUNS``; when ``torch.utils.tensorboard`` imports, i.e. the
``tensorboard`` package is installed): ``TensorboardLog`` writes a run's training episodes into
``DIR/tb`` (``train/<key>`` for every number of the row, ``train/return/latent_<z>`` the
episode's task return under its latent, ``train/gate_open`` the share of the last
``GATE_WINDOW`` episodes whose gate was open: for SMERL, whose own return reached the
threshold), and ``write_eval_events`` an evaluation (``eval/<condition>/reported_return``,
``.../selected_latent`` per level index, ``.../level_mean`` at the run's env steps). Events are
output only: nothing reads them back.
"""

from __future__ import annotations

import collections
import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from smerl_dmc import files

# Keys whose values depend on wall-clock time (excluded when comparing resumed runs).
TIMING_KEYS = ("steps_per_second", "wall_time")


class MeanAccumulator:
    """Running sums of scalar metrics; ``means()`` gives each key's mean (NaN-free sums)."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: Mapping[str, float]) -> None:
        for key, value in values.items():
            value = float(value)
            if math.isnan(value):
                continue
            self.sums[key] = self.sums.get(key, 0.0) + value
            self.counts[key] = self.counts.get(key, 0) + 1

    def means(self, keys: Iterable[str] = ()) -> dict[str, float]:
        """Means of every accumulated key, plus NaN for each of ``keys`` never seen."""
        out = {key: float("nan") for key in keys}
        for key, total in self.sums.items():
            out[key] = total / self.counts[key]
        return out

    def reset(self) -> None:
        self.sums.clear()
        self.counts.clear()

    def state_dict(self) -> dict:
        return {"sums": dict(self.sums), "counts": dict(self.counts)}

    def load_state_dict(self, state: Mapping) -> None:
        self.sums = {k: float(v) for k, v in state["sums"].items()}
        self.counts = {k: int(v) for k, v in state["counts"].items()}


def _format(value) -> str:
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        return repr(value)
    return str(value)


class CsvLogger:
    """Appends dict rows to a CSV file (header from the first row, widened when needed)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.fieldnames: list[str] = []
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                self.fieldnames = next(csv.reader(f), [])

    def write(self, row: Mapping) -> None:
        new = [key for key in row if key not in self.fieldnames]
        if new or not self.path.exists():
            self._rewrite(self.rows(), self.fieldnames + new)
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow([_format(row.get(key, "")) for key in self.fieldnames])

    def rows(self) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        with self.path.open(newline="") as f:
            return list(csv.DictReader(f))

    def truncate(self, column: str, max_value: float) -> None:
        """Drop rows whose ``column`` exceeds ``max_value`` (e.g. rows written after the
        checkpoint a run is resumed from)."""
        keep = [r for r in self.rows() if r.get(column, "") == "" or float(r[column]) <= max_value]
        self._rewrite(keep, self.fieldnames)

    def _rewrite(self, rows: list[Mapping], fieldnames: list[str]) -> None:
        with files.atomic_open(self.path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(fieldnames)
            for r in rows:
                writer.writerow([r.get(key, "") for key in fieldnames])
        self.fieldnames = list(fieldnames)


# Episodes behind ``train/gate_open`` (the share of recent episodes whose gate was open).
GATE_WINDOW = 20


def _summary_writer(logdir: str, **kwargs):
    """A ``torch.utils.tensorboard.SummaryWriter`` on ``logdir``, or None without tensorboard."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(logdir, **kwargs)


def _number(value) -> float | None:
    """``value`` as a float when it is a number (bools, numpy scalars included) and not NaN."""
    if value is None or isinstance(value, (str, bytes)):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(v) else v


class TensorboardLog:
    """A training run's TensorBoard events (``episode(row)`` per metrics.csv episode row).

    ``purge_step`` (a resumed run's checkpoint step): TensorBoard drops the events written
    after it by the killed process, and the gate window is refilled from the episode rows of
    the ``metrics.csv`` beside ``logdir`` up to that step, so a resumed run's curves are the
    straight run's."""

    def __init__(self, logdir: str, purge_step: int | None = None):
        self.writer = _summary_writer(logdir, purge_step=purge_step, flush_secs=30)
        self.gate: collections.deque = collections.deque(maxlen=GATE_WINDOW)
        if self.writer is not None and purge_step:
            self._refill_gate(os.path.join(os.path.dirname(os.path.abspath(logdir)),
                                           "metrics.csv"), purge_step)

    def _refill_gate(self, path: str, upto: int) -> None:
        try:
            with open(path, newline="") as f:
                for r in csv.DictReader(f):
                    if r.get("row") == "episode" and r.get("gate_open", "") not in ("", "nan") \
                            and float(r["env_steps"]) <= upto:
                        self.gate.append(float(r["gate_open"]) > 0)
        except (OSError, ValueError, KeyError):
            self.gate.clear()

    def episode(self, row: Mapping) -> None:
        if self.writer is None:
            return
        step = int(row["env_steps"])
        for key, value in row.items():
            v = _number(value)
            if v is not None and key not in ("env_steps", "episode", "gate_open"):
                self.writer.add_scalar(f"train/{key}", v, step)
        ret, latent = _number(row.get("task_return")), _number(row.get("latent"))
        if ret is not None and latent is not None:
            self.writer.add_scalar(f"train/return/latent_{int(latent)}", ret, step)
        if "gate_open" in row and _number(row["gate_open"]) is not None:
            self.gate.append(bool(row["gate_open"]))
            self.writer.add_scalar("train/gate_open", sum(self.gate) / len(self.gate), step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def write_eval_events(logdir: str, name: str, result: Mapping, *, env_steps: int = 0) -> str | None:
    """Writes an evaluation (an ``eval/<name>.json``'s content) as TensorBoard events into
    ``logdir`` (the run's ``DIR/tb``): ``eval/<name>/reported_return`` and
    ``eval/<name>/selected_latent`` at step = the level's index in ``result["levels"]`` (a
    text ``eval/<name>/levels`` maps index to level), and ``eval/<name>/level_mean`` (the mean
    reported return over the levels) at step ``env_steps`` (the run's training steps). Returns
    ``logdir``, or None without tensorboard."""
    writer = _summary_writer(logdir)
    if writer is None:
        return None
    levels: Sequence = result.get("levels") or []
    returns: Sequence = result.get("reported_return") or []
    selected: Sequence = result.get("selected_latent") or []
    try:
        for i, value in enumerate(returns):
            if _number(value) is not None:
                writer.add_scalar(f"eval/{name}/reported_return", float(value), i)
        for i, z in enumerate(selected):
            if _number(z) is not None:
                writer.add_scalar(f"eval/{name}/selected_latent", float(z), i)
        finite = [float(v) for v in returns if _number(v) is not None]
        if finite:
            writer.add_scalar(f"eval/{name}/level_mean", sum(finite) / len(finite),
                              int(env_steps))
        if levels:
            writer.add_text(f"eval/{name}/levels", "level index -> level: " + ", ".join(
                f"{i}: {float(x):g}" for i, x in enumerate(levels)), int(env_steps))
    finally:
        writer.close()
    return logdir
