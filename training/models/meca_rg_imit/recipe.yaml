# Imitation only: how close does DAgger of the tuned NODRL expert get to the expert's own
# 99.3 / 98.4% at 0.0 / 0.4 (`meca eval --policy expert`) when it trains longer and fits the movement model too?
# PPO from the imitated model kept lowering the low speeds (meca_rg_cont.yaml, meca_rg_lag.yaml), so this run
# measures the imitation ceiling first. Same actor as meca_rg_ppo.yaml (rg, width 128).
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
