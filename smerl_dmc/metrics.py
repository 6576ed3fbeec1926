"""Per-episode metrics: a running-mean accumulator and a CSV writer.

``EnvironmentLoop`` (smerl_dmc.loop) produces one flat dict per finished episode, e.g.::

    episode, env_steps, episode_length, latent, task_return, gate_open, intrinsic_return,
    episode_discriminator_accuracy, terminated, updates, critic_loss, actor_loss,
    temperature_loss, temperature, discriminator_loss, discriminator_accuracy, q_mean,
    reward_mean, gate_fraction, steps_per_second, wall_time

(loss columns are means over the episode's gradient steps, NaN before learning starts).
``CsvLogger`` appends such rows to ``metrics.csv``; a row with new keys rewrites the file
atomically with the widened header.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping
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
