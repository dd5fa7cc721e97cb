# The fleet model for the calibrated task (deploy/models/meca_rg.onnx): the targets of the `calibrated` preset
# (onboard/targets.py), the paper criterion with neighbour pairs, and one actor for every team of paper Table
# II. DAgger of the centralized expert (sim.baseline.NodrlPolicy: slots at 0.15 m, target feed-forward,
# dithering, ORCA horizon 0.1 s between robots) through the speed curriculum 0.0 -> 0.4 -> 0.8 -> 1.2 with
# replay of earlier speeds (`mix_previous`) and a consolidation stage at the missions' 0.4, each iteration's
# env slots split across seven team sizes (`teams`: groups of 3, 4 and 5, Table II's four teams among them);
# then 30 + 60 + 80 MAPPO updates at 0.4 on N6K2L2 (the critic reads six robots) with the imitation anchor
# (`bc_coef` 0.5, then 0.3, then 0.15, as in DAPG). Warm start: the actor of meca_rg_dagger (imitation on the
# mpe-f5 targets, `init_actor`).
# How it ran (`meca train --config deploy/train/meca_rg.yaml --run-dir runs/meca_rg`): stages 0-1 with one torch
# thread beside another training run, then resumed four times with `--resume --restage`: two threads from
# stage 2, stage 4 cut from 8 to 5 DAgger iterations before it started, stage 6 (60 updates) added after
# stage 5 had run and stage 7 (80 updates) after stage 6 had run; 102.7 min of the trainer's wall-clock and
# 9,064,000 agent-samples in all (docs/results.md). A fresh run of this file runs the eight stages in one go.
seed: 1
targets: calibrated
paper_pairs: neighbour
init_actor: training/models/meca_rg_dagger/final.pt
teams: [N6K2L2, N6K2L4, N6K2L6, N7K2L2, N8K2L2, N9K3L2, N10K2L3]
arch: rg
hidden: 128
n_envs: 140
n_steps: 50
epochs: 4
minibatches: 4
lr: 0.0003
ent_coef: 0.001
eval_episodes: 280
select_collision_weight: 0.25
checkpoint_every_s: 120
torch_threads: 2
reward:
  mode: aligned
  success_bonus: 10.0
  contact_penalty: 1.0
dagger:
  steps_per_iter: 50
  epochs: 2
  train_movement: true
stages:
  - {target_speed: 0.0, dagger_iters: 6, updates: 0, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, dagger_iters: 10, updates: 0, mix_previous: 0.25, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.8, dagger_iters: 8, updates: 0, mix_previous: 0.4, expert_robot_horizon_s: 0.1}
  - {target_speed: 1.2, dagger_iters: 8, updates: 0, mix_previous: 0.5, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, dagger_iters: 5, updates: 0, mix_previous: 0.6, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, updates: 30, critic_warmup: 8, mix_previous: 0.5, bc_coef: 0.5, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, updates: 60, critic_warmup: 0, mix_previous: 0.5, bc_coef: 0.3, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, updates: 80, critic_warmup: 0, mix_previous: 0.5, bc_coef: 0.15, expert_robot_horizon_s: 0.1}
