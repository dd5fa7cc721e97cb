base: ../../deploy/train/meca_rg_dagger.yaml
arch: commd
torch_threads: 1
