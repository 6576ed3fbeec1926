"""Golden fingerprint of short runs: one nav2d and one cheetah_goal run per method, trained,
evaluated and digested, so that a change meant to change no number can show it changed none.

    python -m benchmarks.fingerprint            # compare with tests/golden_fingerprint.json
    python -m benchmarks.fingerprint --write    # record the current tree's fingerprint

Each run trains with the paper preset of its task and method, shortened (``SHORT``: a few
hundred gradient steps, RARL two TRPO iterations), then is evaluated on one condition with one
selection and one reported episode per level. A run's fingerprint is four SHA-256 digests:

- ``metrics``: metrics.csv without its timing columns (steps_per_second, wall_time),
- ``final``: final.json without wall_time and the code commits,
- ``policy``: every entry of checkpoints/policy.pt but the agent config (tensors by name,
  dtype, shape and bytes; a config field added at its default changes no number),
- ``eval``: the eval JSON without its timing fields,

plus a few of the numbers themselves, so that a difference is readable. CPU runs with one torch
thread are bit-deterministic on one machine; another CPU or library build may differ in the
last bits, which is why this is a check to run on the machine that recorded it, not a test of
the algorithm (the tests are).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import hashlib
import json
import os
import sys
import tempfile
import time

import numpy as np
import torch

GOLDEN = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests",
                      "golden_fingerprint.json")
METHODS = ("sac", "sac_k", "diayn", "sac_diayn", "smerl", "rarl")
# task -> (R_SAC for the gated method, evaluated condition, training overrides)
TASKS = {
    "nav2d": (-6.5, "barrier_plus", {"total_steps": 1500, "agent.learning_starts": 500}),
    "cheetah_goal": (-42.0, "force_pulse", {"total_steps": 1500, "agent.learning_starts": 1000}),
}
SHORT = {"final_episodes": 2, "r_sac_episodes": 2, "log_every": 500, "checkpoint_every": 500}
RARL_STEPS = {"nav2d": 2000, "cheetah_goal": 8000}  # two TRPO batches each
TIMING_COLUMNS = ("steps_per_second", "wall_time")
TIMING_KEYS = ("wall_time", "code", "code_starts", "env_steps_per_second", "seconds",
               "elapsed")


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def _strip(obj):
    """``obj`` without timing keys, at any depth."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _metrics_rows(workdir: str) -> list[dict]:
    path = os.path.join(workdir, "metrics.csv")
    opener = open
    if not os.path.exists(path):
        path, opener = path + ".gz", gzip.open
    with opener(path, "rt", newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS}
                for row in csv.DictReader(f)]


def _tensors(state, prefix: str = "") -> list:
    out = []
    if isinstance(state, torch.Tensor):
        t = state.detach().cpu().contiguous()
        out.append([prefix, str(t.dtype), list(t.shape),
                    hashlib.sha256(t.numpy().tobytes()).hexdigest()])
    elif isinstance(state, np.ndarray):
        out.append([prefix, str(state.dtype), list(state.shape),
                    hashlib.sha256(np.ascontiguousarray(state).tobytes()).hexdigest()])
    elif isinstance(state, dict):
        for key in sorted(state, key=str):
            out += _tensors(state[key], f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(state, (list, tuple)):
        for i, value in enumerate(state):
            out += _tensors(value, f"{prefix}.{i}" if prefix else str(i))
    else:
        out.append([prefix, type(state).__name__, repr(state)])
    return out


def _without_config(obj):
    """The checkpoint without the agent config it carries (at any depth)."""
    if isinstance(obj, dict):
        return {k: _without_config(v) for k, v in obj.items() if k != "config"}
    return obj


def fingerprint_run(workdir: str, condition: str) -> dict:
    with open(os.path.join(workdir, "final.json")) as f:
        final = _strip(json.load(f))
    with open(os.path.join(workdir, "eval", f"{condition}.json")) as f:
        ev = _strip(json.load(f))
    policy = torch.load(os.path.join(workdir, "checkpoints", "policy.pt"), map_location="cpu",
                        weights_only=False)
    metrics = _metrics_rows(workdir)
    return {
        "metrics": _digest(metrics), "final": _digest(final),
        # (the agent config inside is config.json's business: a new config field at its
        # default changes no number)
        "policy": _digest(_tensors(_without_config(policy))),
        "eval": _digest(ev),
        "readable": {"metrics_rows": len(metrics),
                     "latent_returns": final.get("latent_returns"),
                     "reported_return": ev.get("reported_return")},
    }


def train_and_evaluate(task: str, method: str, root: str) -> dict:
    """Trains and evaluates the short run of ``task``/``method`` under ``root``; its fingerprint.
    Goes through the launchers' own functions, as a user's command does."""
    from launchers import common, configs, evaluate, train

    r_sac, condition, overrides = TASKS[task]
    config = configs.get_config(task, method)
    values = {**SHORT, **overrides}
    if method == "rarl":
        values = {k: v for k, v in values.items() if not k.startswith("agent.")}
        values["total_steps"] = RARL_STEPS[task]
    if config.agent.get("gate"):
        values["agent.r_sac"] = r_sac
    config = common.apply_overrides(config, {k: str(v) for k, v in values.items()})
    workdir = os.path.join(root, f"{task}-{method}")
    train.train(config, workdir, progress=False)
    evaluate.evaluate(workdir, condition, n_select=1, n_report=1, workers=1, progress=False)
    return fingerprint_run(workdir, condition)


def fingerprint(root: str | None = None) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for task in TASKS:
            for method in METHODS:
                t0 = time.perf_counter()
                out[f"{task}/{method}"] = train_and_evaluate(task, method, root or tmp)
                print(f"fingerprint {task}/{method}: {time.perf_counter() - t0:.0f}s",
                      file=sys.stderr, flush=True)
    return out


def compare(golden: dict, current: dict) -> list[str]:
    """One line per run and part that differs (empty: the fingerprint is unchanged)."""
    lines = []
    for run in sorted(set(golden) | set(current)):
        if run not in current or run not in golden:
            lines.append(f"{run}: {'missing now' if run not in current else 'not in golden'}")
            continue
        for part in ("metrics", "final", "policy", "eval"):
            if golden[run][part] != current[run][part]:
                lines.append(f"{run}: {part} differs (golden {golden[run]['readable']}, now "
                             f"{current[run]['readable']})")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help="record the golden fingerprint")
    parser.add_argument("--golden", default=GOLDEN)
    parser.add_argument("--root", default=None, help="keep the run directories here")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "disable")
    torch.set_num_threads(1)
    current = fingerprint(args.root)
    if args.write:
        with open(args.golden, "w") as f:
            json.dump(current, f, indent=1, sort_keys=True)
            f.write("\n")
        print(f"wrote {args.golden} ({len(current)} runs)")
        return 0
    with open(args.golden) as f:
        golden = json.load(f)
    diffs = compare(golden, current)
    for line in diffs:
        print(line)
    print(f"fingerprint {'unchanged' if not diffs else 'CHANGED'}: {len(current)} runs, "
          f"{len(diffs)} differences")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
