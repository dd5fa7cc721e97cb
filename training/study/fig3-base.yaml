# Fig. 3 of the paper: training curves (greedy success vs updates) of MECA-DRL-RG, -HRG and -GAT on N6K2L2 at
# S_max 0.4 and 0.6. The curves come from the recipe every method of the comparison is trained by, its
# imitation phase (`deploy/train/meca_rg_dagger.yaml`: DAgger of the centralized expert, the target movement
# model fitted on the same data for rg), run at one target speed from the start instead of the speed
# curriculum: an "update" here is one DAgger iteration (50 steps of 128 envs collected, then 2 epochs over the
# aggregated data), and each is followed by the same greedy evaluation (256 episodes). The paper's curves are
# of its RL training; the recipe here starts every actor by imitation (as the fleet model was built), so the
# comparison is of how fast each actor learns the same task from the same expert. One file per method and
# speed in fig3/; seed 1 (`seed:` in a copy for another seed).
# The task is the fleet model's (deploy/train/meca_rg.yaml): the calibrated targets, the neighbour-pair success
# test, the expert's 0.1 s ORCA horizon between robots.
base: ../../deploy/train/meca_rg_dagger.yaml
targets: calibrated
paper_pairs: neighbour
torch_threads: 1
