# The ring model for missions with `success: strict` (deploy/models/meca_rg_ring.onnx, deploy/mission-ring.yaml):
# the target strictly inside its group's hull, every member within D_thred of rho and even spacing. Episodes end
# on the strict test (`success_criterion`), and the DAgger expert puts its slots on the rho circle itself
# (`dagger.expert_slot_radius: 0.2`; `meca eval --policy expert --expert-slot-radius 0.2
# --expert-robot-horizon-s 0.1 --criterion strict` measures it). Imitation only, at the missions' speeds
# 0.0 -> 0.4 with replay of 0.0, the calibrated targets, the mission team N6K2L2. Warm start: the actor of
# meca_rg_dagger (imitation on the mpe-f5 targets, `init_actor`).
seed: 2
targets: calibrated
paper_pairs: neighbour
success_criterion: strict
init_actor: training/models/meca_rg_dagger/final.pt
arch: rg
hidden: 128
n_envs: 128
n_steps: 50
eval_episodes: 256
select_collision_weight: 0.25
checkpoint_every_s: 120
torch_threads: 1
reward:
  mode: aligned
dagger:
  steps_per_iter: 50
  epochs: 2
  train_movement: true
  expert_slot_radius: 0.2
stages:
  - {target_speed: 0.0, dagger_iters: 10, updates: 0, expert_robot_horizon_s: 0.1}
  - {target_speed: 0.4, dagger_iters: 14, updates: 0, mix_previous: 0.3, expert_robot_horizon_s: 0.1}
