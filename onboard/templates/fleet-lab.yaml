# Example fleet for a lab network: a zenoh router on the ground station, robots as clients.
# Start the router (zenohd -c deploy/zenoh/router-ground.json5, or `meca router`) and the ground processes;
# robots may start before them: their agents wait for the router, and reconnect when it comes back. For TLS with access control, point
# the roles at the *-tls.json5 variants and give each robot its certificate (see those files).
# Relative paths are relative to this file's folder.
fileversion: 1
fleet: lab
backend: real

# No key file: every host exports the lab's secret key, e.g. MECA_FLEET_KEY=$(grep -v '#' /secure/fleet.key).
auth:
  key_file: null
  key_env: MECA_FLEET_KEY
  # One key per robot for its commands and statuses (`meca keys robots /etc/meca/robot-keys`): robot rX holds
  # rX.key only, the ground station all of them. "derived" would let any robot make every robot's key.
  robot_keys: /etc/meca/robot-keys
  # The e-stop-only key every operator console may hold (`meca keys new /etc/meca/estop.key`); agents obey an
  # e-stop signed with it and nothing else. null: e-stops need the fleet key.
  estop_key_file: null

zenoh:
  ground: zenoh/client-ground.json5
  robot: zenoh/client-robot.json5
  plant: zenoh/client-ground.json5

all:
  type: omni_base
  enabled: true

robot_types:
  omni_base:
    radius_m: 0.05
    max_speed_mps: 1.0
    max_accel_mps2: 8.0
    # The base `meca base --driver serial` drives (left out: these defaults). Wheel i at wheel_angles_deg[i]
    # around the centre (from the body's x axis, counter-clockwise; 3 or 4 wheels), centre_distance_m from
    # it, rolling tangentially; wheel speeds capped at max_wheel_speed_radps; the wheel controller on port.
    base:
      wheel_angles_deg: [90, 210, 330]
      wheel_radius_m: 0.02
      centre_distance_m: 0.04
      max_wheel_speed_radps: 60
      port: /dev/ttyUSB0
      baud: 115200
  # A slower base, as an example of a second type.
  omni_base_slow:
    radius_m: 0.06
    max_speed_mps: 0.6
    max_accel_mps2: 4.0

robots:
  - {id: r1, body: meca_r1}
  - {id: r2, body: meca_r2}
  - {id: r3, body: meca_r3}
  - {id: r4, body: meca_r4}
  - {id: r5, body: meca_r5, type: omni_base_slow}
  - {id: r6, body: meca_r6}
  # A spare, kept in the file but not flown.
  - {id: r7, body: meca_r7, enabled: false}
