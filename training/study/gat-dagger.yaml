base: ../../deploy/train/meca_rg_dagger.yaml
arch: gat
torch_threads: 1
