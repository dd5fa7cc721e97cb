base: ../../deploy/train/meca_rg.yaml
arch: commd
init_actor: training/models/study_commd_dagger/final.pt
torch_threads: 1
