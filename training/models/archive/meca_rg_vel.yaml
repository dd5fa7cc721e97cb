# deploy/train/meca_rg_dagger.yaml with the entity encoders reading velocities too (`use_entity_velocity: true`;
# the paper's f2..f4 see positions only). The question it answers: how much of the gap between the imitated
# actor (97.2 / 95.5% at 0.0 / 0.4) and its expert (99.3-99.7%) is the actor not seeing the neighbours' and
# targets' velocities that the expert uses? The observation already carries them (the agents estimate them from
# the mocap frames); the network ignores them unless this switch is on. One fresh run of all four stages.
seed: 1
targets: mpe-f5  # the escape dynamics it ran on (onboard/targets.py)
paper_pairs: all  # the success test it ran with (sim/task.py paper_all_pairs)
arch: rg
hidden: 128
use_entity_velocity: true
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
