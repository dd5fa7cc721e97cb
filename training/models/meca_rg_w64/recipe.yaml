# meca_rg_ppo.yaml at width 64 instead of the printed 128 (a narrower actor, reported beside the reference),
# with dagger.train_movement on (without it this width collapsed at the start of PPO). Tried for the onboard
# inference budget; measured: about as slow per 10 Hz call as width 128 (README "Benchmarks").
seed: 1
targets: mpe-f5  # the escape dynamics it ran on (onboard/targets.py)
paper_pairs: all  # the success test it ran with (sim/task.py paper_all_pairs)
arch: rg
hidden: 64
n_envs: 128
n_steps: 50
epochs: 4
minibatches: 4
lr: 0.0003
ent_coef: 0.001
eval_episodes: 256
select_collision_weight: 0.25
reward:
  mode: aligned
  success_bonus: 10.0
  contact_penalty: 1.0
dagger:
  steps_per_iter: 50
  epochs: 2
  train_movement: true  # without it this width collapsed at the start of PPO (training/config.py)
stages:
  - {target_speed: 0.0, dagger_iters: 10, updates: 80}
  - {target_speed: 0.4, dagger_iters: 4, updates: 50, mix_previous: 0.25}
  - {target_speed: 0.8, dagger_iters: 4, updates: 25, mix_previous: 0.4}
  - {target_speed: 1.2, updates: 25, mix_previous: 0.5}
