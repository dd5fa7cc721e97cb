# The imitation-only model training/models/meca_rg_dagger/model.onnx (the warm start of the fleet models), also the
# first four stages of meca_rg.yaml, which ships. DAgger of the centralized expert (sim.baseline.NodrlPolicy:
# slots at 0.15 m, target feed-forward, dithering) into the paper's actor (rg, width 128), the target-movement
# model fitted on the same data (`dagger.train_movement`), through the speed curriculum 0.0 -> 0.4 -> 0.8 with
# replay of earlier speeds (`mix_previous`), then a consolidation stage at the missions' 0.4; no PPO. From stage
# 2 on the expert's ORCA horizon between robots is 0.1 s (`expert_robot_horizon_s`; `meca eval --policy expert
# --expert-robot-horizon-s 0.1`: 99.4 / 99.7 / 76.2 / 3.4 against 99.3 / 98.4 / 46.5 / 1.6 with the default
# 0.2 s): robots pack closer round a fleeing target. No stage at 1.2: the expert passes ~3% there.
# How it ran: as two runs on 2 CPU cores, `meca train --config training/models/meca_rg_imit/recipe.yaml` (stages
# 0-1, 22.3 min), then this file on a copy of that run (`meca train --config deploy/train/meca_rg_dagger.yaml
# --run-dir runs/meca_rg_imit2 --resume --restage`: stages 2-3, 15.3 min). A fresh run of this file runs the
# four stages in one go; it differs from the two-run history only in keeping the DAgger data set across stage
# 1 -> 2 (a finished run drops it).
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
