# Imitation continued to target speed 0.8 (issue 4, session 4). `meca train --config deploy/train/meca_rg_imit2.yaml
# --run-dir runs/meca_rg_imit2 --resume --restage` on a copy of runs/meca_rg_imit (meca_rg_imit.yaml's finished run:
# stages 0 and 1 are its stages, unchanged). Stage 2 imitates at 0.8 an expert whose ORCA horizon between robots is
# 0.1 s (`meca eval --policy expert --expert-robot-horizon-s 0.1`: 99.1 / 99.9 / 78.8 / 3.2 against the default
# expert's 99.3 / 98.4 / 46.5 / 1.6), with 40% of the envs replaying 0.0 and 0.4; stage 3 consolidates at 0.4 with
# the same expert. No PPO.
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
