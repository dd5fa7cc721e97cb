# A ring mission: the target strictly inside an even ring of its group (success: strict), flown by the ring
# model deploy/models/meca_rg_ring.onnx. Otherwise deploy/mission.yaml. Check it with `meca config check --mission deploy/mission-ring.yaml`.
# Relative paths are relative to this file's folder. Units: SI (m, s, m/s, m/s^2, Hz).
fileversion: 1

# The exported policy. Its sha256 is checked against models/manifest.yaml before it runs.
model: models/meca_rg_ring.onnx

# Moving targets, as rigid bodies of the mocap system (or of the sim plant). radius_m defaults to 0.05.
targets:
  - {id: t1, body: t1}
  - {id: t2, body: t2}

# Static obstacles: centre [x, y] in the world frame [m] and radius [m] (paper IV-A: 0.08).
# They are published in the mocap frame too, so real and simulated runs see the same obstacles.
obstacles:
  - {id: o1, position_m: [0.4, 0.3], radius_m: 0.08}
  - {id: o2, position_m: [-0.5, -0.4], radius_m: 0.08}

# Axis-aligned box [min, max] in metres: the robots' geofence and the targets' confinement box
# (paper IV-A: targets stay in a 3 x 3 m square).
arena:
  x_m: [-1.5, 1.5]
  y_m: [-1.5, 1.5]

# Paper III-C and IV-A/B: encirclement radius rho, success tolerance D_thred, target speed.
rho_m: 0.2
d_thred_m: 0.05
target_max_speed_mps: 0.4
# How the simulated plant's targets flee (onboard/targets.py): `calibrated` is the preset fitted to the paper's
# baseline numbers; real targets ignore it. A model records the preset it was trained on.
target_escape: calibrated
# T_max = 50 policy steps of 0.1 s.
time_limit_s: 5.0
# paper: every group member within D_thred + rho of its target and near its cyclic neighbours (IV-A);
# strict: also the target inside the group's convex hull, with even spacing.
success: strict

# Mocap frames per second (50..360 Hz); the policy runs at its training rate, 10 Hz (dt = 0.1 s).
mocap_rate_hz: 100
policy_rate_hz: 10

# Safety layer between the policy and the base, applied on every robot.
safety:
  speed_limit_mps: 1.0      # cap on the commanded speed (also capped by the robot type's max_speed_mps)
  accel_limit_mps2: 8.0     # cap on the setpoint change per second (also by the type's max_accel_mps2)
  geofence_margin_m: 0.1    # robots are held this far inside the arena box
  collision_shield: true    # slow down or stop before touching another robot, a target or an obstacle
  shield_buffer_m: 0.02     # clearance the shield keeps from other robots and obstacles
  shield_reaction_s: 0.06   # the base keeps its velocity this long after a setpoint (transport + motor lag),
                            # on top of the mocap frame's age: the shield looks that far ahead (not at targets)
  shield_memory_s: 1.0      # a body the tracker lost stays in the shield at its last pose, grown by its top
                            # speed times its age, this long; then the robot holds until it is seen again
  mocap_future_tolerance_s: 0.5  # a mocap frame dated further ahead of the robot's clock is implausible: hold

# Mission heartbeat from the ground station: an agent that hears none for timeout_s holds (zero velocity).
heartbeat:
  period_s: 0.2
  timeout_s: 1.0
