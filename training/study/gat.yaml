base: ../../deploy/train/meca_rg.yaml
arch: gat
init_actor: training/models/study_gat_dagger/final.pt
torch_threads: 1
