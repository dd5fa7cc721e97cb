"""`meca base`: the node that turns a robot's authentic RobotCommands into wheel speeds on its base.

kinematics.py: inverse kinematics of an omnidirectional base with 3 or 4 omni wheels, and the world-to-body
rotation. drivers.py: the driver interface (`set_velocity`, `stop`, `close`) and its two drivers, `sim` and
`serial`. node.py: the process: commands verified under the robot's key, its watchdog, signals.
commands.py: the `meca base` subcommand.
"""
