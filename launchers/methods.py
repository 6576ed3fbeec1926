"""The methods the launchers train and the report compares: every fact about a method, one table.

A method is known by its entry here and by its agent config, never by testing its name:

- its agent family (``Method.family``: ``"diversity"`` or ``"rarl"``) and its preset belong to
  the agents (``agents.family``; the diversity presets are agents/config.py's table, RARL's
  per-task preset agents/rarl.py's ``rarl_config``), and the entries here must name exactly the
  agents' methods (checked on import);
- its training budget: the task's budget (launchers/configs.py ``BUDGETS``) times
  ``budget_factor``;
- how the report shows it: ``label`` and the matplotlib ``style`` of its curves, whether it is
  the ``featured`` method (the one under study, SMERL) and whether it gets ``latent_tables``;
  the table's order is the report's order of methods.

What a method *does* (gated or not, how many latents) is its agent config's business
(``config.agent.gate``, ``config.agent.num_latents``): launchers read those, not the name.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import agents


@dataclasses.dataclass(frozen=True)
class Method:
    name: str
    label: str                                  # how tables and legends name it
    style: dict[str, Any] = dataclasses.field(default_factory=dict)  # matplotlib line style
    budget_factor: int = 1                      # env steps: the task's budget times this
    featured: bool = False     # the method under study: the report's Tables 4-5, sub-optimality
    #                            figure and probability of improvement against the others
    latent_tables: bool = True  # per-latent selection tables (none for a single policy)
    paper: bool = True          # one of the paper's methods (launchers.reproduce's default grid)

    @property
    def family(self) -> str:
        """The agent family that serves the method (``agents.family``)."""
        return agents.family(self.name)


_TABLE = (  # labels and markers of the official plotting script; SMERL black and thick
    Method("sac", "SAC (1 Policy)", dict(marker="o"), latent_tables=False),
    Method("sac_k", "SAC (5 Policies)", dict(marker="^")),
    Method("diayn", "DIAYN", dict(marker="+")),
    Method("sac_diayn", "SAC+DIAYN", dict(marker="D")),
    Method("smerl", "SMERL", dict(marker="x", color="black", linewidth=2.5), featured=True),
    # beyond the paper: SMERL with a Lagrange multiplier per latent (docs/beyond_smerl.md)
    Method("smerl_lagrange", "SMERL-Lagrange", dict(marker="x", color="black", linestyle="--"),
           paper=False),
    # beyond the paper: DOMiNO's successor-feature diversity under a Lagrangian constraint
    # (agents/domino.py)
    Method("domino", "DOMiNO", dict(marker="v", color="tab:purple"), paper=False),
    # the paper trains RARL for 5x the env steps of SAC
    # RARL's protagonist is one policy: no per-latent tables
    Method("rarl", "RARL", dict(marker="s"), budget_factor=5, latent_tables=False),
)
METHODS: dict[str, Method] = {m.name: m for m in _TABLE}
ALL_METHODS: tuple[str, ...] = tuple(METHODS)
PAPER_METHODS: tuple[str, ...] = tuple(m.name for m in _TABLE if m.paper)

if set(ALL_METHODS) != set(agents.ALL_METHODS):
    raise ImportError("launchers/methods.py must name exactly the agents' methods: "
                      f"{', '.join(agents.ALL_METHODS)} (it names {', '.join(ALL_METHODS)})")


def get(name: str) -> Method:
    """The method called ``name``; ValueError naming the valid methods if there is none."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid: {', '.join(ALL_METHODS)}")
    return METHODS[name]


def order(name: str) -> int:
    """The method's place in the table (the report's order of methods)."""
    return ALL_METHODS.index(get(name).name)
