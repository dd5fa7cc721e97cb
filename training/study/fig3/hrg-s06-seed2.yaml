base: hrg-s06.yaml
seed: 2
