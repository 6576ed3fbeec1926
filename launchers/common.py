"""Shared launcher plumbing: ``--config.X=...`` overrides, run directories, clean failures.

Every launcher is one absl process. A user error (unknown task, method, perturbation or config
key, a missing or foreign workdir) ends in one ``error: ...`` line naming what is valid and exit
code 2, with nothing half-written (files are written to a temp name and renamed); a run that
fails once started (training diverged, a full or read-only disk) ends in one line and exit code
1. What every failure prints and leaves behind: docs/errors.md.

Config entry point: ``main_with_errors(main, config_overrides=True)`` pulls every
``--config.KEY=VALUE`` (or ``--config.KEY VALUE``) out of the command line and calls
``main(argv, overrides)`` with them as one ``{KEY: text}`` dict, in command-line order; that dict
is the only form overrides travel in (to subprocesses as ``--config.KEY=text`` again), and
``apply_overrides`` applies it to a run's ConfigDict, parsing each text by the type of the
field it replaces. ``config.env`` also takes the options of the run's task (``tasks.options``,
e.g. ``--config.env.robot=gym``).

No launcher ignores a ``--config.X``: the ones that train (train, sweep, reproduce) validate every
override against the config of each run before anything runs, the others
(``main_with_errors(main)``, which calls ``main(argv)``) refuse any override in one line.
"""

from __future__ import annotations

import ast
import json
import math
import os
import sys
from collections.abc import Callable

from absl import app

from smerl_dmc import files

CONFIG_PREFIX = "--config."


class UserError(Exception):
    """A mistake in the command line or the run directory: reported in one line, exit code 2."""


class RunFailed(Exception):
    """A run that started and could not go on (training diverged): one line, exit code 1."""


def split_config_overrides(argv: list[str]) -> tuple[list[str], dict[str, str]]:
    """Pulls ``--config.a.b=value`` (or ``--config.a.b value``) out of argv."""
    rest, overrides = [argv[0]], {}
    i = 1
    while i < len(argv):
        arg = argv[i]
        if arg.startswith(CONFIG_PREFIX):
            key = arg[len(CONFIG_PREFIX):]
            if "=" in key:
                key, value = key.split("=", 1)
            elif i + 1 < len(argv):
                value = argv[i + 1]
                i += 1
            else:
                raise UserError(f"{arg} needs a value")
            overrides[key] = value
        else:
            rest.append(arg)
        i += 1
    return rest, overrides


def _parse_value(text: str, current, key: str):
    """``text`` as a value of the kind of ``current`` (a setting's preset value), parsed like
    an agent field of that kind (``smerl_dmc.fields.parse``); a setting that is None takes a
    Python literal or the text."""
    from smerl_dmc import fields

    if current is None:
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError):
            return text
    if isinstance(current, (tuple, list)):
        first = type(current[0]) if current else str
        kind = fields.Kind(first if first in (bool, int, float, str) else str, sequence=True)
    elif isinstance(current, (bool, int, float)):
        kind = fields.Kind(type(current))
    else:
        return text
    try:
        value = fields.parse(text, kind, key)
    except ValueError as e:
        raise UserError(str(e)) from None
    return type(current)(value) if kind.sequence else value


def apply_overrides(config, overrides: dict[str, str]):
    """Applies dotted overrides to a ConfigDict; an unknown key names the valid ones."""
    for key, text in overrides.items():
        node = config
        parts = key.split(".")
        for depth, part in enumerate(parts):
            valid = sorted(node.keys())
            if depth == 1 and parts[0] == "env" and len(parts) == 2 and part not in valid:
                # config.env holds extra tasks.load options: any option the task lists
                # (e.g. --config.env.robot=gym) may be set, with the task's default's type
                env_options = _task_options(config)
                if part in env_options:
                    with node.unlocked():
                        node[part] = _parse_value(text, env_options[part], key)
                    break
                valid = sorted(set(valid) | set(env_options))
            if part not in valid:
                where = "config." + ".".join(parts[:depth]) if depth else "config"
                raise UserError(f"unknown config key config.{key}; valid keys of {where}: "
                                + ", ".join(valid))
            if depth == len(parts) - 1:
                if hasattr(node[part], "keys"):
                    raise UserError(f"config.{key} is a group of settings, not a value; set "
                                    f"one of its keys (--config.{key}.KEY=...): "
                                    + ", ".join(sorted(node[part].keys())))
                value = _parse_setting(config, parts, text, node[part], key)
                try:
                    with node.unlocked():
                        node[part] = value
                except (TypeError, ValueError) as e:
                    raise UserError(f"config.{key}: cannot set {text!r} ({e})") from None
            else:
                node = node[part]
                if not hasattr(node, "keys"):
                    raise UserError(f"config.{'.'.join(parts[:depth + 1])} is not a group")
    return config


def _parse_setting(config, parts: list[str], text: str, current, key: str):
    """``text`` as the value of the setting ``parts`` of ``config``: an ``agent.X`` by the
    annotation of field X of the method's agent config class (smerl_dmc/fields.py: one source
    of truth for what each agent setting holds, None where it allows it); any other setting
    by the kind of its current value."""
    kind = _agent_field_kind(config, parts)
    if kind is None:
        return _parse_value(text, current, key)
    from smerl_dmc import fields

    try:
        value = fields.parse(text, kind, key)
    except ValueError as e:
        raise UserError(str(e)) from None
    if isinstance(value, tuple) and isinstance(current, list):
        return list(value)  # (a config read back from JSON holds lists)
    return value


def _agent_field_kind(config, parts: list[str]):
    """The ``fields.Kind`` of ``agent.X`` (``parts == ["agent", X]``); None for any other
    setting, or where the method is unknown (its own check reports it)."""
    if len(parts) != 2 or parts[0] != "agent":
        return None
    import agents
    from smerl_dmc import fields

    try:
        return fields.kinds(agents.config_class(config.method)).get(parts[1])
    except (ValueError, AttributeError, KeyError):
        return None


def _task_options(config) -> dict:
    """The tasks.load options of the config's task (``tasks.options``), without backend's
    special role; {} where the task is unknown (its own check reports it)."""
    import tasks

    try:
        return tasks.options(config.task)
    except (ValueError, AttributeError, KeyError):
        return {}


def has_key(config, key: str) -> bool:
    """Whether the dotted ``key`` names a field of ``config`` (a ConfigDict or a dict)."""
    node = config
    for part in key.split("."):
        if not hasattr(node, "keys") or part not in node.keys():
            return False
        node = node[part]
    return True


def lookup(data, key: str):
    """The value of a dotted ``key`` in nested dicts (KeyError when absent)."""
    for part in key.split("."):
        if not hasattr(data, "keys"):
            raise KeyError(key)
        data = data[part]
    return data


def check_saved_config(workdir: str, saved: dict, config, keys) -> None:
    """Refuses ``workdir`` when its saved config.json differs from ``config`` in one of ``keys``
    (the keys a command overrides; defaults changed in code since the run are not compared)."""
    fresh = json.loads(config.to_json())
    for key in sorted(keys):
        try:
            want = lookup(fresh, key)
        except KeyError:
            continue
        try:
            have = lookup(saved, key)
        except KeyError:
            have = "<missing>"
        if have != want:
            raise UserError(f"{workdir} was trained with config.{key}={have!r}, this command "
                            f"asks for {want!r}; use another directory or the same value")


def atomic_write_text(path: str, text: str) -> None:
    """Writes ``text`` to ``path`` atomically (``smerl_dmc.files.atomic_open``: a temporary file
    beside it renamed over it; permissions follow the umask)."""
    with files.atomic_open(path, "w") as f:
        f.write(text)


def json_safe(obj):
    """``obj`` with every NaN or infinite float replaced by None: JSON has no NaN, and a file
    holding a bare ``NaN`` is not JSON (other readers refuse it)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def atomic_write_json(path: str, obj) -> None:
    """Writes ``obj`` as JSON atomically; non-finite floats are written as null."""
    atomic_write_text(path, json.dumps(json_safe(obj), indent=2, sort_keys=True,
                                       allow_nan=False) + "\n")


def read_json(path: str, what: str, advice: str):
    """The JSON content of ``path``; a file that is not valid JSON raises UserError naming it,
    ``what`` it should hold and what to do (``advice``)."""
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path} is not valid JSON ({e}); it should hold {what}; "
                        f"{advice}") from None


def read_run_config(workdir: str) -> dict:
    path = os.path.join(workdir, "config.json")
    if not os.path.isdir(workdir):
        raise UserError(f"workdir {workdir} does not exist")
    if not os.path.exists(path):
        raise UserError(f"{workdir} is not a smerl_dmc run directory (no config.json)")
    try:
        with open(path) as f:
            cfg = json.load(f)
    except json.JSONDecodeError as e:
        raise UserError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(cfg, dict) or cfg.get("format") != "smerl_dmc.run/1":
        raise UserError(f"{workdir} is not a smerl_dmc run directory (foreign config.json)")
    return cfg


def allocation_failure(err: BaseException) -> str | None:
    """The allocator's one-line message when ``err`` is a failed allocation (MemoryError,
    torch's "can't allocate memory" / CUDA out of memory), else None."""
    if isinstance(err, MemoryError):
        return str(err).strip().splitlines()[0] if str(err).strip() else "MemoryError"
    text = str(err)
    if isinstance(err, RuntimeError) and ("allocate" in text or "out of memory" in text):
        lines = [line.strip() for line in text.splitlines() if line.strip()]
        return next((line for line in lines if "allocate" in line or "memory" in line),
                    lines[0] if lines else "out of memory")
    return None


def check_choice(kind: str, value: str, valid) -> str:
    if value not in valid:
        raise UserError(f"unknown {kind} {value!r}; valid: {', '.join(valid)}")
    return value


def main_with_errors(main: Callable[..., None], *, config_overrides: bool = False,
                     argv: list[str] | None = None) -> None:
    """``app.run`` with ``--config.X`` overrides and one-line user errors (exit code 2); every
    launcher takes flags only, so a positional argument is such an error.

    ``config_overrides``: whether this launcher takes overrides; it is then called as
    ``main(argv, overrides)`` (validating them is its job). A launcher that does not is called
    as ``main(argv)``, and any ``--config.X`` is refused before it runs, naming the key.
    ``argv``: the command line (default ``sys.argv``); given, the flags are parsed and
    ``main`` called in this process without absl's ``app.run`` (``run_in_process``)."""
    in_process = argv is not None
    argv = list(sys.argv if argv is None else argv)
    try:
        argv, overrides = split_config_overrides(argv)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    program = os.path.splitext(os.path.basename(argv[0]))[0]

    def wrapped(argv):
        try:
            if len(argv) > 1:
                raise UserError(f"unexpected arguments: {' '.join(argv[1:])}")
            if config_overrides:
                main(argv, overrides)
                return
            if overrides:
                raise UserError(f"{program} takes no --config overrides (got --config."
                                f"{next(iter(overrides))}); use its flags")
            main(argv)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)
        except RunFailed as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(1)
        except (MemoryError, RuntimeError) as e:  # the machine ran out of memory
            failure = allocation_failure(e)
            if failure is None:
                raise
            print(f"error: out of memory: {failure} (the files written before are kept; "
                  "--resume continues from the last checkpoint once there is room)",
                  file=sys.stderr)
            sys.exit(1)
        except OSError as e:  # a full or read-only disk, a missing permission
            if not e.strerror:
                raise
            where = f"{e.filename}: " if e.filename else ""
            print(f"error: {where}{e.strerror} (the files written before are kept; the run "
                  "directory's files are never half-written)", file=sys.stderr)
            sys.exit(1)

    if in_process:
        wrapped(parse_flags(argv))
        return
    app.run(wrapped, argv=argv, flags_parser=parse_flags)


def run_in_process(module: str, args: list[str]) -> tuple[int, str, str]:
    """``python -m launchers.<module> *args`` in this process: ``(exit code, stdout, stderr)``.

    The launcher's flags are defined for the call and removed after it, so calls of different
    launchers (whose flags share names) follow one another in one process; its exit code is the
    one the command would give (a ``SystemExit``'s; 0 when it returns). What its worker
    processes print (a parallel evaluation's) goes to this process's own output, not into the
    strings returned."""
    import contextlib
    import importlib
    import inspect
    import io

    from absl import flags

    launcher = importlib.import_module(f"launchers.{module}")
    before = set(flags.FLAGS)
    out, err = io.StringIO(), io.StringIO()
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            defined = launcher.define_flags()
            if getattr(launcher, "FLAGS", None) is None:  # (sweep keeps define_flags' value)
                launcher.FLAGS = defined
            takes_overrides = len(inspect.signature(launcher.main).parameters) == 2
            try:
                main_with_errors(launcher.main, config_overrides=takes_overrides,
                                 argv=[f"launchers/{module}.py", *args])
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        for name in set(flags.FLAGS) - before:
            delattr(flags.FLAGS, name)
        flags.FLAGS.unparse_flags()
    return code, out.getvalue(), err.getvalue()


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing, with every parsing error (an unknown or misspelled flag, a value
    of the wrong kind or out of an enum, a missing required flag, a failed validator) ending
    in one ``error: ...`` line and exit code 2, like every other wrong command (absl's own
    parser prints two lines and exits 1)."""
    from absl import flags

    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        message = " ".join(str(e).split())  # (absl's messages may span lines)
        name = os.path.splitext(os.path.basename(argv[0]))[0] if argv else "launcher"
        print(f"error: {message} (python -m launchers.{name} --helpshort lists the flags)",
              file=sys.stderr)
        sys.exit(2)
