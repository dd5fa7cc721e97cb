# Continuation of deploy/train/meca_rg_ppo.yaml (`meca train --resume --restage`): the same run, two more stages
# of MAPPO at the speeds where the first curriculum fell short of Table I (0.8, 1.2), each replaying the earlier
# speeds on half of the envs; then a consolidation stage at the mission's speed 0.4 that replays every earlier
# stage's speed on 3/4 of the envs (0.0 12.5%, 0.4 37.5%, 0.8 25%, 1.2 25%), because the 0.8 / 1.2 stages
# cost the low speeds a few points. Everything but the stages equals meca_rg_ppo.yaml (--restage refuses any
# other change). Run from runs/meca_rg/checkpoint.pt (the run of meca_rg_ppo.yaml); not shipped, because it
# lost more at 0.0 / 0.4 than it gained at 0.8 / 1.2 in `meca eval`.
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
  - {target_speed: 0.8, updates: 60, mix_previous: 0.5, critic_warmup: 0}
  - {target_speed: 1.2, updates: 80, mix_previous: 0.5, critic_warmup: 0}
  - {target_speed: 0.4, updates: 50, mix_previous: 0.75, critic_warmup: 0}
