"""The `meca base` subcommand. Only the standard library is imported here; the handler imports the node."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

DRIVER_CHOICES = ("sim", "serial")  # onboard.base.drivers.DRIVERS (a test keeps them equal)
HEADING_CHOICES = ("none", "mocap")  # onboard.base.node.HEADINGS (a test keeps them equal)


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    # stdlib only, like this module
    from onboard.commands import TIME_SCALE_PROCESS_HELP, _positive_float, add_fleet_mission_args

    base = sub.add_parser(
        "base",
        help="drive one robot's base from its agent's signed commands (sim or serial driver)",
        description=(
            "Run one robot's base node until SIGINT/SIGTERM. It subscribes to meca/<fleet>/robot/<id>/cmd and\n"
            "obeys only commands with a valid MAC under the robot's own key (auth.robot_keys of the fleet\n"
            "file) whose (t_ns, seq) grows: forged, unsigned, another robot's, replayed and stale commands are\n"
            "counted, dropped and logged at most once a second. Mode run sets the velocity; hold, stop and\n"
            "estop zero the wheels at once; no authentic command for 0.3 s zeroes them too (watchdog).\n"
            "SIGINT/SIGTERM: wheels to zero, driver closed, exit code 0.\n"
            "\n"
            "Drivers:\n"
            "  sim     no hardware: records and logs what it is asked. For the simulated plant path, where the\n"
            "          plant (`meca sim plant`) executes the commands itself; nothing else moves.\n"
            "  serial  a generic 3- or 4-wheel omnidirectional base behind a wheel controller on a serial\n"
            "          port: inverse kinematics from robot_types.<type>.base of the fleet file (wheel_angles_deg,\n"
            "          wheel_radius_m, centre_distance_m, max_wheel_speed_radps, port, baud), ASCII lines\n"
            "          'W <w1> <w2> <w3>[ <w4>]\\n' (wheel speeds [rad/s]) and 'S\\n' (stop), raw 8N1.\n"
            "\n"
            "Commands are world-frame: --heading none takes the base's x axis to be the world's (wz 0);\n"
            "--heading mocap turns them into the body frame by the body's yaw in the mocap frames and holds\n"
            "yaw 0, zeroing the wheels while no fresh yaw is there.\n"
            "A port that cannot be opened, or a bad fleet file or key: one line and exit code 2."
        ),
        epilog=(
            "Examples:\n"
            "  meca base --robot r1 --driver sim --fleet deploy/fleet.yaml\n"
            "  meca base --robot r2 --driver serial --fleet deploy/fleet-lab.yaml --port /dev/ttyACM0 \\\n"
            "      --heading mocap"
        ),
        formatter_class=formatter_class,
    )
    base.add_argument("--robot", required=True, metavar="ID", help="this robot's id in the fleet file")
    base.add_argument(
        "--driver",
        required=True,
        choices=DRIVER_CHOICES,
        help="sim (no hardware, for the simulated plant path) or serial (a wheel controller on a serial port)",
    )
    add_fleet_mission_args(base, mission=False)
    base.add_argument(
        "--port",
        metavar="DEVICE",
        help="serial: the wheel controller's port, e.g. /dev/ttyUSB0 (default: the robot type's base.port)",
    )
    base.add_argument(
        "--heading",
        choices=HEADING_CHOICES,
        default="none",
        help="none: the base's x axis is the world's, wz 0 (default); mocap: rotate by the body's mocap yaw "
        "and hold yaw 0",
    )
    base.add_argument(
        "--zenoh", metavar="CONFIG", help="zenoh session config (default: the robot's in the fleet file)"
    )
    base.add_argument("--time-scale", type=_positive_float, metavar="S", help=TIME_SCALE_PROCESS_HELP)
    base.add_argument(
        "--epoch-ns", type=int, metavar="NS", help="epoch of a scaled clock (default: $MECA_EPOCH_NS or now)"
    )
    base.set_defaults(func=_base)


def _base(args: argparse.Namespace) -> int:
    from onboard.base.node import BaseNode, BaseOptions

    node = BaseNode(
        BaseOptions(
            robot_id=args.robot,
            driver=args.driver,
            fleet_path=Path(args.fleet),
            port=args.port,
            heading=args.heading,
            zenoh_path=None if args.zenoh is None else Path(args.zenoh),
            time_scale=args.time_scale,
            epoch_ns=args.epoch_ns,
            allow_dev_key=args.dev,
        )
    )
    rc = node.run()
    if node.open_abandoned:
        # zenoh is still connecting on a helper thread and would hold the interpreter's exit: the wheels are
        # stopped and the driver closed, so end the process now.
        sys.stderr.flush()
        os._exit(rc)
    return rc
