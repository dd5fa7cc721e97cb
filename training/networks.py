"""MECA-DRL-RG actor and critic (paper III-B): relational-graph state representation, movement model, heads.

Observation: a dict with the keys `onboard.spec.OBS_KEYS` (layout version 1), float32 tensors with any
leading batch dims, flattened to M samples inside. All entity axes are padded sets with a visibility mask;
every softmax over entities runs over the visible ones only, so masked slot contents never reach the output,
the order of the entities of one type does not matter, and a model trained with one padding runs with any
larger padding.

Choices the paper leaves open (all written down here):
- Encoders f1..f6, the trajectory net and the attention nets F1, F2 use ReLU after every hidden FC layer;
  f1..f6 are one FC layer each. Every FC layer outputs `hidden` (128 in IV-B) except the movement FC (2) and
  the heads.
- Inputs of the entity encoders: with `use_entity_velocity=False` (the paper: e^k = f2(p_k), e^j = f3(p_j),
  f5(p_j), f6(p_k) take positions only) robots and targets are sliced to their relative positions [p - p_i];
  with True they also get the relative velocity [v - v_i]. The ego encoder f1 always sees s_i^s = [p_i, v_i]
  (absolute, as the paper's state).
- Attention aggregation (F1): the softmax runs over the entity types that have at least one visible entity; a
  type with none has h = 0 and weight 0. When no entity at all is visible, h = 0.
- Target movement model mu_delta (eq. (3)): the robot nodes are the ego robot (relative position 0) and the
  visible other robots. The movement FC outputs a displacement; `predict_targets` returns p_k(t) - p_i(t) +
  displacement, i.e. the predicted next target position expressed relative to robot i's position at time t,
  which is the supervised target p_k(t+1) - p_i(t). Masked target slots predict 0. With
  `movement_target_frame=True` (not in the paper) f5 sees the robots relative to target k instead of to the
  ego robot, so the robot-to-target relation is explicit in the embedding rather than only in the attention
  weights.
- The prediction is detached before the trajectory embedding, so the PPO loss never trains mu_delta; mu_delta
  has its own optimizer (`movement_parameters()`), the rest is `policy_parameters()`.
- Ablation `hrg` (MECA-DRL-HRG, IV-C): no movement model, no trajectory embedding; h_e = FC([h || e_s]).
- Ablation `gat` (MECA-DRL-GAT, IV-C): the per-type encoders f2, f3, f4 are kept (so a node still carries
  what it is), but one GAT runs over the union of visible robots, targets and obstacles (one softmax, no
  per-type graphs, no attention aggregation, no target strategy modeling); h_e = FC([h || e_s]). Robots are
  in that graph because without them a robot could neither avoid nor coordinate with the others.
- Baselines `commc` / `commd` (MECA-DRL-CommC / CommD, IV-A): graph communication with LSTM set encoders,
  in training/comm_actor.py; `Actor(config)` builds that actor for them (their inputs are team rows).
- Critic: "coupled actor-critic": the value head takes the actor's environmental embeddings h_e of all N
  robots (detached by default, so the value loss does not move the actor) and the one-hot id of robot i.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from onboard import spec

COMM_ARCHS = ("commc", "commd")  # training/comm_actor.py
COMM_SET_ORDERS = ("nearest_last", "nearest_first")
ARCHS = ("rg", "hrg", "gat", *COMM_ARCHS)
# ActorConfig fields that only the communication archs read, with their defaults.
_COMM_FIELDS = {"comm_rounds": 2, "comm_set_order": "nearest_last"}
CRITIC_INPUTS = ("embeddings", "state")
# Large negative score for masked entities: exp() of it underflows to exactly 0 next to any real score.
_NEG_FILL = -1e9
# Scale of the last policy layer at init, so the first policy is close to uniform (usual PPO practice).
_POLICY_OUT_GAIN = 0.01


def _check_keys(cls: type, data: Mapping[str, Any], where: str) -> None:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown {cls.__name__} key(s) {unknown}; known: {sorted(names)}")


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    """Architecture of the decentralized actor (paper III-B and IV-B)."""

    hidden: int = 128  # width of every embedding (128 in IV-B)
    arch: str = "rg"  # "rg" (MECA-DRL-RG), "hrg" (MECA-DRL-HRG ablation), "gat" (MECA-DRL-GAT ablation);
    # "commc" / "commd" (MECA-DRL-CommC / CommD baselines, training/comm_actor.py)
    use_entity_velocity: bool = False  # False: entity encoders see relative positions only, as the paper
    leaky_relu_slope: float = 0.2  # sigma_0 of eqs. (2) and (3)
    movement_target_frame: bool = False  # True: f5 sees robots relative to target k (not in the paper)
    comm_rounds: int = 2  # commc / commd: message-passing rounds over the robot graph
    comm_set_order: str = "nearest_last"  # commc / commd: order the set LSTMs read the entities in

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"ActorConfig.arch must be one of {ARCHS}, got {self.arch!r}")
        if self.hidden < 1:
            raise ValueError(f"ActorConfig.hidden must be >= 1, got {self.hidden}")
        if self.is_comm:
            if self.comm_rounds < 0:
                raise ValueError(f"ActorConfig.comm_rounds must be >= 0, got {self.comm_rounds}")
            if self.comm_set_order not in COMM_SET_ORDERS:
                raise ValueError(
                    f"ActorConfig.comm_set_order must be one of {COMM_SET_ORDERS}, got {self.comm_set_order!r}"
                )
        else:
            changed = sorted(k for k, v in _COMM_FIELDS.items() if getattr(self, k) != v)
            if changed:
                raise ValueError(f"ActorConfig {changed} apply to archs {COMM_ARCHS} only, not {self.arch!r}")

    @property
    def entity_dim(self) -> int:
        """Features per robot / target slot that the encoders see: [dp] or [dp, dv]."""
        return 4 if self.use_entity_velocity else 2

    @property
    def has_movement_model(self) -> bool:
        return self.arch == "rg"

    @property
    def is_comm(self) -> bool:
        return self.arch in COMM_ARCHS

    def to_dict(self) -> dict[str, Any]:
        """All fields; the comm_* ones only for the communication archs (others hold their defaults), so the
        other archs' checkpoints and model metadata read as before those fields existed."""
        data = dataclasses.asdict(self)
        if not self.is_comm:
            for key in _COMM_FIELDS:
                del data[key]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "actor config") -> ActorConfig:
        _check_keys(cls, data, where)
        return cls(**data)


@dataclasses.dataclass(frozen=True)
class CriticConfig:
    """Centralized value head (paper III-B, III-D); used in training only."""

    n_agents: int  # N: robots per episode, fixed for a critic
    hidden: int = 128
    # "embeddings": the actor's h_e of all N robots (B, N, E); "state": a global state vector (B, S)
    critic_input: str = "embeddings"
    embed_dim: int = 128  # E, the actor's hidden size (for "embeddings")
    state_dim: int = 0  # S (for "state")
    detach_embedding: bool = True  # stop the value loss from reaching the actor's state representation

    def __post_init__(self) -> None:
        if self.critic_input not in CRITIC_INPUTS:
            raise ValueError(f"CriticConfig.critic_input must be in {CRITIC_INPUTS}: {self.critic_input!r}")
        if self.n_agents < 1:
            raise ValueError(f"CriticConfig.n_agents must be >= 1, got {self.n_agents}")
        if self.critic_input == "state" and self.state_dim < 1:
            raise ValueError("CriticConfig.state_dim must be >= 1 when critic_input is 'state'")

    @property
    def input_dim(self) -> int:
        return self.n_agents * self.embed_dim if self.critic_input == "embeddings" else self.state_dim

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "critic config") -> CriticConfig:
        _check_keys(cls, data, where)
        return cls(**data)


def masked_softmax(scores: torch.Tensor, mask: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Softmax over the entries where `mask` (bool) is True; a row with none gives all zeros, never NaN."""
    weights = torch.softmax(scores.masked_fill(~mask, _NEG_FILL), dim=dim)
    return weights * mask.to(weights.dtype)


class ActorOutputs(NamedTuple):
    logits: torch.Tensor  # (..., N_ACTIONS) action values
    embedding: torch.Tensor  # (..., hidden) environmental embedding h_e
    predicted_targets: torch.Tensor | None  # (..., K, 2) mu_delta output, with its gradient; None for hrg/gat


def _mlp(sizes: list[int], last_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if last_activation or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class GraphAttention(nn.Module):
    """Single-head GAT of eqs. (2), (3): alpha_e = softmax_e(LeakyReLU(a^T [W q || W x_e])).

    h = ReLU(sum_e alpha_e W x_e).

    W in R^{H x H} (no bias), a in R^{2H}. Queries (..., Q, H) attend to keys (..., E, H) shared by all
    queries, or to keys (..., Q, E, H) of their own; mask (..., E) or (..., Q, E) marks the visible keys.
    """

    def __init__(self, hidden: int, slope: float) -> None:
        super().__init__()
        self.hidden = hidden
        self.slope = slope
        self.W = nn.Linear(hidden, hidden, bias=False)
        self.a = nn.Parameter(torch.empty(2 * hidden))
        bound = 1.0 / (2 * hidden) ** 0.5  # as nn.Linear(2H, 1) would
        nn.init.uniform_(self.a, -bound, bound)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        a_q, a_k = self.a[: self.hidden], self.a[self.hidden :]
        # a^T [W q || W x] = (a_q^T W) q + a_k^T (W x): split so the (E, 2H) concatenation is never built, and
        # W q itself is never needed (the query only enters the score).
        s_q = query @ (a_q @ self.W.weight)  # (..., Q)
        wk = self.W(keys)
        s_k = wk @ a_k  # (..., E) or (..., Q, E)
        if keys.dim() == query.dim():  # keys shared by all queries
            scores = s_q.unsqueeze(-1) + s_k.unsqueeze(-2)  # (..., Q, E)
            alpha = masked_softmax(F.leaky_relu(scores, self.slope), mask.unsqueeze(-2))
            return torch.relu(weighted_sum(alpha, wk.unsqueeze(-3)))
        scores = s_q.unsqueeze(-1) + s_k  # (..., Q, E)
        alpha = masked_softmax(F.leaky_relu(scores, self.slope), mask)
        return torch.relu(weighted_sum(alpha, wk))


class PairScore(nn.Module):
    """Attention net of two FC layers on [q || x_e] -> one score per entity (F1, F2 of III-B).

    The first layer is one Linear(2H, H), applied as W_q q + W_x x_e + b so that q is not copied E times.
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.fc1 = nn.Linear(2 * hidden, hidden)
        self.fc2 = nn.Linear(hidden, 1, bias=False)  # no bias: a softmax ignores a shift shared by all scores

    def forward(self, query: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """query (..., H), x (..., E, H) -> scores (..., E)."""
        w, H = self.fc1.weight, self.hidden
        hid = F.linear(query, w[:, :H]).unsqueeze(-2) + F.linear(x, w[:, H:], self.fc1.bias)
        return self.fc2(torch.relu(hid)).squeeze(-1)


def weighted_sum(alpha: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """sum_e alpha_e x_e: alpha (..., E), x (..., E, H) -> (..., H).

    Written as a broadcast multiply and sum: on CPU this is ~6x faster (forward + backward) than a batched
    matmul of M tiny (1, E) @ (E, H) products.
    """
    return (alpha.unsqueeze(-1) * x).sum(dim=-2)


def _zero_masked(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Zero masked slots so that whatever they hold (even NaN) cannot reach the output through 0 * x."""
    return torch.where(mask.unsqueeze(-1), x, torch.zeros_like(x))


class Actor(nn.Module):
    """Decentralized actor pi_theta: o_i -> 5 action values (paper III-B, Fig. 2).

    For arch commc / commd, `Actor(config)` returns a `training.comm_actor.CommActor` instead (same
    interface, team-row inputs), so every place that builds an actor from a config builds those too.
    """

    def __new__(cls, config: ActorConfig | None = None):
        if cls is Actor and config is not None and config.is_comm:
            from training.comm_actor import CommActor

            return CommActor(config)  # not an Actor: Python does not run Actor.__init__ on it
        return super().__new__(cls)

    def __init__(self, config: ActorConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or ActorConfig()
        H, D = cfg.hidden, cfg.entity_dim
        # Encoding: e_s = f1(s^s), e^k = f2(p_k), e^j = f3(p_j), e^l = f4(p_l).
        self.f1 = _mlp([spec.EGO_DIM, H], last_activation=True)
        self.f2 = _mlp([D, H], last_activation=True)
        self.f3 = _mlp([D, H], last_activation=True)
        self.f4 = _mlp([spec.OBSTACLE_FEAT_DIM, H], last_activation=True)
        total = 2 * H  # [h || e_s]
        if cfg.arch == "gat":
            self.gat_all = GraphAttention(H, cfg.leaky_relu_slope)
        else:
            # Graph modeling: three GATs of eq. (2), same structure, own parameters (a: targets, r: robots,
            # b: obstacles); attention aggregation F1 over the three relational embeddings.
            self.gat_a = GraphAttention(H, cfg.leaky_relu_slope)
            self.gat_r = GraphAttention(H, cfg.leaky_relu_slope)
            self.gat_b = GraphAttention(H, cfg.leaky_relu_slope)
            self.F1 = PairScore(H)
        if cfg.has_movement_model:
            # Target movement model mu_delta (eq. (3)): f5 robots, f6 target k, GAT robots -> target, FC -> 2.
            self.f5 = _mlp([D, H], last_activation=True)
            self.f6 = _mlp([D, H], last_activation=True)
            self.gat_ra = GraphAttention(H, cfg.leaky_relu_slope)
            self.mu_out = nn.Linear(H, 2)
            # Target trajectory predicting: two FC on [p_hat_k || p_k], attention F2 over visible targets.
            self.traj = _mlp([4, H, H], last_activation=True)
            self.F2 = PairScore(H)
            total = 3 * H  # [h_pa || h || e_s]
        self.fc_env = _mlp([total, H], last_activation=True)  # h_e = FC([h_pa || h || e_s])
        self.policy_head = _mlp([H, H, spec.N_ACTIONS], last_activation=False)
        with torch.no_grad():
            self.policy_head[-1].weight.mul_(_POLICY_OUT_GAIN)
            self.policy_head[-1].bias.zero_()

    # --- parameter groups -----------------------------------------------------------------------------------
    _MOVEMENT_MODULES = ("f5", "f6", "gat_ra", "mu_out")

    def movement_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters of mu_delta (trained by supervised learning, own optimizer); empty without the model."""
        for name in self._MOVEMENT_MODULES:
            if hasattr(self, name):
                yield from getattr(self, name).parameters()

    def policy_parameters(self) -> Iterator[nn.Parameter]:
        """All other actor parameters (trained by the PPO loss)."""
        movement = {id(p) for p in self.movement_parameters()}
        return (p for p in self.parameters() if id(p) not in movement)

    # --- public API -----------------------------------------------------------------------------------------
    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Action values (..., 5)."""
        return self.outputs(obs).logits

    def embed(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Environmental embedding h_e (..., hidden)."""
        return self.outputs(obs).embedding

    def predict_targets(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """mu_delta alone: predicted p_k(t+1) - p_i(t) for every target slot (..., K, 2), 0 where masked."""
        if not self.config.has_movement_model:
            raise ValueError(f"arch {self.config.arch!r} has no target movement model")
        lead, flat = _flatten(obs)
        e = self._inputs(*flat)
        pred = self._movement(e["robots"], e["robots_mask"], e["targets"], e["targets_mask"])
        return pred.reshape(*lead, *pred.shape[1:])

    def outputs(self, obs: Mapping[str, torch.Tensor]) -> ActorOutputs:
        """Logits, h_e and (for "rg") the prediction with its gradient to mu_delta, from one pass."""
        lead, flat = _flatten(obs)
        out = self.outputs_flat(*flat)
        pred = out.predicted_targets
        return ActorOutputs(
            out.logits.reshape(*lead, spec.N_ACTIONS),
            out.embedding.reshape(*lead, self.config.hidden),
            None if pred is None else pred.reshape(*lead, *pred.shape[1:]),
        )

    def outputs_flat(
        self,
        ego: torch.Tensor,
        robots: torch.Tensor,
        robots_mask: torch.Tensor,
        targets: torch.Tensor,
        targets_mask: torch.Tensor,
        obstacles: torch.Tensor,
        obstacles_mask: torch.Tensor,
    ) -> ActorOutputs:
        """`outputs` on inputs with one batch dim (M, ...), positional in `spec.OBS_KEYS` order (for ONNX)."""
        e, e_s, e_t, e_r, e_o = self._encodings(
            ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask
        )
        rm, tm, om = e["robots_mask"], e["targets_mask"], e["obstacles_mask"]
        q = e_s.unsqueeze(-2)  # (M, 1, H): robot i is the one query node of each robot-level graph
        if self.config.arch == "gat":
            keys = torch.cat([e_r, e_t, e_o], dim=-2)
            mask = torch.cat([rm, tm, om], dim=-1)
            h = self.gat_all(q, keys, mask).squeeze(-2)
            total = [h, e_s]
        else:
            h_types, alpha, _ = self._type_graphs(q, e_s, e_t, e_r, e_o, tm, rm, om)
            h = weighted_sum(alpha, h_types)  # h = alpha^{ha} h^a + alpha^{hr} h^r + alpha^{hb} h^b
            total = [h, e_s]
        pred = None
        if self.config.has_movement_model:
            pred = self._movement(e["robots"], rm, e["targets"], tm)
            # Trajectory embedding of [p_hat_k || p_k]; detached so that PPO does not train mu_delta.
            pos_k = e["targets"][..., :2]
            h_pk = self.traj(torch.cat([pred.detach(), pos_k], dim=-1))  # (M, K, H)
            alpha = masked_softmax(self.F2(e_s, h_pk), tm)  # alpha^{pa} = softmax_k F2(e_s || h^{pa}_k)
            h_pa = weighted_sum(alpha, h_pk)
            total = [h_pa, h, e_s]
        h_e = self.fc_env(torch.cat(total, dim=-1))
        return ActorOutputs(self.policy_head(h_e), h_e, pred)

    def type_weights(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The attention aggregation's weights alpha^{ha}, alpha^{hr}, alpha^{hb} (targets, robots, obstacles)
        and which of the three types are visible, each (..., 3); for archs rg and hrg (`meca study
        attention` reads them: a softmax that puts all weight on one type leaves the actor blind to the
        others and passes them no gradient)."""
        if self.config.arch == "gat":
            raise ValueError("arch 'gat' has no attention aggregation (one graph over every entity)")
        lead, flat = _flatten(obs)
        e, e_s, e_t, e_r, e_o = self._encodings(*flat)
        rm, tm, om = e["robots_mask"], e["targets_mask"], e["obstacles_mask"]
        _, alpha, visible = self._type_graphs(e_s.unsqueeze(-2), e_s, e_t, e_r, e_o, tm, rm, om)
        return alpha.reshape(*lead, 3), visible.reshape(*lead, 3)

    # --- internals ------------------------------------------------------------------------------------------
    def _encodings(self, ego, *entities):
        """The masked inputs (`_inputs`) and the encodings e_s (M, H), e^k, e^j, e^l (M, E, H) of III-B."""
        e = self._inputs(ego, *entities)
        return e, self.f1(ego), self.f2(e["targets"]), self.f3(e["robots"]), self.f4(e["obstacles"])

    def _type_graphs(self, q, e_s, e_t, e_r, e_o, tm, rm, om):
        """The three robot-level graphs and their aggregation weights: h^a, h^r, h^b (M, 3, H), alpha^{h.}
        = softmax over the visible types of F1(e_s || h.) (M, 3), and the visible types (M, 3)."""
        h_types = torch.cat([self.gat_a(q, e_t, tm), self.gat_r(q, e_r, rm), self.gat_b(q, e_o, om)], -2)
        visible = torch.stack([_any(tm), _any(rm), _any(om)], dim=-1)  # (M, 3)
        return h_types, masked_softmax(self.F1(e_s, h_types), visible), visible

    def _inputs(self, ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask) -> dict:
        D = self.config.entity_dim
        rm, tm, om = robots_mask > 0.5, targets_mask > 0.5, obstacles_mask > 0.5
        return {
            "robots": _zero_masked(robots[..., :D], rm),
            "targets": _zero_masked(targets[..., :D], tm),
            "obstacles": _zero_masked(obstacles, om),
            "robots_mask": rm,
            "targets_mask": tm,
            "obstacles_mask": om,
        }

    def _movement(self, robots: torch.Tensor, rm: torch.Tensor, targets: torch.Tensor, tm: torch.Tensor):
        """mu_delta, eq. (3): (M, K, 2) predicted next target positions relative to robot i now."""
        # Robot nodes: robot i itself at relative position (and velocity) 0, then the other robots.
        nodes = torch.cat([torch.zeros_like(robots[..., :1, :]), robots], dim=-2)  # (M, R+1, D)
        node_mask = torch.cat([torch.ones_like(rm[..., :1]), rm], dim=-1)  # (M, R+1)
        if self.config.movement_target_frame:
            nodes = nodes.unsqueeze(-3) - targets.unsqueeze(-2)  # (M, K, R+1, D): robots seen from target k
            node_mask = node_mask.unsqueeze(-2).expand(nodes.shape[:-1])
        h_ra = self.gat_ra(self.f6(targets), self.f5(nodes), node_mask)  # (M, K, H)
        pred = targets[..., :2] + self.mu_out(h_ra)  # displacement added to the current relative position
        return _zero_masked(pred, tm)


def _any(mask: torch.Tensor) -> torch.Tensor:
    """(M, E) bool -> (M,) bool: at least one visible slot (ReduceMax in ONNX)."""
    return mask.to(torch.float32).amax(dim=-1) > 0.5


def _flatten(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Size, list[torch.Tensor]]:
    """Leading batch dims of `ego`, and the seven inputs with one batch dim, in `spec.OBS_KEYS` order."""
    lead = obs["ego"].shape[:-1]
    flat = []
    for key in spec.OBS_KEYS:
        x = obs[key]
        # entities (..., E, F); ego and masks (..., F)
        tail = 2 if key in ("robots", "targets", "obstacles") else 1
        flat.append(x.reshape(-1, *x.shape[x.dim() - tail :]))
    return lead, flat


class Critic(nn.Module):
    """Centralized value head v_phi(o, d_i) (III-B): two FC on [input || one-hot(i)] -> one value per robot.

    `forward(x)`: x is (..., N, E) environmental embeddings of the N robots of one episode step (critic_input
    "embeddings"), or a (..., S) global state ("state"); returns (..., N) values, one per robot id.
    """

    def __init__(self, config: CriticConfig) -> None:
        super().__init__()
        self.config = cfg = config
        # First FC layer on [x || one-hot(i)] written as W_x x + W_id[:, i] + b, so x is not copied N times.
        self.fc_in = nn.Linear(cfg.input_dim, cfg.hidden)
        self.id_weight = nn.Parameter(torch.empty(cfg.hidden, cfg.n_agents))
        bound = 1.0 / (cfg.input_dim + cfg.n_agents) ** 0.5
        nn.init.uniform_(self.id_weight, -bound, bound)
        self.fc_out = nn.Linear(cfg.hidden, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        if cfg.critic_input == "embeddings":
            if cfg.detach_embedding:
                x = x.detach()
            if x.shape[-2:] != (cfg.n_agents, cfg.embed_dim):
                raise ValueError(f"critic expects (..., {cfg.n_agents}, {cfg.embed_dim}): {list(x.shape)}")
            x = x.reshape(*x.shape[:-2], cfg.input_dim)
        elif x.shape[-1] != cfg.state_dim:
            raise ValueError(f"critic expects (..., {cfg.state_dim}) state, got {tuple(x.shape)}")
        hid = torch.relu(self.fc_in(x).unsqueeze(-2) + self.id_weight.t())  # (..., N, hidden)
        return self.fc_out(hid).squeeze(-1)
