# A mix of the faults meca hil can inject (times are seconds after the mission starts RUNNING).
faults:
  - {at_s: 0.5, kind: noise, value: 3.0, duration_s: 2.0}      # mocap noise [mm]
  - {at_s: 1.0, kind: dropout, duration_s: 0.3}                # 300 ms with no mocap frames at all
  - {at_s: 1.5, kind: latency, value: 30.0, duration_s: 1.0}    # 30 ms added mocap latency
  - {at_s: 2.0, kind: occlude, body: r3,  duration_s: 0.4}     # one robot's body not seen
  - {at_s: 2.5, kind: kill_agent, robot: r2}                   # kill -9 of r2's agent process
