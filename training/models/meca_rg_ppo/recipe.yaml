# MECA-DRL-RG on N=6, K=2, L=2 through the paper's speed curriculum (IV-C) with the issue-4 levers, each named:
# a DAgger warm start from the centralized expert (sim.baseline.NodrlPolicy with slots at 0.15 m, target
# feed-forward and dithering: `meca eval --policy expert`), then MAPPO with the success-aligned reward (paper
# reward + per-robot terms + success bonus + contact penalty); later stages keep replaying the earlier speeds so
# that the one shipped model handles all four; each stage hands its best greedy actor (success - 0.25 x contact
# rate) to the next. Width 128 as printed (IV-B).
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
