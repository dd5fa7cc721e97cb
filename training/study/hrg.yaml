base: ../../deploy/train/meca_rg.yaml
arch: hrg
init_actor: training/models/study_hrg_dagger/final.pt
torch_threads: 1
