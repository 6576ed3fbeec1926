"""Train one run: ``python -m launchers.train --task=T --method=M --seed=S --workdir=DIR``.

Writes ``DIR/config.json``, ``DIR/metrics.csv`` (one row per episode, ``row=episode``, and one per
log interval, ``row=interval``), TensorBoard events under ``DIR/tb`` when tensorboard is
installed, ``DIR/checkpoints/latest.pt`` every ``config.checkpoint_every`` steps (the whole
training state), and at the end ``checkpoints/policy.pt`` and ``final.json`` (each latent's
mean deterministic return on the training task over ``config.final_episodes`` episodes, and its
returns in ``config.r_sac_episodes`` fresh stochastic episodes; for SAC seed 0 the stochastic
mean is R_SAC, docs/protocol.md).

``--resume`` continues a killed run from its latest checkpoint, bit-identically on CPU; a finished
run is not retrained. ``--extend --config.total_steps=N`` continues a finished run to a larger
budget from its kept ``latest.pt``, equal to a run trained to N in one piece. Override any
config field with ``--config.X=...``, e.g. ``--config.total_steps=20000
--config.agent.r_sac=-6.4``.
"""

from __future__ import annotations

import collections
import csv
import io
import math
import os
import signal
import sys
import time

import numpy as np
import torch
from absl import flags

from agents import config as agents_config
from launchers import common, configs, runs
from smerl_dmc import checkpoint, evaluation, files, memory
from smerl_dmc.loop import EnvironmentLoop, NonFiniteError
from smerl_dmc.metrics import CsvLogger, TensorboardLog

TRAIN_STATE = "launchers.train/1"
FLAGS = flags.FLAGS


def read_metrics_rows(path: str) -> tuple[list[str], list[tuple[int, list[str], float]]]:
    """``(header, [(line number, row, env_steps), ...])`` of ``metrics.csv`` (``[], []`` for a
    missing or empty file). A line that is not a metrics row (another number of fields than the
    header's, an env_steps that is not a number) raises UserError naming the file and the line;
    blank lines are skipped, and a last line cut short by an interrupted write (no newline at
    its end) is left out: it was written after the run's last checkpoint."""
    if not os.path.exists(path):
        return [], []
    with open(path, newline="") as f:
        text = f.read()
    if not text:
        return [], []
    advice = ("repair or delete that line and --resume again (each checkpoint records how many "
              "rows it was written after, so a wrong repair is refused), or train in a new "
              "workdir")
    reader = csv.reader(io.StringIO(text))
    header = next(reader, [])
    if "env_steps" not in header:
        raise common.UserError(f"{path}, line 1 is not the metrics header (it names no "
                               f"env_steps column: {text.splitlines()[0][:80]!r}); {advice}")
    col = header.index("env_steps")
    rows = []
    partial = not text.endswith(("\n", "\r"))
    last_line = len(text.splitlines())
    for r in reader:
        line = reader.line_num
        if partial and line == last_line:
            break  # cut short by an interrupted write
        if not r:
            continue
        why = None
        if len(r) != len(header):
            why = (f"{len(r)} field{'s' if len(r) != 1 else ''}, the header has "
                   f"{len(header)}")
        else:
            try:
                steps = float(r[col])
            except ValueError:
                steps = float("nan")
            if not math.isfinite(steps):
                why = f"env_steps is {r[col]!r}, not a step count"
        if why is not None:
            shown = ",".join(r)
            shown = shown if len(shown) <= 80 else shown[:77] + "..."
            raise common.UserError(f"{path}, line {line} is not a metrics row ({why}: "
                                   f"{shown!r}); {advice}")
        rows.append((line, r, steps))
    return header, rows


def _metric_rows(path: str, env_steps: int) -> int:
    """Rows of ``metrics.csv`` at or before ``env_steps`` (0 for a missing or empty file)."""
    _, rows = read_metrics_rows(path)
    return sum(int(steps) <= env_steps for _, _, steps in rows)


def _truncate_metrics(path: str, env_steps: int) -> int:
    """Drops rows written after the checkpoint a resumed run restarts from; returns the rows
    kept."""
    header, rows = read_metrics_rows(path)
    if not header:
        return 0
    kept = [r for _, r, steps in rows if int(steps) <= env_steps]
    buf = io.StringIO()
    csv.writer(buf).writerows([header] + kept)
    common.atomic_write_text(path, buf.getvalue())
    return len(kept)


# The run's TensorBoard events (DIR/tb: every number of each episode row, per-latent returns,
# the gate's recent share): smerl_dmc.metrics.TensorboardLog.
_Tensorboard = TensorboardLog


def _format_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else \
        f"{seconds // 60}m{seconds % 60:02d}s"


def latent_episode_returns(config, agent, episodes: int, *, deterministic: bool) -> np.ndarray:
    """``[K, episodes]`` returns of every latent on the unperturbed training task: fresh episode
    seeds (a phase of their own per mode), and for stochastic episodes the agent's evaluation
    noise generator, so the numbers are reproducible."""
    phase = evaluation.TRAIN_PHASE if deterministic else evaluation.R_SAC_PHASE
    cache = evaluation.EnvCache(runs.eval_env_factory(config, None))
    latents = [z for z in range(agent.num_latents) for _ in range(episodes)]
    seeds = [evaluation.episode_seed(int(config.seed), 0, phase, z, e)
             for z in range(agent.num_latents) for e in range(episodes)]
    returns, _ = evaluation.run_episodes(cache, 0.0, agent, latents, seeds,
                                         deterministic=deterministic)
    return returns.reshape(agent.num_latents, episodes)


def latent_returns(config, agent, episodes: int) -> list[float]:
    """Mean deterministic return of each latent on the unperturbed training task."""
    returns = latent_episode_returns(config, agent, episodes, deterministic=True)
    return [float(r) for r in returns.mean(axis=1)]


def _refuse_or_finished(workdir: str, resume: bool) -> dict | None:
    """final.json of a finished run (not retrained), or None when the run is to be trained;
    refuses an unfinished run without ``--resume`` and a diverged one."""
    if runs.is_finished(workdir):
        return runs.read_final(workdir)
    ckpt_path = runs.latest_checkpoint(workdir)
    if os.path.exists(ckpt_path) and not resume:
        raise common.UserError(f"{workdir} has a checkpoint of an unfinished run; pass --resume "
                               "to continue it, or choose a new workdir")
    marker = runs.diverged_path(workdir)
    if os.path.exists(marker):
        info = common.read_json(marker, "where the run diverged", f"delete {marker}")
        info = info if isinstance(info, dict) else {}
        raise common.UserError(
            f"{workdir} diverged at env step {info.get('env_steps', '?')} "
            f"({info.get('quantity', '?')} was {info.get('value', '?')}); resuming replays the "
            "same steps into the same failure (CPU runs are deterministic): train in a new "
            "workdir with other settings (e.g. a lower config.agent.learning_rate), or delete "
            f"{marker} to resume anyway")
    return None


def _nonfinite_tensor(state, path: str = "") -> tuple[str, float] | None:
    """The first floating-point tensor or array in a (checkpoint) state holding NaN or inf:
    ``(its path, the value)``, or None."""
    if isinstance(state, torch.Tensor):
        if state.is_floating_point() and state.numel() and not bool(torch.isfinite(state).all()):
            return path, float(state[~torch.isfinite(state)].flatten()[0])
        return None
    if isinstance(state, np.ndarray):
        if state.dtype.kind == "f" and state.size and not np.isfinite(state).all():
            return path, float(state[~np.isfinite(state)].ravel()[0])
        return None
    if isinstance(state, float):
        return None if math.isfinite(state) or path.endswith(_NAN_ALLOWED) else (path, state)
    items = (state.items() if isinstance(state, dict)
             else enumerate(state) if isinstance(state, (list, tuple)) else ())
    for key, value in items:
        found = _nonfinite_tensor(value, f"{path}.{key}" if path else str(key))
        if found:
            return found
    return None


# Plain floats of a training state that are NaN by design (episode summaries, empty means).
_NAN_ALLOWED = ("intrinsic_return", "episode_discriminator_accuracy", "reward", "discount")


def _diverged(workdir: str, err, last_ckpt: int | None) -> common.RunFailed:
    """Records where the run diverged (``diverged.json``) and the one-line error to raise."""
    common.atomic_write_json(runs.diverged_path(workdir), {
        "env_steps": err.step, "quantity": err.quantity, "value": str(err.value),
        "checkpoint_env_steps": last_ckpt})
    kept = (f"{runs.latest_checkpoint(workdir)} keeps the last finite state (env step "
            f"{last_ckpt})" if last_ckpt is not None else "no checkpoint was written before it")
    return common.RunFailed(
        f"training diverged at env step {err.step}: {err.quantity} is {err.value}; {kept}; "
        "--resume would replay the same steps into the same failure: train in a new workdir "
        "with other settings (e.g. a lower config.agent.learning_rate)")


def prepare(config, workdir: str, *, claimed: int = 0):
    """Checks a run's config and builds its environment and agent (UserError when they cannot
    be built); returns ``(env, agent)``, or None for a finished run (not retrained). Writes
    nothing.

    Before the agent allocates anything, its memory is estimated (``runs.check_memory``: the
    replay buffer, sized at most ``total_steps``, its checkpoint copy and the networks) and a
    run that would need more than half of this machine's memory (with ``claimed`` bytes of the
    other runs of this process) is refused; an allocation that fails all the same is one
    UserError too. bf16 on a CPU without native bf16 is trained, after a warning line."""
    runs.check_config(config)
    threads = int(config.agent.get("num_threads", 1))
    if threads > 0:  # 0 leaves torch's default
        torch.set_num_threads(threads)
    if runs.is_finished(workdir):  # (the other refusals wait for the lock: a running writer
        return None                # is what a second command should hear about first)
    if config.method in agents_config.METHODS \
            and agents_config.needs_r_sac(config.agent):  # the gate needs its threshold
        raise common.UserError(f"{config.method} needs R_SAC (its gate is on): pass "
                               "--config.agent.r_sac=<return of a trained SAC run> "
                               "(launchers.reproduce measures it) or "
                               "--config.agent.threshold=<absolute return threshold>")
    try:
        env = runs.make_env(config, seed=int(config.seed))
        needed = runs.check_memory(config, env, claimed=claimed)
    except (ValueError, TypeError) as e:
        raise common.UserError(str(e)) from None
    warning = runs.bf16_warning(config)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    try:
        agent = runs.make_agent(config, env)
    except (ValueError, TypeError) as e:
        raise common.UserError(str(e)) from None
    except (MemoryError, RuntimeError) as e:
        failure = common.allocation_failure(e)
        if failure is None:
            raise
        raise common.UserError(
            f"the run's agent could not be allocated (about {memory.format_bytes(needed)} "
            f"estimated): {failure}; free memory, or lower config.agent.buffer_size or "
            "config.agent.hidden_sizes") from None
    return env, agent


def _read_train_state(path: str) -> dict:
    try:
        state = checkpoint.load(path)
    except checkpoint.CheckpointError as e:
        raise common.UserError(f"{path}: {e}") from None
    if not isinstance(state, dict) or state.get("kind") != TRAIN_STATE \
            or not isinstance(state.get("loop"), dict):
        raise common.UserError(f"{path}: not a launchers.train checkpoint")
    return state


def _check_resume(workdir: str, state: dict, config, metrics_path: str) -> str | None:
    """Refuses (UserError, one line naming the files) to resume from a checkpoint the run's
    files disagree with: another run's (its run id is not ``run.json``'s), one ahead of or
    behind ``metrics.csv`` (the rows it was written after are not the file's rows up to its
    step), or one past the run's budget. A checkpoint written before these fields existed is
    checked only on what it holds. Returns the run's id (None: the directory has none yet)."""
    path = runs.latest_checkpoint(workdir)
    counters = state["loop"].get("counters") or {}
    steps = state.get("env_steps", counters.get("env_steps"))
    advice = ("refusing to resume from it: put back the run's own checkpoint and files, or "
              "train in a new workdir")
    read_metrics_rows(metrics_path)  # a damaged line is named before anything is written
    if not isinstance(steps, int) or isinstance(steps, bool) \
            or steps != counters.get("env_steps", steps):
        raise common.UserError(f"{path}: its env steps ({steps!r}, loop "
                               f"{counters.get('env_steps')!r}) are not a step count; {advice}")
    if steps > int(config.total_steps):
        raise common.UserError(f"{path} was written at env step {steps}, past this run's "
                               f"config.total_steps={config.total_steps} "
                               f"({runs.config_path(workdir)}): it is another run's; {advice}")
    runs.check_trained_method(workdir, config, state["loop"].get("agent"), path)
    run_id, saved_id = runs.read_run_id(workdir), state.get("run_id")
    if saved_id is not None and saved_id != run_id:
        have = (f"{runs.run_id_path(workdir)} names run {run_id}" if run_id is not None
                else f"{runs.run_id_path(workdir)} is missing")
        raise common.UserError(f"{path} was written by run {saved_id}, but {have}: the "
                               f"checkpoint is not this run's; {advice}")
    rows = state.get("metric_rows")
    if rows is not None:
        have = _metric_rows(metrics_path, steps)
        if have != rows:
            where = "ahead of" if have < rows else "behind"
            raise common.UserError(
                f"{path} was written at env step {steps} after {rows} rows of metrics, but "
                f"{metrics_path} has {have} rows up to that step: the checkpoint is {where} "
                f"the metrics (not this run's latest checkpoint, or another metrics.csv); "
                + advice)
    return run_id


def _already_trained(workdir: str) -> dict:
    final = runs.read_final(workdir)
    print(f"{workdir}: already trained ({final['env_steps']} steps); not retraining",
          file=sys.stderr)
    return final


class Interrupted(Exception):
    """Training was interrupted (Ctrl-C, SIGINT): the message says at which step and where
    ``--resume`` continues; ``main`` prints it and exits 130."""


def _interrupted(workdir: str, run) -> Interrupted:
    """The line for a run interrupted while ``run`` (a RunWriter, or None before it opened)
    trained: the step it was at and the checkpoint ``--resume`` continues from."""
    resume = f"launchers.train --workdir={workdir} --resume"
    loop = getattr(run, "loop", None)
    if loop is None:
        return Interrupted(f"interrupted before training started; {resume} continues from "
                           "the run's last checkpoint (step 0 without one)")
    last = run.last_ckpt
    if last is None:
        return Interrupted(f"interrupted at step {loop.env_steps}; --resume continues from "
                           f"step 0 (no checkpoint was written yet): {resume}")
    return Interrupted(f"interrupted at step {loop.env_steps}; --resume continues from step "
                       f"{last} ({resume})")


def train(config, workdir: str, *, resume: bool = False, progress: bool = True) -> dict:
    """Trains (or resumes) the run in ``workdir``; returns final.json's content.

    Everything is checked and built (config ranges, environment, agent) before the first file
    is written, so a refused command leaves nothing behind; then the run directory's lock
    (``runs.RunLock``) is held until the end. A non-finite action, loss or parameter stops
    training (``common.RunFailed``) with ``latest.pt`` still the last finite checkpoint. A
    KeyboardInterrupt (Ctrl-C) raises ``Interrupted``, naming the step and the checkpoint
    ``--resume`` continues from. A finished run whose ``policy.pt`` is missing gets it back
    from ``latest.pt`` (``restore_policy``)."""
    if runs.is_finished(workdir) and not os.path.exists(runs.policy_checkpoint(workdir)):
        return restore_policy(config, workdir)
    built = prepare(config, workdir)
    if built is None:
        return _already_trained(workdir)
    env, agent = built
    # Nothing was written so far; from here on this process is the run's one writer.
    fresh = not os.path.exists(runs.config_path(workdir))
    os.makedirs(workdir, exist_ok=True)
    run = None
    try:
        with runs.RunLock(workdir):
            run = RunWriter(config, workdir, env, agent, resume=resume, progress=progress,
                            fresh=fresh)
            if run.final is not None:
                return run.final
            try:
                while not run.done:
                    run.loop.run(run.next_stop() - run.loop.env_steps)
                    run.at_stop()
            except NonFiniteError as err:
                raise run.diverged(err) from None
            return run.finish()
    except KeyboardInterrupt:
        # a second Ctrl-C during the clean-up: no traceback either; then the process's own
        # handler again (train may run in a process that goes on, e.g. a test runner's worker,
        # whose children would inherit an ignored SIGINT)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            if run is not None and getattr(run, "tb", None) is not None:
                run.tb.close()
        finally:
            signal.signal(signal.SIGINT, previous)
        raise _interrupted(workdir, run) from None


def restore_policy(config, workdir: str) -> dict:
    """A finished run (``final.json``) whose ``checkpoints/policy.pt`` is missing: rebuilds it
    from ``checkpoints/latest.pt`` (a finished run's is at its last step: the same networks
    ``finish`` saved) and says so; returns final.json's content. UserError, saying how to
    recover, when there is no ``latest.pt`` or it is not the finished run's last state."""
    final = runs.read_final(workdir)
    policy, ckpt = runs.policy_checkpoint(workdir), runs.latest_checkpoint(workdir)
    if not os.path.exists(ckpt):
        raise common.UserError(
            f"{workdir} finished training (final.json), but its trained policy {policy} is "
            f"missing and there is no {ckpt} to rebuild it from: the trained networks are "
            f"lost here; put back {policy} from a copy of the run (launchers.collect copies "
            "it), or train the run again in a new workdir")
    runs.check_config(config)
    try:
        env = runs.make_env(config, seed=int(config.seed))
        runs.check_memory(config, env)
        agent = runs.make_agent(config, env)
    except (ValueError, TypeError) as e:
        raise common.UserError(str(e)) from None
    with runs.RunLock(workdir):
        if os.path.exists(policy):  # another process rebuilt it meanwhile
            return _already_trained(workdir)
        state = _read_train_state(ckpt)
        counters = state["loop"].get("counters") or {}
        steps = state.get("env_steps", counters.get("env_steps"))
        redo = (f"put back {policy} from a copy of the run, or delete {runs.final_path(workdir)}"
                f" and run launchers.train --workdir={workdir} --resume (it trains on from the "
                "checkpoint and writes both again)")
        if steps != final["env_steps"]:
            raise common.UserError(
                f"{workdir}: {policy} is missing, and {ckpt} was written at env step {steps}, "
                f"not at the end of training ({runs.final_path(workdir)}: env step "
                f"{final['env_steps']}), so the policy cannot be rebuilt from it; " + redo)
        run_id, saved_id = runs.read_run_id(workdir), state.get("run_id")
        if saved_id is not None and run_id is not None and saved_id != run_id:
            raise common.UserError(
                f"{workdir}: {policy} is missing, and {ckpt} was written by run {saved_id}, "
                f"not by this run ({runs.run_id_path(workdir)}: {run_id}); " + redo)
        runs.check_trained_method(workdir, config, state["loop"].get("agent"), ckpt)
        try:
            agent.load_state_dict(state["loop"]["agent"])
        except checkpoint.CheckpointError as e:
            raise common.UserError(f"{ckpt}: {e}") from None
        checkpoint.save(policy, runs.policy_state(agent))
    print(f"{workdir}: {policy} was missing; rebuilt it from {ckpt} (env step {steps}, the "
          "run's last state)", file=sys.stderr)
    return final


class RunWriter:
    """One run directory while its run trains (under the caller's ``runs.RunLock``).

    Opening it refuses what ``train`` refuses, writes config.json, resumes the loop from
    ``latest.pt`` (``resume``) and opens metrics.csv and TensorBoard; ``final`` is final.json's
    content when another writer finished the run meanwhile. The trainer steps ``loop`` up to
    ``next_stop()`` (a log interval, a checkpoint or the end) and calls ``at_stop()`` there
    (progress line, interval row, checkpoint); ``finish()`` writes policy.pt and final.json.
    ``before_checkpoint`` is called before each checkpoint is taken (a population writes its
    members' optimizer state into them there).
    """

    def __init__(self, config, workdir: str, env, agent, *, resume: bool, progress: bool,
                 fresh: bool, before_checkpoint=None):
        self.config, self.workdir, self.agent = config, workdir, agent
        self.progress = progress
        self.before_checkpoint = before_checkpoint
        self.final = _refuse_or_finished(workdir, resume)  # another writer may have finished
        if self.final is not None:
            _already_trained(workdir)
            return
        wanted = runs.config_to_json(config)
        if fresh and os.path.exists(runs.config_path(workdir)) \
                and runs.completed(runs.read_run_config(workdir)) != wanted:
            # another process started this directory meanwhile, with another config
            raise common.UserError(f"{workdir} was started with another config; resume it "
                                   "without --config overrides")
        self.ckpt_path = ckpt_path = runs.latest_checkpoint(workdir)
        metrics_path = os.path.join(workdir, "metrics.csv")
        state = None
        if resume and os.path.exists(ckpt_path):
            # read and checked before anything is written: a checkpoint that is not this run's
            # latest one is refused with the directory as it was
            state = _read_train_state(ckpt_path)
            self.run_id = _check_resume(workdir, state, config, metrics_path)
        ckpt_dir = os.path.join(workdir, "checkpoints")
        for stale in files.remove_stale_temps(workdir) + files.remove_stale_temps(ckpt_dir):
            print(f"{workdir}: removed {os.path.basename(stale)} (left by an interrupted "
                  "write)", file=sys.stderr)
        os.makedirs(ckpt_dir, exist_ok=True)
        common.atomic_write_json(runs.config_path(workdir), wanted)

        self.recent = recent = collections.deque(maxlen=10)
        start_steps = 0
        self.last_ckpt = None
        self.metric_rows = 0  # rows in metrics.csv: each checkpoint records how many
        self.loop = loop = EnvironmentLoop(env, agent)
        if state is not None:
            try:
                loop.load_state_dict(state["loop"])
            except checkpoint.CheckpointError as e:
                raise common.UserError(f"{ckpt_path}: {e}") from None
            recent.extend(state["recent_returns"])
            start_steps = self.last_ckpt = loop.env_steps
            self.metric_rows = _truncate_metrics(metrics_path, start_steps)
            if self.run_id is None:  # a run directory from before run ids: it gets one now
                self.run_id = runs.write_run_id(workdir)
            print(f"{workdir}: resuming at step {start_steps}", file=sys.stderr)
        else:  # from step 0: a new run, with a new identity
            if os.path.exists(metrics_path):
                os.unlink(metrics_path)
            self.run_id = runs.write_run_id(workdir)
        self.code_starts = runs.record_code_start(workdir, start_steps)
        csv_log = self.csv_log = CsvLogger(metrics_path)
        tb = self.tb = _Tensorboard(os.path.join(workdir, "tb"), purge_step=start_steps or None)

        def on_episode(row):
            recent.append(row["task_return"])
            csv_log.write({"row": "episode", **row})
            self.metric_rows += 1
            tb.episode(row)

        loop.on_episode = on_episode
        self.total = int(config.total_steps)
        self.log_every = int(config.log_every)
        self.ckpt_every = int(config.checkpoint_every)
        self._t_int, self._steps_int = time.perf_counter(), loop.env_steps
        self.label = f"{config.task}/{config.method}/s{config.seed}"

    @property
    def done(self) -> bool:
        return self.loop.env_steps >= self.total

    def next_stop(self) -> int:
        """The env step of the next interval row, checkpoint or the end."""
        steps = self.loop.env_steps
        next_log = (steps // self.log_every + 1) * self.log_every
        next_ckpt = (steps // self.ckpt_every + 1) * self.ckpt_every
        return min(next_log, next_ckpt, self.total)

    def at_stop(self) -> None:
        """At ``next_stop()``: the interval row and progress line, the checkpoint."""
        loop, total = self.loop, self.total
        now = time.perf_counter()
        if loop.env_steps % self.log_every == 0 or loop.env_steps == total:
            sps = (loop.env_steps - self._steps_int) / max(now - self._t_int, 1e-9)
            recent = self.recent
            mean_ret = float(np.mean(recent)) if recent else float("nan")
            self.csv_log.write({"row": "interval", "env_steps": loop.env_steps,
                                "episode": loop.episodes, "steps_per_second": sps,
                                "recent_return": mean_ret, "wall_time": loop.wall_time})
            self.metric_rows += 1
            if self.progress:
                eta = (total - loop.env_steps) / max(sps, 1e-9)
                print(f"[{self.label}] {loop.env_steps}/{total} "
                      f"({100 * loop.env_steps / total:.0f}%)  {sps:.0f} steps/s  "
                      f"return(last {len(recent)}) {mean_ret:.2f}  eta {_format_eta(eta)}",
                      file=sys.stderr, flush=True)
            self._t_int, self._steps_int = now, loop.env_steps
        if loop.env_steps % self.ckpt_every == 0 or loop.env_steps == total:
            if self.before_checkpoint is not None:
                self.before_checkpoint()
            # what the checkpoint was written with, checked when a run resumes from it
            # (_check_resume): the run's identity, its env steps and its metric rows
            state = {"kind": TRAIN_STATE, "loop": loop.state_dict(),
                     "recent_returns": list(self.recent), "run_id": self.run_id,
                     "env_steps": loop.env_steps, "metric_rows": self.metric_rows}
            bad = _nonfinite_tensor(state["loop"]["agent"], "agent")
            if bad:  # never overwrite the last finite checkpoint with a diverged state
                raise NonFiniteError(loop.env_steps, bad[0], bad[1])
            checkpoint.save(self.ckpt_path, state)
            self.last_ckpt = loop.env_steps

    def diverged(self, err: NonFiniteError) -> common.RunFailed:
        """Closes the run after a divergence; the error to raise (diverged.json written)."""
        self.tb.close()
        return _diverged(self.workdir, err, self.last_ckpt)

    def finish(self) -> dict:
        """policy.pt, the final evaluation on the training task and final.json."""
        self.tb.close()
        config, workdir, agent, loop, recent = (self.config, self.workdir, self.agent,
                                                self.loop, self.recent)
        checkpoint.save(runs.policy_checkpoint(workdir), runs.policy_state(agent))
        returns = latent_returns(config, agent, int(config.final_episodes))
        # Fresh stochastic episodes, the kind of episode SMERL's gate judges: for SAC seed 0
        # their mean is R_SAC (launchers/runs.py: r_sac_record).
        stochastic = latent_episode_returns(config, agent, int(config.r_sac_episodes),
                                            deterministic=False)
        final = {"env_steps": loop.env_steps, "episodes": loop.episodes,
                 "latent_returns": returns, "mean_return": float(np.mean(returns)),
                 "best_return": float(np.max(returns)), "wall_time": loop.wall_time,
                 "stochastic_returns": [float(r) for r in stochastic.mean(axis=1)],
                 "stochastic_episode_returns": [[float(r) for r in row] for row in stochastic],
                 # mean task return of the last (up to) 10 stochastic training episodes (null
                 # when no episode ended: JSON has no NaN)
                 "training_return": float(np.mean(recent)) if recent else None,
                 "threshold": getattr(agent, "threshold", None),
                 # the code that trained it: the commit at the end, and at every (re)start
                 "code": runs.code_version(), "code_starts": self.code_starts}
        common.atomic_write_json(runs.final_path(workdir), final)
        if self.progress:
            print(f"[{self.label}] done: deterministic return per latent "
                  + ", ".join(f"{r:.2f}" for r in returns), file=sys.stderr)
        return final


def extend_config(workdir: str, overrides: dict[str, str]):
    """The config that continues the finished run in ``workdir`` to a larger budget (``--extend``
    with ``--config.total_steps=N``, N above the run's): its saved config with the new
    ``total_steps``. Refused (UserError) unless the run is finished, the command changes
    total_steps alone and upward, and ``checkpoints/latest.pt`` (the whole training state,
    written at the run's last step) is there to continue from."""
    if not runs.is_finished(workdir):
        raise common.UserError(f"--extend continues a finished run, and {workdir} has no "
                               f"{os.path.basename(runs.final_path(workdir))}: continue an "
                               "unfinished run with --resume")
    if set(overrides) != {"total_steps"}:
        others = sorted(set(overrides) - {"total_steps"})
        raise common.UserError("--extend takes --config.total_steps=N (the larger budget) and "
                               "no other override" + (f"; got {', '.join(others)}" if others
                                                      else ""))
    saved = runs.read_run_config(workdir)
    config = runs.config_from_json(saved)
    old = int(config.total_steps)
    config = common.apply_overrides(config, overrides)
    if int(config.total_steps) <= old:
        raise common.UserError(f"--extend needs a budget above the run's: {workdir} was trained "
                               f"for {old} env steps, this command asks for "
                               f"{config.total_steps}")
    ckpt = runs.latest_checkpoint(workdir)
    if not os.path.exists(ckpt):
        raise common.UserError(f"{workdir} cannot be extended: {ckpt}, its training state at "
                               "the end (replay buffer, optimizers, random generators), is not "
                               "there (launchers.collect does not copy it); train the larger "
                               "budget in a new workdir")
    return config


def extend(config, workdir: str, *, progress: bool = True) -> dict:
    """Continues the finished run in ``workdir`` to ``config.total_steps`` (``extend_config``):
    its final.json, policy.pt and evaluations are kept under the old budget's name
    (``final.<steps>.json``, ``checkpoints/policy.<steps>.pt``, ``eval.<steps>/``), then it
    resumes from ``latest.pt``. Resuming is bit-exact and nothing a run computes depends on its
    budget (the replay buffer never wraps below it: smerl_dmc/replay.py), so the result equals
    a run trained to the larger budget in one piece (tests/test_run_safety.py); where the old
    budget is not a multiple of ``log_every`` / ``checkpoint_every``, metrics.csv also keeps
    the interval row written at the old end."""
    with runs.RunLock(workdir):
        final = runs.read_final(workdir)
        old = int(final["env_steps"])
        moves = [(runs.final_path(workdir),
                  os.path.join(workdir, f"final.{old}.json")),
                 (runs.policy_checkpoint(workdir),
                  os.path.join(workdir, "checkpoints", f"policy.{old}.pt")),
                 (os.path.join(workdir, "eval"), os.path.join(workdir, f"eval.{old}"))]
        for _, dst in moves:
            if os.path.exists(dst):
                raise common.UserError(f"{dst} exists: {workdir} was extended from {old} env "
                                       "steps before; move it away first")
        # final.json last: until it moves, the directory still reads as the finished run
        for src, dst in moves[1:] + moves[:1]:
            if os.path.exists(src):
                os.replace(src, dst)
    print(f"{workdir}: extending from {old} to {config.total_steps} env steps (the "
          f"{old}-step results are kept as final.{old}.json, checkpoints/policy.{old}.pt, "
          f"eval.{old}/)", file=sys.stderr)
    return train(config, workdir, resume=True, progress=progress)


def define_flags() -> None:
    """Command-line flags; defined only when this module is the program (not when imported)."""
    flags.DEFINE_string("task", None, "task name (tasks.TASKS)")
    flags.DEFINE_string("method", None, "method name: " + ", ".join(configs.ALL_METHODS))
    flags.DEFINE_integer("seed", None, "run seed (every random source derives from it)")
    flags.DEFINE_string("workdir", None, "run directory")
    flags.DEFINE_bool("resume", False, "continue a killed run from its latest checkpoint")
    flags.DEFINE_bool("progress", True, "print a progress line every log interval")
    flags.DEFINE_bool("extend", False, "continue a finished run to a larger budget, "
                      "--config.total_steps=N, from its kept checkpoints/latest.pt")


def run_config(workdir: str, task: str | None, method: str | None, seed: int | None,
               overrides: dict[str, str]):
    """The config a run trains with: the saved one of an existing run directory (the command
    must agree with it), or the preset of (task, method) with ``seed`` and ``overrides``."""
    if os.path.exists(runs.config_path(workdir)):
        saved = runs.read_run_config(workdir)
        for name in ("task", "method", "seed"):
            given = {"task": task, "method": method, "seed": seed}[name]
            if given is not None and given != saved[name]:
                raise common.UserError(f"{workdir} holds a run with {name}={saved[name]!r}, "
                                       f"not {given!r}")
        config = runs.config_from_json(saved)
        if runs.is_finished(workdir):  # (not retrained: its policy is all there is to check)
            runs.check_finished_policy(workdir, config)
        if overrides:
            config = common.apply_overrides(config, overrides)
            if runs.is_finished(workdir):
                # not retrained: the overrides must be what it was trained with
                common.check_saved_config(workdir, saved, config, overrides)
            elif runs.config_to_json(config) != runs.completed(saved):
                raise common.UserError(f"{workdir} was started with another config; "
                                       "resume it without --config overrides")
    else:
        if task is None or method is None:
            raise common.UserError("--task and --method are required for a new run")
        import tasks

        common.check_choice("task", task, tasks.TASKS)
        common.check_choice("method", method, configs.ALL_METHODS)
        config = configs.get_config(task, method)
        config.seed = int(seed or 0)
        config = common.apply_overrides(config, overrides)
    return config


def main(argv, overrides: dict[str, str]):
    """``overrides``: the command line's ``--config.KEY=text`` (common.main_with_errors)."""
    del argv  # (positional arguments are refused by common.main_with_errors)
    if not FLAGS.workdir:
        raise common.UserError("--workdir is required")
    workdir = FLAGS.workdir
    if os.path.exists(workdir) and not os.path.isdir(workdir):
        raise common.UserError(f"--workdir {workdir} exists and is not a directory")
    if FLAGS.seed is not None and not 0 <= FLAGS.seed <= runs.MAX_SEED:
        raise common.UserError(f"--seed={FLAGS.seed} is out of range; valid: 0..{runs.MAX_SEED}")
    try:
        if FLAGS.extend:
            extend(extend_config(workdir, overrides), workdir, progress=FLAGS.progress)
            return
        config = run_config(workdir, FLAGS.task, FLAGS.method, FLAGS.seed, overrides)
        train(config, workdir, resume=FLAGS.resume, progress=FLAGS.progress)
    except KeyboardInterrupt:  # before the run directory was touched
        print("interrupted before training started; nothing was written", file=sys.stderr)
        sys.exit(130)
    except Interrupted as e:
        print(e, file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    define_flags()
    common.main_with_errors(main, config_overrides=True)
