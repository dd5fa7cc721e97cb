base: ../fig3-base.yaml
arch: hrg
stages:
  - {target_speed: 0.6, dagger_iters: 20, updates: 0, expert_robot_horizon_s: 0.1}
