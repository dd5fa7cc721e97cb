"""The ground package's `meca` subcommands: `meca ground` (the station) and `meca mission` (operator commands).

Only the standard library is imported here; each handler imports what it needs (see onboard/cli.py).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

SOURCE_CHOICES = ("sim", "replay", "mock", "motioncapture")  # ground.bridge.SOURCES (a test keeps them equal)


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return x


def _add_zenoh_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--zenoh",
        metavar="PATH",
        type=Path,
        help="zenoh session config to use instead of the fleet's zenoh.ground file",
    )


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    from onboard.commands import TIME_SCALE_PROCESS_HELP, add_fleet_mission_args  # stdlib only

    ground = sub.add_parser(
        "ground",
        help="run the ground station: mocap bridge, mission control, fleet monitor, recorder",
        description=(
            "The operator's side of a mission, in one process: the mocap bridge (a mocap source -> MocapFrames\n"
            "with filtered velocities on meca/<fleet>/mocap), mission control (signed start/stop/estop,\n"
            "heartbeat, live success detection with the simulator's task code, time limit), the fleet roster\n"
            "(alive/stale/lost from liveliness tokens and status) and a live terminal view. --record DIR\n"
            "writes every message of the fleet to an MCAP file. Without --start the station waits in IDLE\n"
            "for `meca mission start` from any shell. SIGINT/SIGTERM stop it cleanly."
        ),
        epilog=(
            "Examples:\n"
            "  meca ground --fleet deploy/fleet.yaml --mission deploy/mission.yaml --record runs/flights\n"
            "  meca ground --source mock --no-view --start --once\n"
            "  meca ground --source replay --replay flight.mcap\n"
            "  meca ground --source mock --foxglove   # then open ws://127.0.0.1:8765 in Foxglove\n"
            "  meca ground --source motioncapture --mocap-type vicon --mocap-host 192.168.1.10"
        ),
        formatter_class=formatter_class,
    )
    add_fleet_mission_args(ground)
    ground.add_argument("--record", metavar="DIR", type=Path, help="record an MCAP flight log into DIR")
    ground.add_argument(
        "--source",
        choices=SOURCE_CHOICES,
        help="mocap source (default: sim for a fleet with backend sim, motioncapture for backend real)",
    )
    ground.add_argument("--replay", metavar="FILE", type=Path, help="MCAP file for --source replay")
    ground.add_argument("--loop", action="store_true", help="replay the file over and over")
    ground.add_argument(
        "--mocap-type",
        default="vicon",
        metavar="TYPE",
        help="libmotioncapture system for --source motioncapture: vicon, optitrack, qualisys, nokov, vrpn, "
        "motionanalysis, mock (default: %(default)s)",
    )
    ground.add_argument("--mocap-host", metavar="HOST", help="address of the mocap system")
    ground.add_argument(
        "--mocap-opt",
        metavar="KEY=VALUE",
        type=_key_value,
        action="append",
        default=[],
        help="further libmotioncapture connection argument (repeatable), e.g. frequency=100",
    )
    ground.add_argument(
        "--no-view", action="store_true", help="print one line per change instead of the view"
    )
    ground.add_argument("--start", action="store_true", help="arm a mission at once (start it when ready)")
    ground.add_argument(
        "--once", action="store_true", help="with --start: exit when the mission ends (0 on success, else 1)"
    )
    ground.add_argument(
        "--ready-timeout",
        type=_positive,
        default=10.0,
        metavar="S",
        help="abort an armed mission that is not ready after S seconds (default: %(default)s)",
    )
    ground.add_argument(
        "--time-scale",
        type=_positive,
        metavar="S",
        help=TIME_SCALE_PROCESS_HELP,
    )
    ground.add_argument("--epoch-ns", type=int, metavar="NS", help="shared epoch of a scaled clock [ns]")
    ground.add_argument(
        "--foxglove",
        nargs="?",
        const=8765,  # ground.foxglove_live.DEFAULT_PORT (this module imports only the standard library)
        type=int,
        metavar="PORT",
        help="serve a live view to Foxglove on ws://HOST:PORT (PORT default 8765): the scene, log, mocap, "
        "statuses and mission state as a recording has them, and fleet and per-robot channels "
        "(deploy/foxglove/layout.json)",
    )
    ground.add_argument(
        "--foxglove-host",
        default="127.0.0.1",
        metavar="HOST",
        help="address the --foxglove server binds (default: %(default)s; 0.0.0.0 for every interface)",
    )
    _add_zenoh_arg(ground)
    ground.set_defaults(func=_ground)

    mission = sub.add_parser(
        "mission",
        help="send signed mission commands to the fleet, or show its state",
        description=(
            "Mission commands from any shell on the fleet's network, signed with the fleet key. Each opens\n"
            "its own zenoh session (the fleet's zenoh.ground config, or --zenoh) and reads the fleet roster\n"
            "from liveliness tokens and status messages. Exit code 0 when every enabled robot confirmed\n"
            "(status: answered), 1 when any is lost or did not confirm, 2 on a configuration error."
        ),
        epilog="Examples:\n  meca mission status\n  meca mission estop --fleet deploy/fleet.yaml",
        formatter_class=formatter_class,
    )
    mission_sub = mission.add_subparsers(dest="mission_command", metavar="<action>", required=True)
    actions = {
        "start": (
            "start a mission: agents leave IDLE (a running `meca ground` then sends the heartbeat)",
            "Send a signed start once the mission topic has subscribers, then wait until every live robot\n"
            "reports ARMED, RUNNING or HOLD. Refused (nothing sent, one line naming the robots, exit code 1)\n"
            "when a live robot reports another model than the mission's `model` (its sha256: the file's, or\n"
            "its entry's in the manifest beside it), or none.",
        ),
        "stop": (
            "stop the running mission: agents report STOPPED",
            "Send a signed stop (re-sent for a short while), then wait until every live robot reports\n"
            "STOPPED (or IDLE / ESTOP).",
        ),
        "estop": (
            "e-stop every robot now: agents report ESTOP",
            "Send a signed estop at once and re-send it (freshly signed, reliable, top priority) for\n"
            "--repeat seconds, then wait until every live agent reports ESTOP. Robots whose agent is\n"
            "lost or did not confirm are named, and the exit code is 1.",
        ),
        "status": (
            "show the fleet roster and the mission state",
            "Listen for --gather seconds, then print the station's mission state and each robot's health\n"
            "(alive / stale / lost), state and status latency. Exit code 0 when every enabled robot\n"
            "answered (alive or stale), 1 when any is lost (as when nothing runs at all).",
        ),
    }
    for action, (help_text, description) in actions.items():
        p = mission_sub.add_parser(
            action,
            help=help_text,
            description=description,
            epilog=f"Example:\n  meca mission {action} --fleet deploy/fleet.yaml",
            formatter_class=formatter_class,
        )
        add_fleet_mission_args(p)
        _add_zenoh_arg(p)
        p.add_argument("--json", action="store_true", help="print the report as one JSON object")
        p.add_argument(
            "--timeout",
            type=_positive,
            default=3.0,
            metavar="S",
            help="give up waiting for confirmations after S seconds (default: %(default)s)",
        )
        p.add_argument(
            "--gather",
            type=_positive,
            default=1.0,
            metavar="S",
            help="listen S seconds for the fleet before judging who is lost (default: %(default)s)",
        )
        if action in ("stop", "estop"):
            p.add_argument(
                "--repeat",
                type=_positive,
                default=1.0,
                metavar="S",
                help="re-send the command for S seconds (default: %(default)s)",
            )
        if action == "start":
            p.add_argument("--mission-id", metavar="ID", help="mission id (default: <fleet>-<UTC time>)")
        p.set_defaults(func=_mission, action=action)


def _open(args: argparse.Namespace, fleet_path: Path):
    from onboard.zsession import open_session

    return open_session(args.zenoh if args.zenoh is not None else fleet_path)


def _ground(args: argparse.Namespace) -> int:
    from ground.mission import MissionParams
    from ground.station import GroundStation, StationOptions
    from onboard.clock import clock_from_env
    from onboard.commands import load_fleet_mission
    from onboard.config import fleet_key

    fleet, mission = load_fleet_mission(args)
    key = fleet_key(fleet, allow_dev=args.dev)
    source = args.source or ("sim" if fleet.backend == "sim" else "motioncapture")
    if source == "replay" and args.replay is None:
        from onboard.errors import ConfigError

        raise ConfigError("--source replay needs --replay FILE.mcap")
    options = StationOptions(
        source=source,
        record_dir=args.record,
        view=not args.no_view,
        start=args.start,
        once=args.once,
        replay_path=args.replay,
        replay_loop=args.loop,
        mocap_type=args.mocap_type,
        mocap_host=args.mocap_host,
        mocap_args=dict(args.mocap_opt),
        mission=MissionParams(ready_timeout_s=args.ready_timeout),
        foxglove_port=args.foxglove,
        foxglove_host=args.foxglove_host,
    )
    clock = clock_from_env(args.time_scale, args.epoch_ns)
    meta = None
    if args.record is not None:
        from ground.station import recorder_class, recording_metadata

        recorder_class()  # a clear error before anything starts when the recorder is missing
        meta = recording_metadata(fleet, mission, source, clock)  # before zenoh opens: it may run git
    if args.foxglove is not None:
        from ground import foxglove_live  # noqa: F401 - a clear error before anything starts without foxglove-sdk
    with _open(args, fleet.zenoh.ground) as zs:
        return GroundStation(fleet, mission, key, zs, clock, options, record_metadata=meta).run()


def _estop_keys(fleet, allow_dev: bool) -> tuple[bytes, bytes | None]:
    """The key an e-stop is signed with, and the fleet key for checking confirmations: the fleet key for
    both when it can be read; else the fleet's e-stop-only key (auth.estop_key_file / estop_key_env), with
    a line on stderr, and no fleet key. Raises the fleet key's ConfigError when neither exists."""
    from onboard.config import estop_key, fleet_key
    from onboard.errors import ConfigError

    try:
        key = fleet_key(fleet, allow_dev=allow_dev)
        return key, key
    except ConfigError as exc:
        stop_key = estop_key(fleet)
        if stop_key is None:
            raise
        print(f"estop: {exc}; signing with the e-stop key instead", file=sys.stderr)
        return stop_key, None


def _mission(args: argparse.Namespace) -> int:
    from ground.station import operator_command, report_json
    from onboard.clock import clock_from_env
    from onboard.config import check_compatible, fleet_key, load_fleet, load_mission
    from onboard.errors import ConfigError

    fleet = load_fleet(args.fleet)
    mission = None
    if args.action == "start":
        # Only start reads the mission (its time limit and criterion go out with the command): a broken
        # mission file must never keep an e-stop from going out.
        mission = load_mission(args.mission)
        check_compatible(fleet, mission)
    key = status_key = None
    if args.action == "estop":
        key, status_key = _estop_keys(fleet, args.dev)
    elif args.action != "status":
        key = status_key = fleet_key(fleet, allow_dev=args.dev)
    else:
        with contextlib.suppress(ConfigError):  # statuses are checked where the key is at hand
            status_key = fleet_key(fleet, allow_dev=True)
    clock = clock_from_env()
    with _open(args, fleet.zenoh.ground) as zs:
        text = io.StringIO()
        rc, report = operator_command(
            zs,
            fleet,
            key,
            clock,
            args.action,
            mission=mission,
            mission_id=getattr(args, "mission_id", None),
            gather_s=args.gather,
            timeout_s=max(args.timeout, args.gather),
            repeat_s=getattr(args, "repeat", 1.0),
            out=text,
            status_key=status_key,
        )
    if args.action == "status" and any(h.health == "lost" for h in report.robots.values()):
        rc = 1  # the exit code the help states: a lost robot did not answer
    if args.json:
        print(report_json(report))
    else:
        print(text.getvalue(), end="")
    return rc
