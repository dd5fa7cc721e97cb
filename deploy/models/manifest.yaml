# Policy models a fleet may run, written by `meca export`. Agents check sha256 against it.
models:
- name: meca_rg_ring
  file: meca_rg_ring.onnx
  sha256: 928f467024b446312dec907fd0609d168e11da80e525a16aaebd175cd0624bca
  created: '2026-12-17T05:22:34+00:00'
  arch: rg
  metadata:
    obs_layout_version: '1'
    obs_keys: ego,robots,robots_mask,targets,targets_mask,obstacles,obstacles_mask
    dt_s: '0.1'
    robot_max_speed_mps: '1.0'
    accel_mps2: '5.0'
    damping: '0.25'
    visual_radius_m: '1.6'
    n_actions: '5'
    pad_robots: '5'
    pad_targets: '2'
    pad_obstacles: '2'
    arch: rg
    hidden: '128'
    use_entity_velocity: 'false'
    movement_model: mu_delta
    actor_config: '{"arch": "rg", "hidden": 128, "leaky_relu_slope": 0.2, "movement_target_frame": false, "use_entity_velocity":
      false}'
    train_config_sha256: 1785c11cdd42f76490f9186d2dc884d911f03c44bbae23debf50c4d8a59c156b
    target_escape: vertex-f2.5-axis-s0.5
    software_version: meca-hil 0.1.0
    graph: fused
- name: meca_rg
  file: meca_rg.onnx
  sha256: ca722fa60bce61565447cdb25862374f3e9c53fbcea107522554e0756db0c57f
  created: '2026-12-17T10:07:46+00:00'
  arch: rg
  metadata:
    obs_layout_version: '1'
    obs_keys: ego,robots,robots_mask,targets,targets_mask,obstacles,obstacles_mask
    dt_s: '0.1'
    robot_max_speed_mps: '1.0'
    accel_mps2: '5.0'
    damping: '0.25'
    visual_radius_m: '1.6'
    n_actions: '5'
    pad_robots: '9'
    pad_targets: '3'
    pad_obstacles: '6'
    arch: rg
    hidden: '128'
    use_entity_velocity: 'false'
    movement_model: mu_delta
    actor_config: '{"arch": "rg", "hidden": 128, "leaky_relu_slope": 0.2, "movement_target_frame": false, "use_entity_velocity":
      false}'
    train_config_sha256: 8f8638987371aebf57be8b15240a72e344fc3b3442b5df8103b27cd05686f7e9
    target_escape: vertex-f2.5-axis-s0.5
    software_version: meca-hil 0.1.0
    graph: fused
