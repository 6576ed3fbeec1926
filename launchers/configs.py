"""The paper's hyper-parameters per task and method, as ml_collections ConfigDicts.

``get_config(task, method)`` is what ``launchers.train`` runs; every field can be overridden on the
command line as ``--config.X=...`` (e.g. ``--config.total_steps=20000``,
``--config.agent.alpha=1.0``, ``--config.agent.r_sac=-6.5``). Sources: appendix Tables 2-3 and the
official code (docs/agents.md): budgets nav2d 50k, cheetah_goal 200k, walker/hopper 1M env steps;
2×256 ReLU (nav2d 2×32), batch 256 (nav2d 128), τ 0.005 (nav2d 0.01), ε = 0.1·|R_SAC| (nav2d
0.05), α = 10 for SMERL and 0.5 for SAC+DIAYN, Adam 3e-4, γ 0.99, one update per env step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import ml_collections

import agents
import tasks
from launchers import methods


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How the paper trains and evaluates one task: its protocol row. The task's own facts
    (episode length, robots and their adversary bound, level grids) are its spec,
    ``tasks.spec(task)``; adding a task touches its task module and one row here.

    Fields:
      budget: env steps of training (SAC, SMERL, ...; a method may train a multiple of it,
        its ``budget_factor`` in launchers/methods.py: RARL 5x).
      checkpoint_every: env steps between checkpoints.
      eval_conditions: condition name -> (perturbation, tasks.load options). Each condition is
        evaluated over the perturbation's level grid into eval/<name>.json; reproduce and
        ``launchers.evaluate --perturbation=all`` evaluate all of them, in this order.
      record: the recorded perturbed world of ``launchers.reproduce``: (an evaluation
        condition or ``force``, a level).
      agent: per-task agent overrides of the continuous-control defaults in
        agents.DiversityConfig.
      rarl: per-task overrides of agents.RarlConfig's defaults (RARL's adversary bound is the
        robot's, its episode length the task's: both from ``tasks.spec(task)``).
      env: the tasks.load options of training and evaluation (``config.env``): the robot kind
        of a task with more than one (docs/tasks.md: which robot the presets use and why).
    """

    budget: int
    checkpoint_every: int
    eval_conditions: Mapping[str, tuple[str, Mapping[str, Any]]]
    record: tuple[str, float]
    agent: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    rarl: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    env: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def robot(self) -> str:
        """The robot kind the preset trains and evaluates."""
        return self.env.get("robot", "dm")

    def check(self, task: str) -> None:
        """ValueError unless every condition names a perturbation and options of ``task``."""
        for name, (perturbation, options) in self.eval_conditions.items():
            try:
                valid = tasks.options(task, perturbation)
            except ValueError as e:
                raise ValueError(f"protocol of {task!r}, condition {name!r}: {e}") from None
            unknown = sorted(set(options) - set(valid))
            if unknown:
                raise ValueError(f"protocol of {task!r}, condition {name!r}: unknown option(s) "
                                 f"{', '.join(unknown)}; valid options: {', '.join(valid)}")


def _locomotion_conditions() -> dict[str, tuple[str, dict]]:
    """The locomotion tasks' conditions, the paper's Figure 5 columns: the obstacle, the force
    test the official code effectively ran (a constant torque on every step of every episode:
    it writes ``qfrc_applied`` and never clears it), the force pulse the paper describes (steps
    10..15) and the dead motors (docs/tasks.md)."""
    return {
        "obstacle": ("obstacle", {}),
        "force_constant": ("force", {"mode": "constant"}),
        "force_pulse": ("force", {"mode": "pulse"}),
        "motor": ("motor", {}),
    }


PROTOCOLS = {
    "nav2d": Protocol(
        budget=50_000, checkpoint_every=5_000, agent=dict(agents.PAPER_NAV2D),
        rarl=dict(batch_size=1000, hidden_sizes=(32, 32)),
        # the barrier at D = 0.1 m, which stops a straight line; the best untouched detour
        # costs 0.94 (docs/tasks.md)
        record=("barrier_plus", 0.1),
        eval_conditions={
            # the barrier from either side of the start-goal line (latents come in mirror
            # bundles)
            "barrier_plus": ("barrier", {"side": "+"}),
            "barrier_minus": ("barrier", {"side": "-"}),
            # the walls: most of their levels cost far more than ε to pass (the harder regime)
            "wall": ("wall", {"layout": "center"}),
            "wall_offset": ("wall", {"layout": "offset"}),
            "wall_u": ("wall", {"layout": "u"}),
        }),
    # The paper's robots: Gym's half_cheetah, walker2d and hopper (tasks/robots.py). The dm
    # robots remain options (--config.env.robot=dm) but are a different benchmark: the dm
    # cheetah's floor grips at friction 1.0 against 0.4, its contacts and joint limits are stiff
    # against Gym's soft ones, and the dm walker and hopper cannot do the task (docs/tasks.md).
    "cheetah_goal": Protocol(budget=200_000, checkpoint_every=20_000,
                             eval_conditions=_locomotion_conditions(), record=("obstacle", 0.2),
                             env={"robot": "gym"}),
    "walker_velocity": Protocol(budget=1_000_000, checkpoint_every=50_000,
                                eval_conditions=_locomotion_conditions(), record=("force", 50.0),
                                env={"robot": "gym"}),
    "hopper_velocity": Protocol(budget=1_000_000, checkpoint_every=50_000,
                                eval_conditions=_locomotion_conditions(), record=("force", 50.0),
                                env={"robot": "gym"}),
}
if set(PROTOCOLS) != set(tasks.TASKS):
    raise ValueError(f"launchers/configs.py PROTOCOLS must have one row per task: tasks without "
                     f"one: {sorted(set(tasks.TASKS) - set(PROTOCOLS))}; rows without a task: "
                     f"{sorted(set(PROTOCOLS) - set(tasks.TASKS))}")
for _task, _row in PROTOCOLS.items():
    _row.check(_task)

# Views by field, in tasks.TASKS order.
BUDGETS = {t: PROTOCOLS[t].budget for t in tasks.TASKS}
TASK_AGENT = {t: PROTOCOLS[t].agent for t in tasks.TASKS}
EVAL_CONDITIONS = {t: PROTOCOLS[t].eval_conditions for t in tasks.TASKS}
#: the tasks' episode lengths (their specs')
EPISODE_STEPS = {t: tasks.spec(t).episode_steps for t in tasks.TASKS}


def eval_conditions(task: str) -> dict[str, tuple[str, dict]]:
    """The task's evaluation conditions, ``{name: (perturbation, options)}`` (a copy)."""
    if task not in PROTOCOLS:
        raise ValueError(f"unknown task {task!r}; valid: {', '.join(PROTOCOLS)}")
    return {name: (pert, dict(opts))
            for name, (pert, opts) in PROTOCOLS[task].eval_conditions.items()}


def resolve_condition(task: str, name: str, force_mode: str = "constant") -> str:
    """The evaluation condition ``name`` stands for: a condition name is itself; the plain
    perturbation name ``force`` is an alias of ``force_<force_mode>`` (a run's
    ``config.eval.force_mode``). Anything else raises ValueError naming the valid choices."""
    conditions = eval_conditions(task)
    if name in conditions:
        return name
    alias = f"force_{force_mode}"
    if name == "force" and alias in conditions:
        return alias
    hint = f" (or force = {alias})" if alias in conditions else ""
    raise ValueError(f"unknown evaluation condition {name!r} for {task}; valid: "
                     f"{', '.join(conditions)}{hint}")


# The level axis of each perturbation in the report's figures (a condition takes its
# perturbation's: force_constant and force_pulse read force's; launchers/report.py).
PERTURBATION_XLABEL = {
    "obstacle": "obstacle height (m)", "force": "force magnitude (level)",
    "motor": "motor-failure duration (steps)", "wall": "wall half-length",
    "barrier": "barrier reach D across the start-goal line (m)",
}
ALL_METHODS = methods.ALL_METHODS


def agent_config(task: str, method: str, **overrides) -> dict:
    """The agent section: the method's preset, the task's paper values, then ``overrides``."""
    if methods.get(method).family == agents.RARL:  # RARL's preset is per task (agents/rarl.py)
        return agents.rarl_config(
            task, adversary_bound=tasks.spec(task).robot(PROTOCOLS[task].robot).adversary.bound,
            max_episode_steps=EPISODE_STEPS[task],
            **{**PROTOCOLS[task].rarl, **overrides}).to_dict()
    values = {**TASK_AGENT[task], "max_episode_steps": EPISODE_STEPS[task], **overrides}
    return agents.method_config(method, **values).to_dict()


def get_config(task: str = "nav2d", method: str = "smerl") -> ml_collections.ConfigDict:
    if task not in tasks.TASKS:
        raise ValueError(f"unknown task {task!r}; valid: {', '.join(tasks.TASKS)}")
    if method not in ALL_METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(ALL_METHODS)}")
    c = ml_collections.ConfigDict()
    c.task = task
    c.method = method
    c.seed = 0
    c.total_steps = BUDGETS[task] * methods.get(method).budget_factor
    c.checkpoint_every = PROTOCOLS[task].checkpoint_every
    c.log_every = 1_000              # env steps between progress lines / interval rows
    c.final_episodes = 10            # deterministic episodes per latent in final.json
    c.r_sac_episodes = 20            # fresh stochastic episodes per latent in final.json; for
                                     # SAC seed 0 their mean is R_SAC (docs/protocol.md)
    c.agent = ml_collections.ConfigDict(agent_config(task, method))
    c.env = ml_collections.ConfigDict(dict(PROTOCOLS[task].env))  # tasks.load options (robot)
    c.eval = ml_collections.ConfigDict({
        "n_select": 5,               # deterministic episodes per latent to select the best
        "n_report": 5,               # fresh episodes of the selected latent, reported
        "workers": 0,                # processes; 0 = every core
        "seed": 0,                   # base of the evaluation episodes' seeds
        "perturbations": tuple(PROTOCOLS[task].eval_conditions),  # evaluated by default
        "force_mode": "constant",    # what the plain name 'force' means: force_<force_mode>
    })
    return c
