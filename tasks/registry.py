"""``tasks.load``: the registry of task specs, perturbations, level grids and options.

Every task is a ``TaskSpec`` (tasks/specs.py) defined in its task module and listed in that
module's ``SPECS``; ``SPECS`` here is ``{name: spec}``, in ``TASKS`` order.
"""

from __future__ import annotations

import numpy as np

from tasks import adversary as adversary_hooks
from tasks import environment, locomotion, navigation, perturbations
from tasks.robots import ROBOT_KINDS
from tasks.specs import TaskSpec

#: ``{name: TaskSpec}``, every task of the suite
SPECS: dict[str, TaskSpec] = {s.name: s for s in navigation.SPECS + locomotion.SPECS}
TASKS = tuple(SPECS)
PERTURBATIONS = {name: s.perturbations for name, s in SPECS.items()}

BACKENDS = ("fast", "composer")
_ENV_CLASSES = {"fast": environment.FastEnvironment, "composer": environment.ComposerEnvironment}

#: options every task accepts, with defaults
COMMON_OPTIONS = {"backend": "fast"}
#: options of the tasks with more than one robot kind (the locomotion tasks), with defaults:
#: ``robot`` is ``"dm"`` (dm_control.suite's robots) or ``"gym"`` (the Gym models of the
#: paper's code; tasks/robots.py, docs/tasks.md)
ROBOT_TASKS = tuple(name for name, s in SPECS.items() if s.robot_option)
#: options that shape a task's world, with their defaults (``None``: the default world). They
#: are kept out of ``options()`` (the options a run records with its evaluations): a world of
#: one's own is for testing committed policies, not a training or evaluation setting. nav2d:
#: ``start`` (x, y) and ``boxes`` (tasks/navigation.py ``parse_start``, ``parse_boxes``).
WORLD_OPTIONS = {"nav2d": {"start": None, "boxes": None}}


def spec(name: str) -> TaskSpec:
    """The ``TaskSpec`` of task ``name`` (ValueError naming the valid tasks)."""
    _check_name(name)
    return SPECS[name]


def _check_name(name):
    if name not in SPECS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")


def _check_perturbation(name, perturbation):
    valid = SPECS[name].perturbations
    if perturbation not in valid:
        raise ValueError(
            f"unknown perturbation {perturbation!r} for task {name!r}; valid perturbations: "
            f"{', '.join(valid)} (or None)")


def _check_seed(seed):
    """``seed`` as load takes it: None, an integer in [0, 2**32) or a RandomState; anything
    else is a ValueError saying so (not numpy's casting message)."""
    if seed is None or isinstance(seed, np.random.RandomState):
        return seed
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) \
            or not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed must be None, an integer in [0, 2**32) or a "
                         f"numpy.random.RandomState; got {seed!r}")
    return int(seed)


def _check_robot(name, robot):
    task = SPECS[name]
    if robot is None:
        return task.default_robot
    if robot == "dm" and not task.robot_option:
        return "dm"  # (nav2d's point: only the default grids)
    if not task.robot_option:
        raise ValueError(f"task {name!r} has no robot option; tasks with one: "
                         f"{', '.join(ROBOT_TASKS)}")
    if robot not in task.robots:
        raise ValueError(f"unknown robot {robot!r}; valid robots: "
                         f"{', '.join(k for k in ROBOT_KINDS if k in task.robots)}")
    return robot


def levels(name: str, perturbation: str, robot: str | None = None) -> np.ndarray:
    """The paper's level grid for (task, perturbation) on ``robot`` (default: the task's
    ``default_robot``, as ``load``; ``"dm"``: the hopper's obstacle heights scaled to the dm
    hopper; ``"gym"``: the paper's, unscaled); see docs/tasks.md."""
    _check_name(name)
    _check_perturbation(name, perturbation)
    robot = _check_robot(name, robot)
    return SPECS[name].grid(perturbation, robot)


def reference_returns(name: str, perturbation: str, levels) -> dict | None:
    """Exact best returns behind a level grid where the task knows them (the nav2d barrier:
    ``{"train_optimum", "passing_optimum": [per level], "source"}``), else None."""
    _check_name(name)
    _check_perturbation(name, perturbation)
    cls = perturbations.PERTURBATION_CLASSES[perturbation]
    fn = getattr(cls, "reference_returns", None)
    return None if fn is None else fn([float(x) for x in levels])


def options(name: str, perturbation: str | None = None) -> dict:
    """The keyword options ``load`` accepts for (task, perturbation), with their defaults."""
    _check_name(name)
    opts = dict(COMMON_OPTIONS)
    if SPECS[name].robot_option:
        opts["robot"] = SPECS[name].default_robot
    if perturbation is not None:
        _check_perturbation(name, perturbation)
        opts.update(perturbations.PERTURBATION_CLASSES[perturbation].OPTIONS)
    return opts


def world_options(name: str) -> dict:
    """The world-shaping keyword options ``load`` accepts for task ``name`` (besides
    ``options(name, perturbation)``), with their defaults: nav2d's ``start`` and ``boxes``."""
    _check_name(name)
    return dict(WORLD_OPTIONS.get(name, {}))


def load(name: str, *, perturbation: str | None = None, level: float = 0.0,
         seed: int | np.random.RandomState | None = None, adversary: float | None = None,
         **options_):
    """Builds a task's environment, optionally with one perturbation at ``level``.

    Args:
      name: one of ``TASKS``.
      perturbation: ``None`` or one of ``PERTURBATIONS[name]``.
      level: the perturbation's level, inside the range of ``levels(name, perturbation)``
        (values between grid points are allowed); must be 0 without a perturbation.
      seed: seed (or RandomState) of the environment's random number generator (initial
        states). ``None``: seeded from the OS.
      **options_: ``backend`` (``'fast'``, default, or ``'composer'``); locomotion tasks:
        ``robot`` (``'gym'``, default: the Gym model of the official code, which every paper
        preset trains and evaluates; ``'dm'``: dm_control.suite's robot, with its level grids
        ``levels(name, perturbation, 'dm')``; ``spec(name).default_robot``); force: ``mode``
        (``'pulse'``: steps 10..15, default; ``'sustained'``: steps 10..end; ``'constant'``:
        steps 1..end of every episode, the official effective test) and ``scale``
        (overrides the per-robot calibration); wall: ``layout`` (``'center'``, ``'offset'``,
        ``'u'``). ``options(name, perturbation)`` lists them. nav2d's world
        (``world_options(name)``): ``start`` ((x, y) inside the arena; default (0, 0)) and
        ``boxes`` (static boxes, each ``{"center": (x, y), "half_size": (hx, hy), "angle": a}``
        in radians; docs/tasks.md "Test worlds"). The barrier and the walls stay on the default
        start-goal line whatever ``start`` is.
      adversary: ``None`` (default) or the force bound (N) of a RARL adversary hook installed
        as ``env.adversary`` (tasks/adversary.py; training environments of RARL only).

    Returns:
      A ``dm_env.Environment`` with the extras of docs/interfaces.md.

    Raises:
      ValueError: unknown name, perturbation or option, a level outside the grid's range, a bad
        option value. The message names the valid choices.
    """
    _check_name(name)
    if perturbation is not None:
        _check_perturbation(name, perturbation)
    valid = options(name, perturbation)
    world_valid = world_options(name)
    world = {k: options_.pop(k) for k in list(options_) if k in world_valid}
    world = {k: v for k, v in world.items() if v is not None}
    unknown = sorted(set(options_) - set(valid))
    if unknown:
        raise ValueError(
            f"unknown option(s) {', '.join(unknown)} for task {name!r} with perturbation "
            f"{perturbation!r}; valid options: {', '.join(sorted({*valid, *world_valid}))}")
    opts = {**valid, **options_}
    backend = opts.pop("backend")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends: {', '.join(BACKENDS)}")
    robot = _check_robot(name, opts.pop("robot", None))
    if perturbation is None:
        level = perturbations.parse_level(level)
        if level != 0.0:
            raise ValueError(
                f"level={level} given without a perturbation; choose one of "
                f"{', '.join(SPECS[name].perturbations)}")
    else:
        level = perturbations.check_level(SPECS[name], perturbation, level, robot)
    # (a world option: the task class built with it; none: the default build, unchanged)
    task = SPECS[name].task_class(**world) if world else SPECS[name].build(robot)
    hook = None
    if perturbation is not None:
        hook = perturbations.PERTURBATION_CLASSES[perturbation](task, level, **opts)
    if adversary is not None:
        adversary_hook = adversary_hooks.AdversaryHook(task, adversary)  # validates the bound
    env = _ENV_CLASSES[backend](task, task_name=name, perturbation=hook,
                                random_state=_check_seed(seed))
    env.adversary = None
    if adversary is not None:
        adversary_hook.install(env)
        env.adversary = adversary_hook
    return env
