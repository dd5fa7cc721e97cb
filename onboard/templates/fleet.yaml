# The fleet: who flies, how the processes reach each other, and what each robot can do.
# Loaded by onboard.config.load_fleet; check it with `meca config check`. Unknown keys are errors.
# Relative paths are relative to this file's folder. Units: SI (m, m/s, m/s^2).
fileversion: 1

# Name of the fleet in every key expression (meca/<fleet>/...): letters, digits, '_' and '-'.
fleet: demo

# sim: a simulated plant (sim/) publishes the mocap frames and executes the commands;
# real: a mocap bridge and the robots' own bases do. The onboard agents cannot tell them apart.
backend: sim

# Mission commands are signed with HMAC-SHA256 under the fleet key. The key is read from the environment
# variable key_env when it is set, else from key_file (hex, '#' comments allowed).
# keys/dev.key is a PUBLIC demo key: a lab replaces it (see the comment in that file).
auth:
  key_file: keys/dev.key
  key_env: MECA_FLEET_KEY
  # Robot commands and statuses carry an HMAC-SHA256 under the robot's own key: "derived" from the fleet key
  # here (keeps out whoever lacks it), or a folder of <robot id>.key files (`meca keys robots`).
  robot_keys: derived

# Zenoh session config of each role. Loopback peers for the single-machine demo and the tests;
# fleet-lab.yaml shows a ground-station router with robots as clients.
zenoh:
  ground: zenoh/peer-loopback.json5
  robot: zenoh/peer-loopback.json5
  plant: zenoh/peer-loopback.json5

# Robot definitions in three layers (as Crazyswarm2's crazyflies.yaml): `all` holds defaults, a robot type
# overrides them, a robot's own keys override both. Keys: type, enabled, radius_m, max_speed_mps,
# max_accel_mps2, zenoh (a robot's own session config, e.g. its TLS identity), command_frame.
# command_frame: world (default) sends velocity commands in the mocap world frame; body sends them in the
# robot's own frame (x ahead), turned by the heading (yaw) its mocap body carries, as real omnidirectional
# bases take them. A body-frame robot whose mocap frame has no heading holds until the heading is back.
all:
  type: omni_base
  enabled: true

robot_types:
  # The robot of the paper (IV-A): a disc of radius 0.05 m with speed capped at 1 m/s.
  # max_accel_mps2 bounds the setpoint change the base must follow: the training dynamics change the velocity
  # by at most 0.75 m/s in one 0.1 s step (braking from 1 m/s against an opposite action), i.e. 7.5 m/s^2.
  omni_base:
    radius_m: 0.05
    max_speed_mps: 1.0
    max_accel_mps2: 8.0

# One entry per robot: id (used in key expressions), body (its rigid-body name in the mocap system;
# defaults to id), then any override.
robots:
  - {id: r1, body: r1}
  - {id: r2, body: r2}
  - {id: r3, body: r3}
  - {id: r4, body: r4}
  - {id: r5, body: r5}
  - {id: r6, body: r6}
