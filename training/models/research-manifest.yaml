# Research models, not for a fleet: pass this file explicitly to fly one in simulation, e.g.
# meca hil --model training/models/meca_rg_ppo/model.onnx --manifest training/models/research-manifest.yaml
models:
- name: meca_rg_dagger
  file: meca_rg_dagger/model.onnx
  sha256: 71ee4f66f285f8e3a5cab19100051c0e019f0cdf331eee7d00916de78dddbe59
  created: '2026-12-15T02:36:20+00:00'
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
    train_config_sha256: 467099172b034c664f33f222eb65ca4d9065e764211fa94f07dd8b7e1419d1e7
    software_version: meca-hil 0.1.0
    graph: fused
- name: meca_rg_mpe
  file: meca_rg_mpe/model.onnx
  sha256: 0773c91dbf136de59a162bfadd205f9ff68484e51e021f201e03bcb455f1aa42
  created: '2026-12-15T03:27:44+00:00'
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
    train_config_sha256: 962999296e3137fb55cc7dfe5b39f3841162fa98573858c91117709e99ffe204
    software_version: meca-hil 0.1.0
    graph: fused
- name: meca_rg_imit
  file: meca_rg_imit/model.onnx
  sha256: 965a6f6e5f420a1ee147acbe4ba9c3bbe4aeeb35d513df70b7bd620a633c3334
  created: '2026-12-15T01:41:54+00:00'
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
    train_config_sha256: ebbc2b04d5706726c67be92a42b18b743e502ffafbf166ca4bfd726ef3b38918
    software_version: meca-hil 0.1.0
    graph: fused
- name: meca_rg_ppo
  file: meca_rg_ppo/model.onnx
  sha256: 3da86b4e2e71ce8fbc4beb7d4a306c3624a9c276e1d9ca4744d821713d10885f
  created: '2026-12-14T19:19:40+00:00'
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
    train_config_sha256: e465d525b0cbbba3d5ce407b75c0d00d159be35a2232497eaa949a9be21fff11
    software_version: meca-hil 0.1.0
- name: meca_rg_w64
  file: meca_rg_w64/model.onnx
  sha256: 7b9ec20f5f79a32c4c2a6c740d6895b8aff6b4d7bcb66bbfd22892a7186c540a
  created: '2026-12-14T22:52:23+00:00'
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
    hidden: '64'
    use_entity_velocity: 'false'
    movement_model: mu_delta
    actor_config: '{"arch": "rg", "hidden": 64, "leaky_relu_slope": 0.2, "movement_target_frame": false, "use_entity_velocity":
      false}'
    train_config_sha256: d699157674974bf47d03ed79ba65863ae528fef7de156d483180948a1dfee1b4
    software_version: meca-hil 0.1.0
- name: study_hrg
  file: study_hrg/model.onnx
  sha256: 1d562f346980629a1d57dbd0a837da45852271390ca16ee574df1309507ddfcb
  created: '2026-12-17T20:39:31+00:00'
  arch: hrg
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
    arch: hrg
    hidden: '128'
    use_entity_velocity: 'false'
    movement_model: none
    actor_config: '{"arch": "hrg", "hidden": 128, "leaky_relu_slope": 0.2, "movement_target_frame": false, "use_entity_velocity":
      false}'
    train_config_sha256: 0b6a544255c6e5f6e8e66f2074f02a8925f4303bffb31e7774ab6ce55455ce29
    target_escape: vertex-f2.5-axis-s0.5
    software_version: meca-hil 0.1.0
    graph: reference
- name: study_gat
  file: study_gat/model.onnx
  sha256: 2acca54a92281fbfa04732f9d06c3e678edede71b5c23eb8d22ea0f1d929e91f
  created: '2026-12-18T00:34:27+00:00'
  arch: gat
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
    arch: gat
    hidden: '128'
    use_entity_velocity: 'false'
    movement_model: none
    actor_config: '{"arch": "gat", "hidden": 128, "leaky_relu_slope": 0.2, "movement_target_frame": false, "use_entity_velocity":
      false}'
    train_config_sha256: 1f11362d934f1cdba33c62ad2b07ee19bd683913c103678149c63a02fb8d5fea
    target_escape: vertex-f2.5-axis-s0.5
    software_version: meca-hil 0.1.0
    graph: reference
