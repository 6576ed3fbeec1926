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

plus a few of the numbers themselves, so that a difference is readable.

CPU runs with one torch thread are bit-deterministic on one CPU model, not across models: an
AVX2-only CPU and an AVX-512 one give different last bits, which the short chaotic rollouts
amplify. So the golden records the CPU it was recorded on (``smerl_dmc.cpu.signature``: model
and ISA extensions) and the commit whose code it fingerprints (``code_commit``):

    python -m benchmarks.fingerprint --write    # after a change that must change a number:
                                                # fingerprint the committed tree (clean), for
                                                # this CPU only, at code_commit = HEAD
    python -m benchmarks.fingerprint --record   # on another CPU: fingerprint code_commit (a git
                                                # worktree of it) on this CPU and add the entry

The check (and tests/test_fingerprint.py) compares the current tree with the golden entry of
this CPU. Where the golden has none, it says so in one line and compares with the golden
re-recorded from ``code_commit`` on this CPU (cached under .fingerprint-cache/), never passing
without a comparison.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from smerl_dmc import cpu

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GOLDEN = os.path.join(ROOT, "tests", "golden_fingerprint.json")
CACHE = os.path.join(ROOT, ".fingerprint-cache")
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


# --------------------------------------------------------------------------------------------
# The golden file: {"code_commit": sha, "entries": [{"cpu": signature, "runs": {...}}, ...]}
# --------------------------------------------------------------------------------------------

def load_golden(path: str = GOLDEN) -> dict:
    with open(path) as f:
        golden = json.load(f)
    if "entries" not in golden or "code_commit" not in golden:
        raise ValueError(f"{path}: not a golden fingerprint (needs code_commit and entries); "
                         f"record one with python -m benchmarks.fingerprint --write")
    return golden


def entry_for(golden: dict, sig: dict) -> dict | None:
    """The golden entry recorded on a CPU with signature ``sig`` (None: none was)."""
    for entry in golden["entries"]:
        if entry["cpu"] == sig:
            return entry
    return None


def _git(*args: str, cwd: str = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                          text=True).stdout.strip()


def head_commit(require_clean: bool = True) -> str:
    """HEAD's commit; with ``require_clean``, ValueError if the code differs from it (a golden
    must name the commit whose code it fingerprints)."""
    if require_clean:
        dirty = [line for line in _git("status", "--porcelain", "--untracked-files=no").splitlines()
                 if not line.endswith(os.path.relpath(GOLDEN, ROOT))]
        if dirty:
            raise ValueError("the tree differs from HEAD (" + "; ".join(dirty[:3]) + "): commit "
                             "the code first, then record its golden fingerprint")
    return _git("rev-parse", "HEAD")


_DRIVER = ("import json, sys, torch; torch.set_num_threads(1); "
           "from benchmarks import fingerprint as f; "
           "json.dump(f.fingerprint(None), open(sys.argv[1], 'w'), indent=1, sort_keys=True)")


def fingerprint_commit(commit: str) -> dict:
    """The fingerprint of ``commit``'s code on this CPU: a temporary git worktree of it, run by
    this interpreter with the worktree first on the path (the commit's own harness and code)."""
    try:
        _git("cat-file", "-e", f"{commit}^{{commit}}")
    except (subprocess.CalledProcessError, FileNotFoundError) as e:
        raise RuntimeError(f"commit {commit[:12]} is not in this clone ({e}): fingerprint it on "
                           f"a clone that has it (git fetch), or re-record the golden") from None
    with tempfile.TemporaryDirectory(prefix="fingerprint-") as tmp:
        tree = os.path.join(tmp, "tree")
        _git("worktree", "add", "--detach", "--quiet", tree, commit)
        try:
            out = os.path.join(tmp, "fingerprint.json")
            env = {**os.environ, "MUJOCO_GL": "disable", "PYTHONHASHSEED": "0",
                   "PYTHONPATH": tree}
            subprocess.run([sys.executable, "-c", _DRIVER, out], cwd=tree, env=env, check=True)
            with open(out) as f:
                return json.load(f)
        finally:
            _git("worktree", "remove", "--force", tree)


def expected_runs(golden: dict, sig: dict, log=print) -> tuple[dict, str]:
    """The runs to compare with on this CPU and where they come from: the golden entry recorded
    on this CPU, else (said in one line through ``log``) the golden re-recorded from its
    ``code_commit`` on this CPU, cached in .fingerprint-cache/."""
    entry = entry_for(golden, sig)
    commit = golden["code_commit"]
    if entry is not None:
        return entry["runs"], f"golden recorded on this CPU ({cpu.describe(sig)})"
    recorded = "; ".join(cpu.describe(e["cpu"]) for e in golden["entries"]) or "no CPU"
    key = hashlib.sha256(json.dumps([commit, sig], sort_keys=True).encode()).hexdigest()[:16]
    cached = os.path.join(CACHE, f"{commit[:12]}-{key}.json")
    log(f"golden fingerprint recorded on {recorded}; this CPU is {cpu.describe(sig)}: comparing "
        f"with the golden re-recorded from {commit[:12]} on this CPU ({cached})")
    if not os.path.exists(cached):
        runs = fingerprint_commit(commit)
        os.makedirs(CACHE, exist_ok=True)
        with open(cached + ".tmp", "w") as f:
            json.dump(runs, f, indent=1, sort_keys=True)
        os.replace(cached + ".tmp", cached)
    with open(cached) as f:
        return json.load(f), f"golden re-recorded from {commit[:12]} on this CPU"


def _write_golden(golden: dict, path: str) -> None:
    with open(path + ".tmp", "w") as f:
        json.dump(golden, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(path + ".tmp", path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true",
                      help="record the golden fingerprint of HEAD (a clean tree) on this CPU, "
                           "replacing every entry")
    mode.add_argument("--record", action="store_true",
                      help="add this CPU's entry to the golden: its code_commit fingerprinted "
                           "on this CPU")
    parser.add_argument("--golden", default=GOLDEN)
    parser.add_argument("--root", default=None, help="keep the run directories here")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "disable")
    torch.set_num_threads(1)
    sig = cpu.signature()
    if args.write:
        try:
            commit = head_commit()
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        golden = {"code_commit": commit, "entries": [{"cpu": sig, "runs": fingerprint(args.root)}]}
        _write_golden(golden, args.golden)
        print(f"wrote {args.golden}: {len(golden['entries'][0]['runs'])} runs of {commit[:12]} "
              f"on {cpu.describe(sig)}")
        return 0
    golden = load_golden(args.golden)
    if args.record:
        runs = fingerprint_commit(golden["code_commit"])
        golden["entries"] = [e for e in golden["entries"] if e["cpu"] != sig]
        golden["entries"].append({"cpu": sig, "runs": runs})
        _write_golden(golden, args.golden)
        print(f"added {cpu.describe(sig)}: {len(runs)} runs of {golden['code_commit'][:12]} to "
              f"{args.golden} ({len(golden['entries'])} CPUs)")
        return 0
    expected, source = expected_runs(golden, sig)
    current = fingerprint(args.root)
    diffs = compare(expected, current)
    for line in diffs:
        print(line)
    print(f"fingerprint {'unchanged' if not diffs else 'CHANGED'} against the {source}: "
          f"{len(current)} runs, {len(diffs)} differences")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
