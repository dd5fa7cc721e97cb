# PPO on top of the shipped imitated actor with an imitation anchor (issue 4): meca_rg.yaml's four DAgger
# stages, then 30 PPO updates at 0.4 (the aligned reward; half of the envs replay 0.0 and 0.8) whose loss adds
# 0.5 x the cross-entropy to the expert's action on every rollout state (`bc_coef`). Earlier PPO stages from an
# imitated actor lowered success (README); does the anchor keep it while the reward improves the rest?
# `meca train --config deploy/train/meca_rg_bc.yaml --run-dir runs/meca_rg_bc --resume --restage` on a copy of
# the shipped run (runs/meca_rg_imit2). Session 4: stage 4 took 4.2 min; `meca eval` (500 x 5) of its result:
# 97.4 / 95.8 / 81.7 / 5.2 (shipped: 97.2 / 95.5 / 79.0 / 7.4). Stage 5: 100 more updates, a weaker anchor.
seed: 1
arch: rg
hidden: 128
n_envs: 128
n_steps: 50
epochs: 4
minibatches: 4
lr: 0.0003
ent_coef: 0.001
eval_episodes: 256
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
  - {target_speed: 0.0, dagger_iters: 16, updates: 0}
  - {target_speed: 0.4, dagger_iters: 16, updates: 0, mix_previous: 0.25}
  - {target_speed: 0.8, dagger_iters: 16, updates: 0, mix_previous: 0.4, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, dagger_iters: 8, updates: 0, mix_previous: 0.5, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, updates: 30, critic_warmup: 8, mix_previous: 0.5, bc_coef: 0.5, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, updates: 100, critic_warmup: 0, mix_previous: 0.5, bc_coef: 0.2, expert_robot_horizon_s: 0.1}
