"""DiversityConfig: every hyper-parameter of the diversity agent family, and the method presets.

Defaults are the paper's continuous-control values (appendix Table 3); ``PAPER_NAV2D`` holds the
2D-navigation overrides (Table 2). A method (``METHODS``) is a preset of four fields, and
names one Diversity and one Constraint of agents/parts.py (``parts.parts_for``):

| method         | K | task_weight | alpha | gate | Diversity          | Constraint       |
|----------------|---|-------------|-------|------|--------------------|------------------|
| sac            | 1 | 1           | 0     | off  | discriminator      | Never            |
| sac_k          | 5 | 1           | 0     | off  | discriminator      | Never            |
| diayn          | 5 | 0           | 1     | off  | discriminator      | Always           |
| sac_diayn      | 5 | 1           | 0.5   | off  | discriminator      | Always           |
| smerl          | 5 | 1           | 10    | on   | discriminator      | ReturnGate       |
| smerl_lagrange | 5 | 1           | 10    | λ_z  | discriminator      | LagrangianGate   |
| domino         | 5 | 1           | 1     | μ_z  | successor features | MixingConstraint |

The reward SAC uses: r (SAC; SAC-K: its discriminator trained, unused), log q(z|s') - log p(z)
(DIAYN), r + 0.5 (log q - log p) (SAC+DIAYN), r + 1[R >= thr] 10 (log q - log p) (SMERL),
r + 10 / (1 + λ_z) (log q - log p) (SMERL-Lagrange), σ(μ_z) r + (1 - σ(μ_z)) (φ(s') - ψ̄) ·
(ψ_z - ψ_j*) (DOMiNO).

(R: the transition's episode's own final task return; thr = r_sac - eps_fraction |r_sac|;
λ_z >= 0: latent z's Lagrange multiplier on R_z >= thr, by dual ascent, docs/beyond_smerl.md;
DOMiNO's μ_z and successor features ψ: agents/domino.py.)
The options beyond the paper (``lagrange``, ``latent_temperature``, ``online_r_star``) combine
with the gated discriminator presets (``online_r_star``: the OnlineRStar constraint around the
gate).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import torch

from smerl_dmc import fields

_PRESETS: dict[str, dict[str, Any]] = {
    "sac": dict(num_latents=1, task_weight=1.0, alpha=0.0, gate=False),
    "sac_k": dict(num_latents=5, task_weight=1.0, alpha=0.0, gate=False),
    "diayn": dict(num_latents=5, task_weight=0.0, alpha=1.0, gate=False),
    "sac_diayn": dict(num_latents=5, task_weight=1.0, alpha=0.5, gate=False),
    "smerl": dict(num_latents=5, task_weight=1.0, alpha=10.0, gate=True),
    # SMERL with a Lagrange multiplier per latent on R_z >= threshold instead of the hard gate
    # (docs/beyond_smerl.md)
    "smerl_lagrange": dict(num_latents=5, task_weight=1.0, alpha=10.0, gate=True,
                           lagrange=True),
    # DOMiNO: successor-feature diversity, each latent's task and diversity rewards mixed by
    # a sigmoid Lagrange multiplier on R_z >= threshold (agents/domino.py)
    "domino": dict(num_latents=5, task_weight=1.0, alpha=1.0, gate=True,
                   intrinsic="successor_features", constraint="mixing"),
}
METHODS = tuple(_PRESETS)  # the methods of this agent family: its presets, in table order

# Paper appendix Table 2 (2D navigation); episodes are 100 steps long.
PAPER_NAV2D = dict(hidden_sizes=(32, 32), batch_size=128, tau=0.01, eps_fraction=0.05,
                   max_episode_steps=100)


@dataclasses.dataclass
class DiversityConfig:
    """Hyper-parameters of ``agents.DiversityAgent`` (see docs/agents.md)."""

    method: str = "smerl"
    # --- latents and reward -----------------------------------------------------------------
    num_latents: int = 5            # K; z ~ U{0..K-1} at each episode start, kept for the episode
    task_weight: float = 1.0        # weight of the environment (task) reward
    alpha: float = 10.0             # weight of the intrinsic reward log q(z|s') - log p(z)
    gate: bool = True               # intrinsic reward only for episodes with return >= threshold
    threshold: float | None = None  # absolute threshold; if None: r_sac - eps_fraction*|r_sac|
    r_sac: float | None = None      # return of a trained SAC agent on the training task
    eps_fraction: float = 0.1       # epsilon = eps_fraction * |r_sac|
    # --- beyond SMERL (docs/beyond_smerl.md) ------------------------------------------------
    lagrange: bool = False          # a multiplier per latent on R_z >= threshold, not the gate
    dual_lr: float = 0.5            # dual ascent step per episode (violation in eps, clipped)
    dual_window: int = 10           # a latent's return estimate: mean of its last N episodes
    latent_temperature: bool = False  # one learned entropy coefficient per latent
    online_r_star: bool = False     # R*: latent 0's own running return (latent 0: task only)
    r_star_window: int = 10         # latent-0 episodes R* averages
    # --- the two parts (agents/parts.py): what the intrinsic reward is, and, for a gated
    #     method, which constraint decides who gets it ("gate": SMERL's, with the options above)
    intrinsic: str = "discriminator"  # the Diversity: agents/parts.py DIVERSITIES
    constraint: str = "gate"          # the gated Constraint: agents/parts.py CONSTRAINTS
    sf_rate: float = 0.1            # successor_features: moving-average rate of the features
    # --- SAC --------------------------------------------------------------------------------
    hidden_sizes: tuple[int, ...] = (256, 256)
    discriminator_hidden_sizes: tuple[int, ...] | None = None  # None: same as hidden_sizes
    batch_size: int = 256
    learning_rate: float = 3e-4     # Adam, for policy, critics, temperature and discriminator
    gamma: float = 0.99
    tau: float = 0.005              # Polyak rate of the target critics, every gradient step
    init_temperature: float = 1.0
    target_entropy: float | None = None  # None: -|A|
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    updates_per_step: int = 1       # gradient steps per environment step
    learning_starts: int = 1000     # completed-episode transitions stored before updates begin
    # --- replay -----------------------------------------------------------------------------
    max_episode_steps: int = 1000   # the environment's episode length (sizes the buffer)
    buffer_episodes: int = 1000     # FIFO over the latest 1000 episodes (paper: "size 10^3"),
    buffer_size: int | None = None  # stored in buffer_episodes * max_episode_steps transitions
    #                                 unless buffer_size (transitions) is given
    # --- observations -----------------------------------------------------------------------
    observation_keys: tuple[str, ...] | None = None    # policy/critic input; None: all, spec order
    discriminator_keys: tuple[str, ...] | None = None  # discriminator input; None: policy's keys
    # --- compute ----------------------------------------------------------------------------
    device: str = "auto"            # "auto" (cuda if available, else cpu), "cpu", "cuda", "cuda:1"
    bf16: bool = False              # bf16 autocast for the update's forward passes (opt-in)
    num_threads: int = 1            # torch.set_num_threads on CPU; 0 leaves torch's default

    def __post_init__(self) -> None:
        for name in ("hidden_sizes", "discriminator_hidden_sizes", "observation_keys",
                     "discriminator_keys"):
            value = getattr(self, name)
            if value is not None:
                if isinstance(value, str):
                    value = (value,)
                setattr(self, name, tuple(value))
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")
        _check_types(self)
        checks = {
            "num_latents": self.num_latents >= 1,
            "batch_size": self.batch_size >= 1,
            "learning_rate": self.learning_rate > 0,
            "gamma": 0.0 <= self.gamma <= 1.0,
            "tau": 0.0 < self.tau <= 1.0,
            "eps_fraction": self.eps_fraction >= 0,
            "dual_lr": self.dual_lr > 0,
            "dual_window": self.dual_window >= 1,
            "r_star_window": self.r_star_window >= 1,
            "sf_rate": 0.0 < self.sf_rate <= 1.0,
            "alpha": self.alpha >= 0,
            "task_weight": self.task_weight >= 0,
            "updates_per_step": self.updates_per_step >= 1,
            "learning_starts": self.learning_starts >= 0,
            "max_episode_steps": self.max_episode_steps >= 1,
            "buffer_episodes": self.buffer_episodes >= 1,
            "buffer_size": self.buffer_size is None or self.buffer_size >= 1,
            "init_temperature": self.init_temperature > 0,
            "num_threads": self.num_threads >= 0,
            "hidden_sizes": all(h >= 1 for h in self.hidden_sizes),
            "discriminator_hidden_sizes": all(h >= 1 for h in
                                              self.discriminator_hidden_sizes or ()),
            "log_std_min": self.log_std_min < self.log_std_max,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError("invalid DiversityConfig values: "
                             + ", ".join(f"{n}={getattr(self, n)!r}" for n in bad))
        if (self.lagrange or self.online_r_star) and not self.gate:
            raise ValueError("lagrange and online_r_star constrain a latent's return: they "
                             "need gate=True (a gated preset such as smerl)")
        from agents import parts  # (the parts' registry: agents/__init__.py fills it)

        for name, known in (("intrinsic", parts.DIVERSITIES), ("constraint", parts.CONSTRAINTS)):
            if getattr(self, name) not in known:
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; valid: "
                                 + ", ".join(known))
        if self.constraint != "gate" and (self.lagrange or self.online_r_star):
            raise ValueError("lagrange and online_r_star are options of the gate constraint; "
                             f"the {self.constraint!r} constraint has its own")
        if self.intrinsic != "discriminator" and self.num_latents < 2:
            raise ValueError(f"the {self.intrinsic!r} intrinsic reward needs num_latents >= 2 "
                             "(it is between latents)")
        if self.online_r_star and self.num_latents < 2:
            raise ValueError("online_r_star needs num_latents >= 2 (latent 0 measures R*)")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}")

    # ----------------------------------------------------------------------------- derived
    @property
    def diversity(self) -> bool:
        """Whether the intrinsic reward enters the SAC reward at all."""
        return self.alpha > 0 and self.num_latents > 1

    def gate_threshold(self) -> float | None:
        """The return threshold of the gate, or None when the gate is off. With
        ``online_r_star`` it is +inf (gate shut) until latent 0 has a running return."""
        if not self.gate:
            return None
        if self.threshold is not None:
            return float(self.threshold)
        if self.online_r_star:
            return math.inf
        if self.r_sac is None:
            raise ValueError("the gated method needs DiversityConfig.r_sac (the return of a "
                             "trained SAC agent) or an absolute DiversityConfig.threshold")
        return float(self.r_sac) - self.eps_fraction * abs(float(self.r_sac))

    def buffer_capacity(self) -> int:
        if self.buffer_size is not None:
            return int(self.buffer_size)
        return int(self.buffer_episodes) * int(self.max_episode_steps)

    def resolved_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)

    # ----------------------------------------------------------------------------- (de)serialise
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> DiversityConfig:
        _check_fields(values)
        return cls(**dict(values))


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(DiversityConfig)}
def _check_types(cfg: DiversityConfig) -> None:
    """Every field holds the kind of value its annotation names (smerl_dmc/fields.py):
    integers, finite numbers (no NaN or infinity: a NaN R_SAC would shut the gate for good),
    booleans, tuples of integers or strings, strings; None where the annotation allows it."""
    bad = [f"{name}={getattr(cfg, name)!r} ({why})"
           for name, kind in fields.kinds(DiversityConfig).items()
           if (why := fields.problem(getattr(cfg, name), kind)) is not None]
    if bad:
        raise ValueError("invalid DiversityConfig values: " + ", ".join(bad))


def _check_fields(values: Mapping[str, Any]) -> None:
    valid = [f.name for f in dataclasses.fields(DiversityConfig)]
    unknown = [k for k in values if k not in valid]
    if unknown:
        raise ValueError(f"unknown DiversityConfig field(s) {', '.join(map(repr, unknown))}; "
                         f"valid fields: {', '.join(valid)}")


def needs_r_sac(values: Mapping[str, Any]) -> bool:
    """Whether an agent section (a run config's ``agent``) lacks the R_SAC its gate needs."""
    return (bool(values.get("gate")) and values.get("r_sac") is None
            and values.get("threshold") is None and not values.get("online_r_star"))


def method_mismatches(method: str, values: Mapping[str, Any]) -> list[str]:
    """How an agent section (``values``, a run config's ``agent``) contradicts what makes
    ``method`` that method, one phrase per field; [] when it agrees.

    What defines a method is what tells the rows of the table above apart: one policy (K = 1)
    or several latents, the gate on or off, the task reward and the intrinsic reward used or
    not (their weights zero or not), and the Lagrangian where the preset has one. The preset's
    other numbers (K = 5, alpha = 10) are paper values a run may override
    (``--config.agent.alpha=1`` is still SMERL); ``lagrange`` on a gated preset is an option
    of it (docs/beyond_smerl.md). A missing field takes the preset's value."""
    if method not in _PRESETS:
        raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    preset = _PRESETS[method]

    def value(name):
        return values.get(name, preset.get(name, _DEFAULTS[name]))

    out = []
    if values.get("method", method) != method:
        out.append(f"agent.method={values['method']!r}")
    k = value("num_latents")
    if (preset["num_latents"] == 1) != (k == 1):
        want = "1 (one policy)" if preset["num_latents"] == 1 else "> 1 (several latents)"
        out.append(f"agent.num_latents={k!r} (the preset's {preset['num_latents']}: {want})")
    if bool(value("gate")) != preset["gate"]:
        out.append(f"agent.gate={value('gate')!r} (the preset's {preset['gate']})")
    for name in ("task_weight", "alpha"):
        if (preset[name] == 0) != (value(name) == 0):
            want = "0" if preset[name] == 0 else "> 0"
            out.append(f"agent.{name}={value(name)!r} (the preset's {preset[name]}: {want})")
    if preset.get("lagrange") and not value("lagrange"):
        out.append(f"agent.lagrange={value('lagrange')!r} (the preset's True)")
    for name in ("intrinsic", "constraint"):  # the method's two parts
        want = preset.get(name, _DEFAULTS[name])
        if value(name) != want:
            out.append(f"agent.{name}={value(name)!r} (the preset's {want!r})")
    return out


def method_config(method: str, **overrides: Any) -> DiversityConfig:
    """The preset of ``method`` (K, task weight, alpha, gate) with ``overrides`` applied."""
    if method not in _PRESETS:
        raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    _check_fields(overrides)
    if "method" in overrides and overrides["method"] != method:
        raise ValueError(f"method_config({method!r}) cannot override method to "
                         f"{overrides['method']!r}")
    values = {**_PRESETS[method], **overrides, "method": method}
    return DiversityConfig(**values)
