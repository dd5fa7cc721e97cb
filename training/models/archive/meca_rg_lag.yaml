# Continuation of deploy/train/meca_rg_ppo.yaml (`meca train --resume --restage` from that run's checkpoint):
# a fine-tuning stage at the mission's speed 0.4 with the robots' base lag randomized per env slot in
# [0, 0.08] s (sim.vecenv robot_lag_s: the pymunk plant's bases follow their setpoints with a 50 ms lag, which
# costs the shipped model about 3 points in `meca eval --robot-lag-s 0.05`), replaying the earlier stages'
# speeds on half of the envs. Everything but the stages equals meca_rg_ppo.yaml (--restage refuses any other change).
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
torch_threads: 1
reward:
  mode: aligned
  success_bonus: 10.0
  contact_penalty: 1.0
dagger:
  steps_per_iter: 50
  epochs: 2
stages:
  - {target_speed: 0.0, dagger_iters: 10, updates: 80}
  - {target_speed: 0.4, dagger_iters: 4, updates: 50, mix_previous: 0.25}
  - {target_speed: 0.8, dagger_iters: 4, updates: 25, mix_previous: 0.4}
  - {target_speed: 1.2, updates: 25, mix_previous: 0.5}
  - {target_speed: 0.4, updates: 40, mix_previous: 0.5, critic_warmup: 5, robot_lag_max_s: 0.08}
