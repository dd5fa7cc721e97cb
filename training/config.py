"""Training configuration: one frozen dataclass tree loaded strictly from `deploy/train/<name>.yaml`."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from onboard.errors import ConfigError
from onboard.spec import B_MIN
from onboard.targets import DEFAULT_TARGETS, parse_targets

_TEAM = re.compile(r"^N(\d+)K(\d+)L(\d+)$")


def parse_team(text: str) -> tuple[int, int, int]:
    """A team size from its name, "N6K2L4" -> (6, 2, 4); ValueError naming it unless each target gets B_MIN."""
    m = _TEAM.match(text)
    if m is None:
        raise ValueError(f"team {text!r}: expected N<robots>K<targets>L<obstacles>, e.g. N6K2L2")
    n, k, l = (int(x) for x in m.groups())
    if k < 1 or n < B_MIN * k or n > 16 or l > 12:
        raise ValueError(f"team {text!r}: needs 1 <= K, {B_MIN} K <= N <= 16 and L <= 12")
    return n, k, l


@dataclass(frozen=True)
class StageConfig:
    """One curriculum stage (paper IV-C: the speed curriculum by model reload)."""

    target_speed: float = 0.0  # target max speed S^a_max of every episode in this stage [m/s]
    updates: int = 100  # PPO updates in this stage (0 skips PPO: imitation only)
    dagger_iters: int = 0  # DAgger iterations run at the start of this stage (0: none)
    stop_success: float = 1.1  # leave the stage early once the greedy success rate reaches this
    critic_warmup: int = 5  # first PPO updates of the stage train the critic only (the actor came from DAgger
    # or the previous stage, and an untrained critic's advantages would only add noise to it)
    mix_previous: float = 0.0  # fraction of env slots that keep replaying the earlier stages' speeds, so the
    # final model still handles every speed of the curriculum (one model is evaluated at all four)
    robot_lag_max_s: float = 0.0  # domain randomization (not in the paper): each env slot of the stage gets a
    # base lag drawn uniformly in [0, this] [s] (sim.vecenv `robot_lag_s`, like the plant's motor_tau_s), in
    # training and in the stage's greedy evaluations; 0: the paper's MPE dynamics
    bc_coef: float = (
        0.0  # PPO updates of this stage add bc_coef x the cross-entropy between the actor and the
    )
    # stage's expert's action on each rollout state (an imitation anchor, as in DAPG, Rajeswaran et al. 2018):
    # PPO from an imitated actor drifted away from it and lost success here; 0: plain PPO
    expert_robot_horizon_s: float = 0.0  # DAgger expert's ORCA horizon between robots in this stage [s]
    # (0: sim.baseline's 0.2 s; the horizon against targets stays 0.2 s). The expert with 0.1 s passes
    # 76.2% at target speed 0.8 against 46.5% with 0.2 s (robots pack closer round a fleeing target), and
    # 99.4 / 99.7% at 0.0 / 0.4 (`meca eval --policy expert --expert-robot-horizon-s 0.1 --seeds 5`)


@dataclass(frozen=True)
class DaggerConfig:
    """Warm start by imitation of the centralized expert (DAgger, Ross et al. 2011)."""

    expert_slot_radius: float = 0.15  # expert's ring radius [m] (0.15 passes the paper test more often)
    expert_dither: bool = True  # error-diffusion rounding of the expert's ORCA velocity (sim.baseline)
    expert_safety_margin: float = 0.04  # ORCA safety margin of the expert [m]
    steps_per_iter: int = 50  # env steps collected per DAgger iteration
    beta0: float = 1.0  # probability of executing the expert's action in the first iteration
    beta_decay: float = 0.5  # beta <- beta * decay after each iteration
    buffer_samples: int = 600_000  # agent-samples kept in the aggregated data set (oldest dropped)
    epochs: int = 2  # passes over the data set per iteration
    minibatch: int = 4096  # agent-samples per gradient step
    lr: float = 1e-3
    # Also fit the target-movement model (its own optimizer, supervised MSE) on each iteration's
    # (o_i(t), p_k(t+1)) pairs. Off, the policy imitates on the untrained model's predictions, and PPO's
    # first movement updates then change its inputs under it (rollout success can collapse during the
    # critic-only warm-up; docs/results.md). Off by default so meca_rg.yaml retrains as shipped.
    train_movement: bool = False


@dataclass(frozen=True)
class RewardConfig:
    """Which reward PPO optimizes. MER is always reported with the paper's reward, eqs. (4)-(6).

    `paper`: R_i of III-C exactly. `aligned`: the paper's reward plus per-robot terms that point at the
    success test of IV-A (each robot's own radius error to its assigned target, its distance to the nearest
    group neighbour against d) and a terminal success bonus. The per-robot terms remove the credit-assignment
    problem of eqs. (4)/(5), which average over the group and clip a signed mean.
    """

    mode: str = "aligned"  # paper | aligned
    success_bonus: float = 10.0
    radius_weight: float = 1.0
    spacing_weight: float = 0.5
    radius_goal: float = 0.17  # per-robot radius the aligned term pulls toward [m] (inside rho + D_thred)
    contact_penalty: float = 1.0  # extra penalty per step a robot overlaps anything (eq. (6) gives only -2)


@dataclass(frozen=True)
class TrainConfig:
    """MAPPO for MECA-DRL-RG (paper III-D) with its optional levers, each a named switch."""

    seed: int = 1
    n_robots: int = 6
    n_targets: int = 2
    n_obstacles: int = 2
    # the targets' escape preset of every env (onboard.targets; stamped into the exported model's metadata)
    targets: str = DEFAULT_TARGETS
    paper_pairs: str = "neighbour"  # the paper criterion's member pairs, neighbour | all (sim.task)
    # the success test that ends a training episode and that greedy evaluations count: paper | strict (a model
    # for missions with `success: strict`, whose rings must be even and hold the target inside)
    success_criterion: str = "paper"
    # DAgger iterations split their env slots across these team sizes ("N6K2L4": 6 robots, 2 targets, 4
    # obstacles), so that one actor learns every team of paper Table II; () means only the one team above.
    # PPO updates always run on the team above (the centralized critic reads a fixed number of robots).
    teams: tuple[str, ...] = ()
    # warm start: a checkpoint (path relative to the folder `meca train` runs in) whose actor, movement model
    # included, replaces the fresh one before the first stage (the paper's curriculum by model reload, IV-C);
    # the critic and the optimizers start fresh. "": random initialisation.
    init_actor: str = ""
    arch: str = "rg"  # rg | hrg | gat (paper IV-C ablations) | commc | commd (IV-A baselines)
    hidden: int = 128  # embedding width (paper IV-B: 128)
    use_entity_velocity: bool = False  # paper's encoders see positions only
    n_envs: int = 128  # parallel episodes
    n_steps: int = 50  # rollout length per update (one T_max)
    lr: float = 5e-4
    critic_lr: float = 1e-3
    movement_lr: float = 1e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2  # PPO epsilon (paper III-D)
    epochs: int = 4
    minibatches: int = 4
    ent_coef: float = 0.003
    max_grad_norm: float = 0.5
    value_norm: bool = True
    torch_threads: int = 2
    checkpoint_every_s: float = 180.0
    eval_episodes: int = 256  # greedy episodes for the per-stage and final success estimates
    select_collision_weight: float = 0.25  # the stage's best actor maximises success - w * collision rate
    reward: RewardConfig = field(default_factory=RewardConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    stages: tuple[StageConfig, ...] = (
        StageConfig(0.0, 100, 8),
        StageConfig(0.4, 100),
        StageConfig(0.8, 100),
        StageConfig(1.2, 100),
    )

    def __post_init__(self) -> None:
        if self.arch not in ("rg", "hrg", "gat", "commc", "commd"):
            raise ValueError(f"arch must be rg, hrg, gat, commc or commd, got {self.arch!r}")
        # stored by canonical name, so a run keeps its dynamics if an alias is redefined later
        object.__setattr__(self, "targets", parse_targets(self.targets).name)  # ValueError names a bad one
        for team in self.teams:
            parse_team(team)
        if self.teams and len(self.teams) > self.n_envs:
            raise ValueError(
                f"{len(self.teams)} teams need at least as many env slots, n_envs is {self.n_envs}"
            )
        if self.success_criterion not in ("paper", "strict"):
            raise ValueError(f"success_criterion must be paper or strict, got {self.success_criterion!r}")
        if self.paper_pairs not in ("neighbour", "all"):
            raise ValueError(f"paper_pairs must be neighbour or all, got {self.paper_pairs!r}")
        if self.reward.mode not in ("paper", "aligned"):
            raise ValueError(f"reward.mode must be paper or aligned, got {self.reward.mode!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def team_sizes(self) -> tuple[tuple[int, int, int], ...]:
        """(N, K, L) of every DAgger team; the configured team alone when `teams` is empty."""
        if not self.teams:
            return ((self.n_robots, self.n_targets, self.n_obstacles),)
        return tuple(parse_team(t) for t in self.teams)

    @property
    def sha256(self) -> str:
        """Hash of the canonical JSON of the config: stamped into exported models."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()


def _build(cls, data, where: str, src: str):
    """Build dataclass `cls` from `data`, strictly: unknown keys and wrong types are ConfigErrors."""
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: {where or '<top>'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ConfigError(f"{src}: {where + '.' if where else ''}{key}: unknown key")
    kwargs = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        kwargs[key] = _convert(hints[key], value, path, src)
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ConfigError(f"{src}: {where or '<top>'}: {exc}") from None


def _convert(tp, value, path: str, src: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path, src)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{src}: {path}: expected a list, got {type(value).__name__}")
        return tuple(_convert(item_tp, v, f"{path}[{i}]", src) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        raise TypeError("unions are not used in TrainConfig")
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif tp is str:
        ok = isinstance(value, str)
    else:
        raise TypeError(f"unsupported type {tp}")
    if not ok:
        raise ConfigError(f"{src}: {path}: expected {tp.__name__}, got {value!r}")
    return value


def _config_data(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """A config file's keys, on top of those of the file its `base:` key names (a path relative to the file's
    folder; bases may chain). The top-level keys of the file replace the base's, whole (a `stages` list
    replaces the base's list)."""
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: YAML syntax error: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base: expected the path of another config file, got {base!r}")
    base_path = (path.parent / base).resolve()
    if base_path in seen or base_path == path.resolve():
        raise ConfigError(f"{path}: base: {base} includes itself")
    return {**_config_data(base_path, (*seen, path.resolve())), **data}


def load_train_config(path: str | Path, overrides: dict | None = None) -> TrainConfig:
    """Load a TrainConfig from YAML (with its `base:` file's keys under it, `_config_data`); `overrides`
    (dotted keys not supported: top-level only) win."""
    path = Path(path)
    data = _config_data(path)
    if overrides:
        data = {**data, **overrides}
    return _build(TrainConfig, data, "", str(path))


# What a checkpoint saved before a switch existed ran with: a resumed run keeps those dynamics and that test.
_BEFORE_SWITCH = {"targets": "mpe-f5", "paper_pairs": "all"}


def config_from_dict(data: dict) -> TrainConfig:
    return _build(TrainConfig, {**_BEFORE_SWITCH, **data}, "", "<checkpoint>")
