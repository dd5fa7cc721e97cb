"""Where a trained actor's attention aggregation puts its weight (`meca study attention`).

The robot-level graphs of MECA-DRL-RG and -HRG (paper III-B) are mixed by a softmax over the entity types,
alpha^{ha}, alpha^{hr}, alpha^{hb} (targets, robots, obstacles). If that softmax saturates on one type, the
actor no longer sees the other two, and their graphs get no gradient, so imitation cannot bring them back.
The probe flies the run's actor greedily on its own task (the team and the last stage's target speed of its
config) and reports, over the robot-steps where at least two types are visible, the mean weight of each type
and the share of robot-steps where one type holds more than `SATURATED` of the weight.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

SATURATED = 0.99  # one type's weight above this: the other types are as good as unseen
TYPES = ("targets", "robots", "obstacles")


def run_actor_file(run: Path) -> Path:
    """The actor of a run folder: final.pt, else checkpoint.pt (an unfinished run)."""
    for name in ("final.pt", "checkpoint.pt"):
        if (run / name).is_file():
            return run / name
    raise FileNotFoundError(f"{run}: neither final.pt nor checkpoint.pt")


def probe(run: str | Path, episodes: int = 32, steps: int = 60, seed: int = 7, speed: float | None = None):
    """The type weights of the run's actor (dict: run, arch, speed, robot_steps, mean weight per type,
    saturated share); arch gat has none (`mean` and `saturated` are None)."""
    import torch

    from training.checkpoint import load_checkpoint
    from training.config import config_from_dict
    from training.mappo import Trainer
    from training.ppo import flat, to_torch

    run = Path(run)
    cfg = config_from_dict(json.loads((run / "train_config.json").read_text()))
    cfg = dataclasses.replace(cfg, init_actor="")  # the run's own actor is loaded below
    v = cfg.stages[-1].target_speed if speed is None else speed
    out = dict(run=str(run), arch=cfg.arch, speed=v, robot_steps=0, mean=None, saturated=None)
    if cfg.arch not in ("rg", "hrg"):
        return out
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, Path(tmp))
    tr.actor.load_state_dict(load_checkpoint(run_actor_file(run))["actor"])
    tr.actor.eval()
    env = tr.eval_env(v, episodes, seed)
    obs = env.reset()
    weights = []
    with torch.no_grad():
        for _ in range(steps):
            obs_t = to_torch(obs)
            alpha, visible = tr.actor.type_weights(flat(obs_t, 2))
            several = visible.sum(-1) >= 2
            weights.append(alpha[several].numpy())
            action, _, _ = tr._act(obs_t, greedy=True)
            obs, _, _, _ = env.step(action.numpy())
    w = np.concatenate(weights)
    out.update(
        robot_steps=int(len(w)),
        mean=dict(zip(TYPES, (float(x) for x in w.mean(0)), strict=True)) if len(w) else None,
        saturated=float((w.max(-1) > SATURATED).mean()) if len(w) else None,
    )
    return out


def format_line(r: dict) -> str:
    if r["mean"] is None:
        why = "no attention aggregation" if r["arch"] not in ("rg", "hrg") else "no robot-step saw two types"
        return f"{r['run']} ({r['arch']}, v={r['speed']:.1f}): {why}"
    m = r["mean"]
    return (
        f"{r['run']} ({r['arch']}, v={r['speed']:.1f}): mean weight targets {m['targets']:.3f}, robots "
        f"{m['robots']:.3f}, obstacles {m['obstacles']:.3f}; one type > {SATURATED} in "
        f"{100 * r['saturated']:.1f}% of {r['robot_steps']} robot-steps"
    )


__all__ = ["SATURATED", "TYPES", "format_line", "probe", "run_actor_file"]
