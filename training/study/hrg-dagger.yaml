base: ../../deploy/train/meca_rg_dagger.yaml
arch: hrg
torch_threads: 1
