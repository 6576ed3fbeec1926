"""Train several runs of one task as one population: ``python -m launchers.population
--members=FILE``.

``FILE`` is a JSON list of runs, each ``{"workdir": DIR, "task": T, "method": M, "seed": S,
"overrides": {KEY: TEXT, ...}}`` (the ``--config.KEY=TEXT`` of ``launchers.train``); sweeps and
reproduce write it (``--trainer=population``). The members are trained in one process by
``agents.Population``: one batched policy forward and one batched update for all members per
env step, each member still an ordinary run: every member directory gets what
``launchers.train`` writes (config.json, metrics.csv, code.json, checkpoints/latest.pt,
checkpoints/policy.pt, final.json), so evaluate, record, collect, report and sweeps read it
unchanged, and a member's latest.pt is a standalone training state (``launchers.train
--resume`` continues it alone, and a population continues standalone checkpoints).

A killed population resumes from its members' checkpoints (``--resume``, the default, as for
``train`` in a sweep). Members at different steps (a kill between two members' checkpoint
writes) are fine: each member steps until its own budget, the others wait masked. A finished
member is not retrained; a member that diverges is stopped (diverged.json, as for train) and
the others go on; the command then exits non-zero.

Members must agree on what fixes tensor shapes and the shared Adam step
(``agents.population.SHARED_FIELDS``): SAC (K=1) cannot join K=5 methods, and RARL is not a
DiversityAgent at all; ``groups()`` splits a list of runs into compatible populations.
"""

from __future__ import annotations

import contextlib
import os
import sys

from absl import flags

from agents.population import Population, compatibility_key
from launchers import common, runs, train
from smerl_dmc.loop import NonFiniteError

FLAGS = flags.FLAGS
POPULATION_FORMAT = "smerl_dmc.population/1"


def read_members(path: str) -> list[dict]:
    """The member list in ``path``; a missing file, a directory or a file that is not a
    member list is a UserError (exit 2) naming it."""
    if not os.path.exists(path):
        raise common.UserError(f"--members {path} does not exist; it lists the member runs "
                               "(launchers.sweep --trainer=population writes it)")
    if os.path.isdir(path):
        raise common.UserError(f"--members {path} is a directory, not a JSON file listing the "
                               "member runs")
    data = common.read_json(path, "the population's member list",
                            "write it with launchers.sweep --trainer=population")
    if isinstance(data, dict) and data.get("format") == POPULATION_FORMAT:
        data = data.get("members")
    if not isinstance(data, list) or not data:
        raise common.UserError(f"{path}: expected a non-empty list of members")
    for i, m in enumerate(data):
        if not isinstance(m, dict) or not isinstance(m.get("workdir"), str):
            raise common.UserError(f"{path}: member {i} has no workdir")
        extra = set(m) - {"workdir", "task", "method", "seed", "overrides"}
        if extra:
            raise common.UserError(f"{path}: member {i} has unknown key(s) "
                                   + ", ".join(sorted(extra)))
    return data


def write_members(path: str, members: list[dict]) -> None:
    common.atomic_write_json(path, {"format": POPULATION_FORMAT, "members": members})


def member_configs(members: list[dict]) -> list:
    """Each member's run config, as ``launchers.train`` would build it."""
    configs_ = []
    for m in members:
        overrides = {str(k): str(v) for k, v in (m.get("overrides") or {}).items()}
        configs_.append(train.run_config(m["workdir"], m.get("task"), m.get("method"),
                                         m.get("seed"), overrides))
    return configs_


def population_key(config) -> tuple | None:
    """Runs with the same key can share a population; None for a run that cannot join one."""
    from agents.factory import DIVERSITY, family, parse_agent_config

    if family(config.method) != DIVERSITY:
        return None
    saved = runs.config_to_json(config)
    agent = parse_agent_config(config.method, saved["agent"])
    return (config.task, repr(saved.get("env"))) + compatibility_key(agent)


def groups(items: list, keys: list, max_size: int) -> list[list]:
    """``items`` split into populations: equal keys together (first-seen order), a group larger
    than ``max_size`` cut into near-equal parts; items whose key is None are left out."""
    if max_size < 1:
        raise ValueError(f"population size must be >= 1, got {max_size}")
    by_key: dict = {}
    for item, key in zip(items, keys, strict=True):
        if key is not None:
            by_key.setdefault(key, []).append(item)
    out = []
    for group in by_key.values():
        parts = -(-len(group) // max_size)
        size = -(-len(group) // parts)
        out += [group[i:i + size] for i in range(0, len(group), size)]
    return out


def train_population(configs_: list, workdirs: list[str], *, resume: bool = True,
                     progress: bool = True) -> dict[str, dict | Exception]:
    """Trains the runs as one population; returns workdir -> final.json's content, or the
    exception that stopped that member (``common.RunFailed`` for a divergence)."""
    if len(set(map(os.path.abspath, workdirs))) != len(workdirs):
        raise common.UserError("a population cannot train the same run directory twice")
    results: dict[str, dict | Exception] = {}
    todo = []
    claimed = 0  # memory of the members built so far: one process holds them all
    for config, workdir in zip(configs_, workdirs, strict=True):
        built = train.prepare(config, workdir, claimed=claimed)
        if built is None:
            results[workdir] = train._already_trained(workdir)
        else:
            todo.append((config, workdir, *built))
            claimed += sum(runs.memory_estimate(config, built[0]).values())
    if not todo:
        return results
    keys = [population_key(c) for c, *_ in todo]
    if None in keys:
        bad = todo[keys.index(None)][0]
        raise common.UserError(f"{bad.method} is not a DiversityAgent method: it cannot join a "
                               "population (train it with launchers.train)")
    if len(set(keys)) > 1:
        raise common.UserError(
            "these runs cannot share a population (task, robot, K, network sizes, batch size, "
            "learning rate, gamma, tau, bf16, updates per step, learning starts and device must "
            "agree): " + ", ".join(f"{c.method}/s{c.seed}" for c, *_ in todo))
    with contextlib.ExitStack() as stack:
        writers = []
        for config, workdir, env, agent in todo:
            fresh = not os.path.exists(runs.config_path(workdir))
            os.makedirs(workdir, exist_ok=True)
            stack.enter_context(runs.RunLock(workdir))
            w = train.RunWriter(config, workdir, env, agent, resume=resume, progress=progress,
                                fresh=fresh)
            if w.final is not None:
                results[workdir] = w.final
            else:
                writers.append(w)
        if writers:
            _run(writers, results)
    return results


def _run(writers: list, results: dict) -> None:
    pop = Population([w.agent for w in writers])
    for w in writers:
        w.before_checkpoint = pop.sync_members
    live = [not w.done for w in writers]
    stops = [w.next_stop() for w in writers]
    for w in writers:
        w.loop.start_clock()
    if progress_line := ", ".join(f"{w.label}@{w.loop.env_steps}" for w in writers):
        print(f"population of {len(writers)}: {progress_line}", file=sys.stderr, flush=True)

    def fail(i: int, err: NonFiniteError) -> None:
        live[i] = False
        results[writers[i].workdir] = writers[i].diverged(err)
        print(f"[{writers[i].label}] stopped: {results[writers[i].workdir]}", file=sys.stderr,
              flush=True)

    loops = [w.loop for w in writers]
    while any(live):
        for i, out in enumerate(pop.step(loops, live)):
            if not live[i]:
                continue
            w = writers[i]
            if isinstance(out, NonFiniteError):
                fail(i, out)
                continue
            if w.loop.env_steps == stops[i]:
                w.loop.stop_clock()
                try:
                    w.at_stop()
                except NonFiniteError as err:
                    fail(i, err)
                    continue
                stops[i] = w.next_stop()
            if w.done:
                live[i] = False
                results[w.workdir] = w.finish()
    for w in writers:
        w.loop.stop_clock()


def define_flags() -> None:
    flags.DEFINE_string("members", None, "JSON file listing the member runs (see the module "
                        "docstring)")
    flags.DEFINE_bool("resume", True, "continue members from their latest checkpoints")
    flags.DEFINE_bool("progress", True, "print each member's progress line every log interval")


def main(argv):
    del argv
    if not FLAGS.members:
        raise common.UserError("--members is required (a JSON list of member runs)")
    members = read_members(FLAGS.members)
    workdirs = [m["workdir"] for m in members]
    for d in workdirs:
        if os.path.exists(d) and not os.path.isdir(d):
            raise common.UserError(f"member workdir {d} exists and is not a directory")
    results = train_population(member_configs(members), workdirs, resume=FLAGS.resume,
                               progress=FLAGS.progress)
    failed = {d: r for d, r in results.items() if isinstance(r, Exception)}
    if failed:
        raise common.RunFailed(f"{len(failed)} of {len(results)} members failed: "
                               + "; ".join(f"{d}: {e}" for d, e in failed.items()))


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main)
