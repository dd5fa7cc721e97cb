# The fleet model of the mpe-f5 targets (deploy/models/meca_rg_mpe.onnx; docs/results.md, earlier models): the four DAgger stages of
# meca_rg_dagger.yaml (imitation of the centralized expert through 0.0 -> 0.4 -> 0.8 -> 0.4, see there), then
# MAPPO at the missions' 0.4 with half of the envs replaying the earlier stages' speeds (0.0, 0.4, 0.8), the
# aligned reward, and an imitation anchor: each PPO loss adds bc_coef x the cross-entropy to the expert's action
# on every rollout state (`bc_coef`, as in DAPG). Plain PPO from an imitated actor lowered success here (README);
# anchored it keeps the low speeds and improves them a little. Stage 4: 30 updates, bc_coef 0.5 (8 critic-only
# first: imitation leaves the critic untrained); stage 5: 100 updates, bc_coef 0.2.
# How it ran, on 2 CPU cores: meca_rg_dagger.yaml's two runs (37.6 min), then this file on a copy of
# that run, twice (`meca train --config deploy/train/meca_rg.yaml --run-dir runs/meca_rg_bc --resume --restage`;
# stage 4 in 4.2 min, then stage 5, added to the file after stage 4 had run, in 14.2 min): 56.0 min and
# 7,142,400 agent-samples in all. A fresh run of this file runs the six stages in one go (keeping the DAgger
# data set across stage 1 -> 2, which the history's stop dropped).
seed: 1
targets: mpe-f5  # the escape dynamics it ran on (onboard/targets.py)
paper_pairs: all  # the success test it ran with (sim/task.py paper_all_pairs)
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
