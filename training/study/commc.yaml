base: ../../deploy/train/meca_rg.yaml
arch: commc
init_actor: training/models/study_commc_dagger/final.pt
torch_threads: 1
