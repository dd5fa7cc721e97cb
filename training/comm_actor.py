"""Actors of the communication baselines MECA-DRL-CommC and MECA-DRL-CommD (paper IV-A, after Zhang et al.,
the paper's reference [17]).

The paper: CommC "adopts a graph communication mechanism, and uses LSTM to process the information of the
obstacles and targets" and reads global information; CommD is the same except that global information
cannot be used. Here, per robot i:
  encoder  h0_i = FC([f(s_i) || LSTM_t(targets of i) || LSTM_o(obstacles of i)]);
  rounds   for r = 1..comm_rounds: m_ji = ReLU(W_h h_j + W_p (s_j - s_i)[:D] + b) from every robot j whose
           message reaches i, a_i = mean_j m_ji (0 with none), h_i <- GRU(a_i, h_i);
  head     logits_i = MLP(h_i) over the 5 discrete actions; h_i is also the embedding the critic reads.
CommC reads every entity (no visual radius) and every robot talks to every robot; CommD reads the entities
within D^o (the plain observation) and talks only to the robots within D^o (sim/comm_policy.py holds the
rule and the observations). There is no target movement model (as hrg / gat).

Inputs are team rows (`sim.comm_policy.team_view`): every observation key has a member axis before its own
axes, member 0 is the robot itself, so one row holds what the team's messages are computed from and the
trainer's shuffled minibatches of single robots stay valid. The row's output is member 0's.

Choices the paper leaves open (ActorConfig fields where they are switches):
- `comm_rounds` = 2: information travels two hops (a neighbour relays what its neighbours see), the usual
  depth of graph communication policies; one GRU cell and one message map shared by all rounds (so one round
  model is exported, and the rounds can be changed without new parameters).
- Widths: every FC, LSTM and GRU is `hidden` wide (128 in IV-B); f and the encoder FC use ReLU.
- LSTM order (`comm_set_order`): "nearest_last" (default) reads the visible entities from the farthest to
  the nearest, so the nearest (most urgent to avoid or encircle) enters last and is the least washed out by
  the forget gate (as in LSTM crowd-navigation policies, Everett et al. 2018, GA3C-CADRL); the order is
  sorted here from the slots' relative positions, so it does not depend on the slot order. "nearest_first"
  is the other. The embedding of a type with no visible entity is 0; masked slots never reach the output.
- The message carries the sender's hidden state and its state relative to the receiver ([p_j - p_i], plus
  [v_j - v_i] with `use_entity_velocity`, as the other archs' robot encoders), so robots can avoid each other
  although the encoder reads no robot set: the robots enter through communication only.
- Who talks to whom: `comm_adjacency` (the rule of sim/comm_policy.py).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import torch
from torch import nn

from onboard import spec
from training.networks import _POLICY_OUT_GAIN, COMM_ARCHS, COMM_SET_ORDERS, ActorConfig, ActorOutputs, _mlp

_MASKED_KEY = -1e9  # sort key of masked slots: after every visible one


def comm_adjacency(ego: torch.Tensor, robots_mask: torch.Tensor, local: bool) -> torch.Tensor:
    """(..., T, 4) egos and (..., T, R) robot masks of team members -> (..., T, T) bool, [a, b]: b reaches a.

    Both members see at least one robot (padded members see none) and, when `local`, their float32 ego
    positions lie within D^o; never a member to itself. `sim.comm_policy.neighbour_mask` in numpy.
    """
    present = robots_mask.amax(dim=-1) > 0.5
    t = ego.shape[-2]
    eye = torch.eye(t, dtype=torch.bool, device=ego.device)
    adj = present.unsqueeze(-1) & present.unsqueeze(-2) & ~eye
    if local:
        dx = ego[..., None, :, 0] - ego[..., :, None, 0]  # [a, b]: p_b - p_a
        dy = ego[..., None, :, 1] - ego[..., :, None, 1]
        adj = adj & (torch.sqrt(dx * dx + dy * dy) <= spec.VISUAL_RADIUS_M)
    return adj


def _last_used(used: torch.Tensor) -> int:
    """(E,) bool -> 1 + the index of the last True (0 when none)."""
    return int(_last_used_per_row(used.unsqueeze(0))[0])


def _last_used_per_row(used: torch.Tensor) -> torch.Tensor:
    """(M, E) bool -> (M,) int64: 1 + the index of each row's last True (0 when none)."""
    e = used.shape[-1]
    pos = torch.arange(1, e + 1, device=used.device)
    return torch.where(used, pos, torch.zeros_like(pos)).amax(dim=-1) if e else used.new_zeros(used.shape[0])


def _padding_groups(robots_mask, targets_mask, obstacles_mask) -> list[torch.Tensor] | None:
    """Rows (M, T, ...) grouped by what `_cut_padding` would keep of each alone (members, target slots,
    obstacle slots): the row indices of each group, or None when every row keeps the same."""
    members = _last_used_per_row(robots_mask.amax(dim=-1) > 0.5).clamp(min=1)
    k = _last_used_per_row((targets_mask > 0.5).any(dim=1))
    lo = _last_used_per_row((obstacles_mask > 0.5).any(dim=1))
    width = (robots_mask.shape[1] + 1, targets_mask.shape[-1] + 1, obstacles_mask.shape[-1] + 1)
    signature = (members * width[1] + k) * width[2] + lo
    kinds, group = torch.unique(signature, return_inverse=True)
    if kinds.shape[0] == 1:
        return None
    return [(group == g).nonzero().squeeze(-1) for g in range(kinds.shape[0])]


def _cut_padding(ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask):
    """Team rows (M, T, ...) without the trailing member columns in which no row has a member that sees a
    robot, and without the trailing target / obstacle slots that no member of any row sees. Exact: such a
    member has no edge in `comm_adjacency` (it neither sends nor receives), and a masked slot never reaches
    `SetLSTM`'s output; member 0, the row's own robot, always stays. A batch of one team size padded to the
    largest team of the curriculum (N6 rows padded to ten members, six obstacle slots for two) drops that
    padding from the encoder's LSTMs and from the rounds' member pairs."""
    t = max(1, _last_used((robots_mask.amax(dim=-1) > 0.5).any(dim=0)))
    k = _last_used((targets_mask > 0.5).flatten(0, 1).any(dim=0))
    lo = _last_used((obstacles_mask > 0.5).flatten(0, 1).any(dim=0))
    return (
        ego[:, :t],
        robots[:, :t],
        robots_mask[:, :t],
        targets[:, :t, :k],
        targets_mask[:, :t, :k],
        obstacles[:, :t, :lo],
        obstacles_mask[:, :t, :lo],
    )


def _row_groups(rows: torch.Tensor, proj: torch.Tensor) -> torch.Tensor:
    """(M, T) int64 -> (M,) the group of each row, equal rows in one group (`torch.unique(dim=0)`'s inverse,
    without its row-by-row comparisons): rows hashed by `proj`, a fixed random (T,) float64 projection, the
    grouping checked exactly, and the exact grouping taken if a hash collided."""
    _, group = torch.unique(rows.double() @ proj, return_inverse=True)
    first = torch.full((int(group.max()) + 1,), rows.shape[0], dtype=torch.int64, device=rows.device)
    first.scatter_reduce_(0, group, torch.arange(rows.shape[0], device=rows.device), reduce="amin")
    if bool((rows[first][group] != rows).any()):
        return torch.unique(rows, dim=0, return_inverse=True)[1]
    return group


class SetLSTM(nn.Module):
    """LSTM over the visible entities of a padded set, in order of distance; its hidden state after the last.

    x (M, E, F) with the relative position in x[..., :2], mask (M, E) bool -> (M, H); 0 where none is visible.
    The visible entities are sorted to the front (farthest first for nearest_last), the LSTM runs over all E
    steps and the output after the last visible one is read, so masked steps come after it and never count.
    """

    def __init__(self, in_dim: int, hidden: int, nearest_last: bool) -> None:
        super().__init__()
        self.hidden = hidden
        self.nearest_last = nearest_last
        self.lstm = nn.LSTM(in_dim, hidden, batch_first=True)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] == 0:
            return x.new_zeros(x.shape[0], self.hidden)
        # Every slot visible (CommC once padding is cut): the LSTM's state after its last step is the output.
        # Never while tracing for the ONNX export, which must keep the masked computation.
        every = not torch.jit.is_tracing() and bool(mask.all())
        if not every:
            x = torch.where(mask.unsqueeze(-1), x, torch.zeros_like(x))
        dist = torch.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1])
        key = torch.where(mask, dist if self.nearest_last else -dist, torch.full_like(dist, _MASKED_KEY))
        order = torch.argsort(key, dim=-1, descending=True)
        xs = torch.gather(x, 1, order.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
        out, (h_n, _) = self.lstm(xs)  # (M, E, H), (1, M, H)
        if every:
            return h_n[0]
        n = mask.to(torch.int64).sum(dim=-1)
        last = (n - 1).clamp(min=0).view(-1, 1, 1).expand(-1, 1, self.hidden)
        h = torch.gather(out, 1, last).squeeze(1)
        return torch.where((n > 0).unsqueeze(-1), h, torch.zeros_like(h))


class CommActor(nn.Module):
    """Decentralized actor of MECA-DRL-CommC / CommD: team rows -> member 0's action values (module docstring).

    Built by `training.networks.Actor(config)` for arch commc / commd, and used by the trainer as an Actor
    (outputs, forward, embed, policy_parameters, movement_parameters).
    """

    def __init__(self, config: ActorConfig) -> None:
        super().__init__()
        if config.arch not in COMM_ARCHS:
            raise ValueError(f"CommActor needs arch in {COMM_ARCHS}, got {config.arch!r}")
        self.config = cfg = config
        self.local = cfg.arch == "commd"
        H, D = cfg.hidden, cfg.entity_dim
        last = cfg.comm_set_order == "nearest_last"
        # Encoder: own state, the target set and the obstacle set -> h0.
        self.f_ego = _mlp([spec.EGO_DIM, H], last_activation=True)
        self.lstm_t = SetLSTM(D, H, last)
        self.lstm_o = SetLSTM(spec.OBSTACLE_FEAT_DIM, H, last)
        self.fc_h0 = _mlp([3 * H, H], last_activation=True)
        # One round: message map on [h_j || s_j - s_i] (as two linear maps, so h_j is mapped once per sender),
        # mean over the senders, GRU update (written out, so that it exports to plain ONNX ops).
        self.msg_h = nn.Linear(H, H)
        self.msg_rel = nn.Linear(D, H, bias=False)
        self.gru_x = nn.Linear(H, 3 * H)
        self.gru_h = nn.Linear(H, 3 * H)
        self.policy_head = _mlp([H, H, spec.N_ACTIONS], last_activation=False)
        self.dedupe_members = True  # compute what a batch repeats once, without its padding (`outputs_flat`)
        self._projections: dict[int, torch.Tensor] = {}  # row hashes (`_distinct_members`, teams), per width
        with torch.no_grad():
            self.policy_head[-1].weight.mul_(_POLICY_OUT_GAIN)
            self.policy_head[-1].bias.zero_()

    # --- parameter groups (no movement model) ---------------------------------------------------------------
    def movement_parameters(self) -> Iterator[nn.Parameter]:
        return iter(())

    def policy_parameters(self) -> Iterator[nn.Parameter]:
        return self.parameters()

    # --- the three parts of one robot's step (exported one by one: training/comm_export.py) ----------------
    def encode(
        self,
        ego: torch.Tensor,
        targets: torch.Tensor,
        targets_mask: torch.Tensor,
        obstacles: torch.Tensor,
        obstacles_mask: torch.Tensor,
    ) -> torch.Tensor:
        """A robot's own observation (M, ...) -> its initial hidden state h0 (M, H)."""
        D = self.config.entity_dim
        e_s = self.f_ego(ego)
        h_t = self.lstm_t(targets[..., :D], targets_mask > 0.5)
        h_o = self.lstm_o(obstacles, obstacles_mask > 0.5)
        return self.fc_h0(torch.cat([e_s, h_t, h_o], dim=-1))

    def round_update(
        self,
        hidden: torch.Tensor,
        ego: torch.Tensor,
        neighbour_hidden: torch.Tensor,
        neighbour_ego: torch.Tensor,
        neighbour_mask: torch.Tensor,
    ) -> torch.Tensor:
        """One round for receivers (..., H), (..., 4) from senders (..., S, H), (..., S, 4), mask (..., S).
        Masked sender slots may hold anything (the exported round's contract): they are zeroed first."""
        mask = neighbour_mask > 0.5
        keep = mask.unsqueeze(-1)
        neighbour_hidden = torch.where(keep, neighbour_hidden, torch.zeros_like(neighbour_hidden))
        neighbour_ego = torch.where(keep, neighbour_ego, torch.zeros_like(neighbour_ego))
        return self._update(hidden, ego, self.msg_h(neighbour_hidden), neighbour_ego, mask)

    def head(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.policy_head(hidden)

    def _update(self, hidden, ego, sent, sender_ego, mask: torch.Tensor) -> torch.Tensor:
        """The round after the senders' W_h h_j + b (`sent`, (..., S, H) or broadcastable to it)."""
        D = self.config.entity_dim
        rel = (sender_ego - ego.unsqueeze(-2))[..., :D]  # s_j - s_i
        msg = torch.relu(sent + self.msg_rel(rel))
        # the mean over the senders as one product with weights 1 / count (0 for a robot that sends nothing)
        weight = mask.to(msg.dtype)
        weight = weight / weight.sum(dim=-1, keepdim=True).clamp(min=1.0)
        agg = (weight.unsqueeze(-2) @ msg).squeeze(-2)
        return self._gru(agg, hidden)

    def _gru(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """torch.nn.GRUCell's update, h' = (1 - z) n + z h."""
        xr, xz, xn = self.gru_x(x).chunk(3, dim=-1)
        hr, hz, hn = self.gru_h(h).chunk(3, dim=-1)
        r = torch.sigmoid(xr + hr)
        z = torch.sigmoid(xz + hz)
        n = torch.tanh(xn + r * hn)
        return (1.0 - z) * n + z * h

    def _distinct_members(self, parts: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Flat member inputs (MT, ...) -> (first, inverse): a row of each distinct member observation and,
        per row, the index of its observation among them; None when every row is distinct.

        Rows are hashed by a fixed random projection in float64 and grouped by hash; the grouping is then
        checked exactly (every row equal to its group's first). A row that is not (its hash collided, e.g.
        with a row that differs only by a velocity of 1e-34 that the float64 sum rounds away) becomes a
        group of its own, so a collision costs a little of the saving, never a wrong output. (Giving up on
        the whole batch instead cost one PPO minibatch in eight its saving: ten times the work.)"""
        mt = parts[0].shape[0]
        key = torch.cat([p.reshape(mt, -1) for p in parts], dim=-1).detach()
        proj = self._hash_projection(key.shape[1], key.device)
        uniq, inverse = torch.unique(key.double() @ proj, return_inverse=True)
        if uniq.shape[0] == mt:
            return None
        rows = torch.arange(mt, device=key.device)
        first = torch.full((uniq.shape[0],), mt, dtype=torch.int64, device=key.device)
        first.scatter_reduce_(0, inverse, rows, reduce="amin")
        apart = (key[first][inverse] != key).any(dim=-1)
        if bool(apart.any()):
            odd = rows[apart]
            inverse = inverse.clone()
            inverse[odd] = torch.arange(first.shape[0], first.shape[0] + odd.shape[0], device=key.device)
            first = torch.cat([first, odd])
        return first, inverse

    def _hash_projection(self, width: int, device: torch.device) -> torch.Tensor:
        proj = self._projections.get(width)
        if proj is None:
            gen = torch.Generator().manual_seed(width)
            proj = self._projections[width] = torch.rand(width, generator=gen, dtype=torch.float64) + 0.5
        return proj.to(device)

    # --- the actor interface of training.networks.Actor -----------------------------------------------------
    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return self.outputs(obs).logits

    def embed(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return self.outputs(obs).embedding

    def predict_targets(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        raise ValueError(f"arch {self.config.arch!r} has no target movement model")

    def outputs(self, obs: Mapping[str, torch.Tensor]) -> ActorOutputs:
        """Team rows with any leading batch dims (..., T, ...) -> member 0's logits and hidden state."""
        lead = obs["ego"].shape[:-2]
        flat = [obs[k].reshape(-1, *obs[k].shape[len(lead) :]) for k in spec.OBS_KEYS]
        out = self.outputs_flat(*flat)
        return ActorOutputs(
            out.logits.reshape(*lead, spec.N_ACTIONS), out.embedding.reshape(*lead, self.config.hidden), None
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
        """Team rows with one batch dim (M, T, ...), positional in `spec.OBS_KEYS` order.

        What a batch repeats is computed once (`dedupe_members`; exact, see `_distinct_members`):
        - h0 of each distinct member observation: a team's rows hold copies of the same members
          (`sim.comm_policy.team_view`), so a batch of whole teams (a rollout step, a PPO minibatch of
          env-steps, a DAgger minibatch of team blocks) repeats each T times;
        - the rounds before the last, once per distinct team: a member's state after them depends only on
          the row's members (the same multiset of observations), not on their order, so rows holding the
          same team (every row of a team when it has at most T robots) share it;
        - the last round's message maps W_h h_j + b, once per distinct state; the last round then updates
          member 0 of each row alone, reading its senders' states by index (`_team_rounds`).
        The encoder and the first round are the actor's cost; both drop by about T for whole teams. Up to
        float rounding the outputs are those of the plain computation (`dedupe_members` off): the senders'
        mean is one weighted product (`_update`), which needs finite states in masked sender slots.
        Padding is cut first (`_cut_padding`): member columns and entity slots that no row uses. A batch of
        several team sizes (a DAgger minibatch of the curriculum's teams) runs as one batch per padding
        signature (`_padding_groups`), each cut to its own size; the rows' outputs are the same.
        """
        inputs = (ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask)
        if not self.dedupe_members:
            return self._outputs_rows(*inputs)
        groups = _padding_groups(robots_mask, targets_mask, obstacles_mask)
        if groups is None:
            return self._outputs_rows(*_cut_padding(*inputs))
        outs = [self._outputs_rows(*_cut_padding(*(x[rows] for x in inputs))) for rows in groups]
        back = torch.argsort(torch.cat(groups))  # row r of the batch is row back[r] of the groups' outputs
        logits = torch.cat([o.logits for o in outs])[back]
        return ActorOutputs(logits, torch.cat([o.embedding for o in outs])[back], None)

    def _outputs_rows(
        self, ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask
    ) -> ActorOutputs:
        """`outputs_flat` of one batch of rows as they are (no grouping, no cut)."""
        m, t = ego.shape[:2]
        mt = m * t
        parts = (
            ego.reshape(mt, -1),
            targets.reshape(mt, *targets.shape[2:]),
            targets_mask.reshape(mt, *targets_mask.shape[2:]),
            obstacles.reshape(mt, *obstacles.shape[2:]),
            obstacles_mask.reshape(mt, *obstacles_mask.shape[2:]),
        )
        distinct = self._distinct_members(parts) if self.dedupe_members and mt > 1 else None
        adj = comm_adjacency(ego, robots_mask, self.local)  # (M, T, T)
        rounds = self.config.comm_rounds
        if distinct is None:
            h = self.encode(*parts).reshape(m, t, -1)
            if rounds == 0:
                return ActorOutputs(self.head(h[:, 0]), h[:, 0], None)
            h = self._rounds(h, ego, adj, rounds - 1)
            src, at = h.reshape(mt, -1), torch.arange(mt, device=h.device).reshape(m, t)
        else:
            first, member_id = distinct
            src = self.encode(*(p[first] for p in parts))  # (G, H): each distinct member once
            at = member_id.reshape(m, t)  # member p of row a is src[at[a, p]]
            if rounds == 0:
                return ActorOutputs(self.head(src[at[:, 0]]), src[at[:, 0]], None)
            if rounds > 1:
                src, at = self._team_rounds(src, at, ego, adj, rounds - 1)
        # The last round updates member 0 of each row; every sender is mapped once (W_h h_j + b on src).
        sent = self.msg_h(src)[at].unsqueeze(-3)  # (M, 1, T, H)
        h0 = src[at[:, :1]]  # (M, 1, H)
        h_self = self._update(h0, ego[:, :1], sent, ego.unsqueeze(-3), adj[:, :1])[:, 0]
        return ActorOutputs(self.head(h_self), h_self, None)

    def _team_rounds(self, src, at, ego, adj, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """n rounds updating every member, run on one row per distinct team (rows whose sorted member ids
        agree): returns the states after them (U T, H) and, per row and member, the index of its state."""
        m, t = at.shape
        ids, order = torch.sort(at, dim=1, stable=True)  # (M, T): the team and where each id sits
        team_of = _row_groups(ids, self._hash_projection(t, at.device))
        if int(team_of.max()) + 1 == m:  # no team repeats: every row's rounds
            h = self._rounds(src[at], ego, adj, n)
            return h.reshape(m * t, -1), torch.arange(m * t, device=at.device).reshape(m, t)
        rep = torch.full((int(team_of.max()) + 1,), m, dtype=torch.int64, device=at.device)
        rep.scatter_reduce_(0, team_of, torch.arange(m, device=at.device), reduce="amin")
        h_rep = self._rounds(src[at[rep]], ego[rep], adj[rep], n)  # (U, T, H)
        # member p of row a is the member of the same id in its team's first row: the k-th smallest id of
        # row a (k = back[a, p]) sits at in_rep[a, k] of that row
        in_rep = order[rep][team_of]  # (M, T)
        back = torch.argsort(order, dim=1)
        pos = torch.gather(in_rep, 1, back)
        return h_rep.reshape(-1, h_rep.shape[-1]), team_of.unsqueeze(-1) * t + pos

    def _rounds(self, h: torch.Tensor, ego: torch.Tensor, adj: torch.Tensor, n: int) -> torch.Tensor:
        """n rounds updating every member of rows (M, T, ...)."""
        for _ in range(n):
            h = self._update(h, ego, self.msg_h(h).unsqueeze(-3), ego.unsqueeze(-3), adj)
        return h


__all__ = ["COMM_ARCHS", "COMM_SET_ORDERS", "CommActor", "SetLSTM", "comm_adjacency"]
