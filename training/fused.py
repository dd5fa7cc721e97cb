"""The inference graph of the MECA-DRL-RG actor with fewer, larger ONNX ops: the same function, rearranged.

`meca export --graph fused` (the default for arch "rg") exports this instead of `Actor.outputs_flat`. The robot
runs one observation per 0.1 s tick, where onnxruntime's cost is mostly per node, not per multiply (a width-64
actor, a quarter of the weights, is no faster than width 128: docs/results.md). What changes, each exact algebra
(float rounding aside, checked against the Actor to 1e-5 in tests/training/test_fused.py):

- GAT (eq. 2) projects every key with W before the weighted sum; here the sum runs first and W once per query:
  sum_e alpha_e W x_e = W sum_e alpha_e x_e; the key scores use the precomputed vector a_k^T W.
- Everything that reads the ego embedding e_s (the three GATs' query scores, the query halves of F1 and F2 and
  e_s's block of the total-embedding FC, with their biases) is one matrix product, split afterwards; encoders
  that read the same input (f2 and f6 on the targets, plus the position half of the trajectory net's first
  layer; f3 and f5 on the robots) are one product each.
- The movement model's ego node sits at relative position 0, so its embedding f5(0) = ReLU(b5) and its key
  score are constants; it is always visible, so its softmax needs no mask and no dynamic-shape ops (the
  reference builds zeros_like / ones_like nodes for it).
- Masks become booleans once; a masked slot's content never reaches the output (Where, not multiply, so not
  even a NaN in a masked slot does).
Only arch "rg" with the paper's inputs (no movement_target_frame) has a fused form; other actors export the
reference graph.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from training.networks import _NEG_FILL, Actor

__all__ = ["FusedPolicy", "supports_fused"]


def supports_fused(actor: Actor) -> bool:
    cfg = actor.config
    return cfg.arch == "rg" and not cfg.movement_target_frame


def _lin(layer: nn.Sequential | nn.Linear) -> nn.Linear:
    return layer[0] if isinstance(layer, nn.Sequential) else layer


class FusedPolicy(nn.Module):
    """(ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask) -> (logits, predicted)."""

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        if not supports_fused(actor):
            raise ValueError(f"no fused graph for arch {actor.config.arch!r} / movement_target_frame")
        a = copy.deepcopy(actor).cpu().float().eval()
        cfg = a.config
        H, D = cfg.hidden, cfg.entity_dim
        self.D, self.H, self.slope = D, H, cfg.leaky_relu_slope

        def p(t: torch.Tensor) -> nn.Parameter:
            return nn.Parameter(t.detach().clone().contiguous(), requires_grad=False)

        with torch.no_grad():
            f1, f2, f3, f4, f5, f6 = (_lin(getattr(a, n)) for n in ("f1", "f2", "f3", "f4", "f5", "f6"))
            self.W_ego, self.b_ego = p(f1.weight.t()), p(f1.bias)

            # GAT score vectors: query part a_q^T W, key part a_k^T W (GraphAttention.forward)
            def score_vectors(g):
                return g.a[:H] @ g.W.weight, g.a[H:] @ g.W.weight

            qa, ka = score_vectors(a.gat_a)
            qr, kr = score_vectors(a.gat_r)
            qb, kb = score_vectors(a.gat_b)
            qra, kra = score_vectors(a.gat_ra)
            self.k_a, self.k_r, self.k_b = p(ka), p(kr), p(kb)
            self.W_a, self.W_r, self.W_b = (
                p(a.gat_a.W.weight.t()),
                p(a.gat_r.W.weight.t()),
                p(a.gat_b.W.weight.t()),
            )
            # e_s consumers: 3 GAT query scores, F1 and F2 query halves, fc_env e_s block (with biases)
            f1w, f2w = a.F1.fc1.weight, a.F2.fc1.weight
            env = _lin(a.fc_env)
            w_env = env.weight  # (H, 3H) on [h_pa || h || e_s]
            self.W_es = p(
                torch.cat(
                    [
                        qa[:, None],
                        qr[:, None],
                        qb[:, None],
                        f1w[:, :H].t(),
                        f2w[:, :H].t(),
                        w_env[:, 2 * H :].t(),
                    ],
                    dim=1,
                )
            )
            self.b_es = p(torch.cat([torch.zeros(3), a.F1.fc1.bias, a.F2.fc1.bias, env.bias]))
            self.W_f1x, self.v_f1 = p(f1w[:, H:].t()), p(a.F1.fc2.weight[0])
            self.W_f2x, self.v_f2 = p(f2w[:, H:].t()), p(a.F2.fc2.weight[0])
            self.W_env_pa, self.W_env_h = p(w_env[:, :H].t()), p(w_env[:, H : 2 * H].t())
            # targets: f2 | f6 | the position half of traj's first layer (+ its bias)
            t1, t2 = a.traj[0], a.traj[2]
            pos_block = torch.zeros(D, H)
            pos_block[:2] = t1.weight[:, 2:].t()  # p_k is the first two features of a target slot
            self.W_tgt = p(torch.cat([f2.weight.t(), f6.weight.t(), pos_block], dim=1))
            self.b_tgt = p(torch.cat([f2.bias, f6.bias, t1.bias]))
            self.W_traj_pred, self.W_traj2, self.b_traj2 = (
                p(t1.weight[:, :2].t()),
                p(t2.weight.t()),
                p(t2.bias),
            )
            # robots: f3 | f5
            self.W_rob = p(torch.cat([f3.weight.t(), f5.weight.t()], dim=1))
            self.b_rob = p(torch.cat([f3.bias, f5.bias]))
            self.W_obs, self.b_obs = p(f4.weight.t()), p(f4.bias)
            # movement model: ego node embedding ReLU(b5) and its key score; robots' key score vector
            k0 = torch.relu(f5.bias)
            self.k0 = p(k0)
            self.c0 = p((k0 @ kra).reshape(1))
            self.q_ra, self.k_ra = p(qra[:, None]), p(kra)
            self.W_ra = p(a.gat_ra.W.weight.t())
            self.W_mu, self.b_mu = p(a.mu_out.weight.t()), p(a.mu_out.bias)
            h1, h2 = a.policy_head[0], a.policy_head[2]
            self.W_p1, self.b_p1, self.W_p2, self.b_p2 = (
                p(h1.weight.t()),
                p(h1.bias),
                p(h2.weight.t()),
                p(h2.bias),
            )

    def _gat(self, s_q, keys, k_vec, mask, mask_f, W):
        """Robot-level GAT with one query: s_q (M, 1), keys (M, E, H) -> (M, 1, H)."""
        s = F.leaky_relu(s_q + keys @ k_vec, self.slope)  # (M, E)
        alpha = torch.softmax(torch.where(mask, s, _NEG_FILL), dim=-1) * mask_f
        return torch.relu((alpha.unsqueeze(1) @ keys) @ W)

    def forward(self, ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask):
        H, D = self.H, self.D
        rm, tm, om = robots_mask > 0.5, targets_mask > 0.5, obstacles_mask > 0.5
        rm_f, tm_f, om_f = rm.float(), tm.float(), om.float()
        tm3 = tm.unsqueeze(-1)
        r_in = torch.where(rm.unsqueeze(-1), robots[..., :D], 0.0)
        t_in = torch.where(tm3, targets[..., :D], 0.0)
        o_in = torch.where(om.unsqueeze(-1), obstacles, 0.0)

        e_s = torch.relu(ego @ self.W_ego + self.b_ego)  # (M, H)
        s_q, f1_q, f2_q, env_q = torch.split(e_s @ self.W_es + self.b_es, [3, H, H, H], dim=-1)
        e_t, e6, t1_pos = torch.split(t_in @ self.W_tgt + self.b_tgt, [H, H, H], dim=-1)
        e_t, e6 = torch.relu(e_t), torch.relu(e6)
        e_r, e5 = torch.split(torch.relu(r_in @ self.W_rob + self.b_rob), [H, H], dim=-1)
        e_o = torch.relu(o_in @ self.W_obs + self.b_obs)

        # Graph modeling (three GATs) and attention aggregation F1 over the visible types.
        sq_a, sq_r, sq_b = torch.split(s_q, [1, 1, 1], dim=-1)
        h_types = torch.cat(
            [
                self._gat(sq_a, e_t, self.k_a, tm, tm_f, self.W_a),
                self._gat(sq_r, e_r, self.k_r, rm, rm_f, self.W_r),
                self._gat(sq_b, e_o, self.k_b, om, om_f, self.W_b),
            ],
            dim=1,
        )  # (M, 3, H)
        s1 = torch.relu(f1_q.unsqueeze(1) + h_types @ self.W_f1x) @ self.v_f1  # (M, 3)
        vis_f = torch.cat(
            [tm_f.amax(-1, keepdim=True), rm_f.amax(-1, keepdim=True), om_f.amax(-1, keepdim=True)], dim=-1
        )
        alpha1 = torch.softmax(torch.where(vis_f > 0.5, s1, _NEG_FILL), dim=-1) * vis_f
        h = (alpha1.unsqueeze(1) @ h_types).squeeze(1)  # (M, H)

        # Target movement model mu_delta: queries f6(targets), keys [ReLU(b5) (ego node), f5(robots)].
        q = e6 @ self.q_ra  # (M, K, 1)
        s_r = F.leaky_relu(q + (e5 @ self.k_ra).unsqueeze(1), self.slope)  # (M, K, R)
        s_r = torch.where(rm.unsqueeze(1), s_r, _NEG_FILL)
        s_0 = F.leaky_relu(q + self.c0, self.slope)  # (M, K, 1): the ego node, always visible
        alpha = torch.softmax(torch.cat([s_0, s_r], dim=-1), dim=-1)
        pooled = alpha[..., :1] * self.k0 + alpha[..., 1:] @ e5  # (M, K, H)
        h_ra = torch.relu(pooled @ self.W_ra)
        pred = torch.where(tm3, t_in[..., :2] + (h_ra @ self.W_mu + self.b_mu), 0.0)  # (M, K, 2)

        # Trajectory embedding of [pred || p_k] and attention F2 over the visible targets.
        h_pk = torch.relu(torch.relu(pred @ self.W_traj_pred + t1_pos) @ self.W_traj2 + self.b_traj2)
        s2 = torch.relu(f2_q.unsqueeze(1) + h_pk @ self.W_f2x) @ self.v_f2  # (M, K)
        alpha2 = torch.softmax(torch.where(tm, s2, _NEG_FILL), dim=-1) * tm_f
        h_pa = (alpha2.unsqueeze(1) @ h_pk).squeeze(1)

        h_e = torch.relu(h_pa @ self.W_env_pa + h @ self.W_env_h + env_q)
        logits = torch.relu(h_e @ self.W_p1 + self.b_p1) @ self.W_p2 + self.b_p2
        return logits, pred
