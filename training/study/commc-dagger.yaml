base: ../../deploy/train/meca_rg_dagger.yaml
arch: commc
torch_threads: 1
