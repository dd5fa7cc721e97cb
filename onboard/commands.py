"""The onboard package's `meca` subcommands: `meca config check`, `meca onboard` and `meca bench onboard`.

Only the standard library is imported here; each handler imports what it needs (see onboard/cli.py).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from onboard.config import FleetConfig, MissionConfig

# Defaults of --fleet and --mission: the repository's deploy files, relative to the current directory.
DEFAULT_FLEET = "deploy/fleet.yaml"
DEFAULT_MISSION = "deploy/mission.yaml"

# What --time-scale S means wherever it is accepted (onboard.clock: clock time = epoch + S * wall time since
# the epoch); every command that takes it words its help with this phrase.
TIME_SCALE_HELP = "clock seconds per wall second (2: twice as fast as real time, 0.5: half as fast)"
TIME_SCALE_PROCESS_HELP = (
    f"{TIME_SCALE_HELP}; the same for every process of the run (default: $MECA_TIME_SCALE or 1)"
)


def add_fleet_mission_args(
    parser: argparse.ArgumentParser, *, fleet: bool = True, mission: bool = True
) -> None:
    """Add --fleet PATH and --mission PATH (for commands that read the configuration) to a parser."""
    if fleet:
        parser.add_argument(
            "--fleet",
            default=DEFAULT_FLEET,
            metavar="PATH",
            help="fleet file: robots, backend, fleet key, zenoh configs (default: %(default)s)",
        )
        parser.add_argument(
            "--dev",
            action="store_true",
            help="accept the repository's public demo key under backend: real (refused without it: anyone "
            "with the repository can sign with that key)",
        )
    if mission:
        parser.add_argument(
            "--mission",
            default=DEFAULT_MISSION,
            metavar="PATH",
            help="mission file: targets, obstacles, arena, rates, safety limits (default: %(default)s)",
        )


def load_fleet_mission(args: argparse.Namespace) -> tuple[FleetConfig, MissionConfig]:
    """Load args.fleet and args.mission and check that the fleet can fly the mission (ConfigError if not)."""
    from onboard.config import check_compatible, load_fleet, load_mission

    fleet = load_fleet(args.fleet)
    mission = load_mission(args.mission)
    check_compatible(fleet, mission)
    return fleet, mission


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    config = sub.add_parser(
        "config",
        help="validate and show the fleet and mission configuration",
        description="Work with the fleet file (deploy/fleet.yaml) and the mission file (deploy/mission.yaml)",
        epilog="Example:\n  meca config check --fleet deploy/fleet.yaml --mission deploy/mission.yaml",
        formatter_class=formatter_class,
    )
    config_sub = config.add_subparsers(dest="config_command", metavar="<action>", required=True)
    check = config_sub.add_parser(
        "check",
        help="validate the fleet and mission files and print the resolved configuration",
        description=(
            "Validate the fleet and mission files (unknown keys, types, ranges, robot layering),\n"
            "check that the fleet can fly the mission, that the fleet key can be read and that zenoh\n"
            "accepts every session config, then print the resolved configuration. Exit code 0 when\n"
            "all is well, 2 on the first error (one line naming the file and the key)."
        ),
        epilog=(
            "Examples:\n"
            "  meca config check\n"
            "  MECA_FLEET_KEY=<hex> meca config check --fleet deploy/fleet-lab.yaml --json"
        ),
        formatter_class=formatter_class,
    )
    add_fleet_mission_args(check)
    check.add_argument("--json", action="store_true", help="print one JSON object instead of YAML")
    check.set_defaults(func=_config_check)
    _register_onboard(sub, formatter_class)
    _register_router(sub, formatter_class)


def _register_router(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    router = sub.add_parser(
        "router",
        help="run a zenoh router (for labs without zenohd, and for HIL runs)",
        description=(
            "Open a zenoh session in router mode and keep it until Ctrl-C / SIGTERM. On a lab network run it\n"
            "on the ground station with deploy/zenoh/router-ground.json5; robots connect as clients."
        ),
        epilog=(
            "Examples:\n  meca router --zenoh deploy/zenoh/router-ground.json5\n"
            "  meca router --port 17500 --loopback"
        ),
        formatter_class=formatter_class,
    )
    router.add_argument("--zenoh", type=Path, metavar="CONFIG", help="router config (json5); mode is forced")
    router.add_argument("--port", type=int, help="without --zenoh: TCP port to listen on (default 7447)")
    router.add_argument("--loopback", action="store_true", help="without --zenoh: listen on 127.0.0.1 only")
    router.set_defaults(func=_router)


def _router(args: argparse.Namespace) -> int:
    from onboard.router import run_router

    return run_router(args.zenoh, args.port, args.loopback)


def cpu_list(text: str) -> tuple[int, ...]:
    """'3', '2,3', '0-2,5' -> sorted CPU numbers."""
    cpus: set[int] = set()
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            first, last = int(lo), int(hi or lo)
            if first < 0 or last < first:
                raise ValueError
            cpus.update(range(first, last + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 3, 2,3 or 2-3, got {text!r}") from None
    return tuple(sorted(cpus))


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < value < float("inf"):  # also rejects nan
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _add_model_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", metavar="PATH", help="ONNX policy to run (default: the mission file's `model`)"
    )
    parser.add_argument(
        "--manifest",
        metavar="PATH",
        help="model manifest whose sha256 list the model must be in "
        "(default: manifest.yaml in the folder of the mission file's model)",
    )


def _register_onboard(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    agent = sub.add_parser(
        "onboard",
        help="run the onboard agent of one robot (mocap in, ONNX policy, safety layer, commands out)",
        description=(
            "Run one robot's agent until SIGINT/SIGTERM. It subscribes to the fleet's mocap stream (newest\n"
            "frame only) and to the signed mission commands, runs the ONNX policy at 10 Hz (the training\n"
            "step), passes each velocity setpoint through the safety layer (speed and acceleration limits,\n"
            "geofence, optional collision shield) and publishes one RobotCommand per tick, zero velocity\n"
            "unless RUNNING; status at 5 Hz; liveliness token meca/<fleet>/alive/robot/<id>.\n"
            "Watchdogs: mocap older than 3 policy periods, own body lost, or no mission heartbeat -> HOLD.\n"
            "E-stop is latched until the agent is restarted. A missing model, a sha256 not in the manifest or\n"
            "model metadata that does not match this code: one line and exit code 2.\n"
            "A signed model switch order (`meca models switch`) is obeyed only with no mission active (IDLE,\n"
            "STOPPED, ESTOP): the model is fetched from a model server, checked (sha256, the fleet key's\n"
            "signature of its manifest entry, metadata) and kept in --model-dir; a refusal is one log line."
        ),
        epilog=(
            "Examples:\n"
            "  meca onboard --robot r1 --fleet deploy/fleet.yaml\n"
            "  meca onboard --robot r2 --fleet deploy/fleet-lab.yaml --mission deploy/mission.yaml \\\n"
            "      --model deploy/models/meca_rg.onnx --zenoh deploy/zenoh/client-robot-tls.json5"
        ),
        formatter_class=formatter_class,
    )
    agent.add_argument("--robot", required=True, metavar="ID", help="this robot's id in the fleet file")
    add_fleet_mission_args(agent)
    _add_model_args(agent)
    agent.add_argument(
        "--zenoh", metavar="CONFIG", help="zenoh session config (default: the robot's in the fleet file)"
    )
    agent.add_argument(
        "--model-dir",
        metavar="DIR",
        help="robot-local folder of models switched to over zenoh (`meca models switch`); its current one\n"
        "runs instead of the mission's model unless --model is given (default: $STATE_DIRECTORY/models/\n"
        "<fleet>/<robot> under systemd, else $XDG_STATE_HOME or ~/.local/state, then meca/models/<fleet>/<robot>)",
    )
    agent.add_argument(
        "--time-scale",
        type=_positive_float,
        metavar="S",
        help=TIME_SCALE_PROCESS_HELP,
    )
    agent.add_argument(
        "--epoch-ns", type=int, metavar="NS", help="epoch of a scaled clock (default: $MECA_EPOCH_NS or now)"
    )
    agent.add_argument(
        "--tick-on-frame",
        action="store_true",
        help="bench/lockstep-sim option: run a policy tick as soon as a new mocap frame arrives, "
        "instead of on the 10 Hz clock",
    )
    agent.add_argument(
        "--cpus",
        type=cpu_list,
        metavar="LIST",
        help="pin the agent (and its zenoh and onnxruntime threads) to these CPUs, e.g. 3 or 2,3 or 2-3\n"
        "(default: any), e.g. cores the rest of the robot's computer leaves alone",
    )
    agent.set_defaults(func=_onboard)


def _onboard(args: argparse.Namespace) -> int:
    from onboard.agent import AgentOptions, run_agent

    def path(value: str | None) -> Path | None:
        return None if value is None else Path(value)

    return run_agent(
        AgentOptions(
            robot_id=args.robot,
            fleet_path=Path(args.fleet),
            mission_path=Path(args.mission),
            model_path=path(args.model),
            manifest_path=path(args.manifest),
            model_dir=path(args.model_dir),
            zenoh_path=path(args.zenoh),
            time_scale=args.time_scale,
            epoch_ns=args.epoch_ns,
            tick_on_frame=args.tick_on_frame,
            cpus=args.cpus,
            allow_dev_key=args.dev,
        )
    )


def register_bench(
    bench_sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]
) -> None:
    bench = bench_sub.add_parser(
        "onboard",
        help="frame-to-command latency and inference time of one real agent process",
        description=(
            "Start one agent process (`meca onboard --tick-on-frame`) and, in this process, publish mocap\n"
            "frames of the fleet's robots and the mission's targets and obstacles at --rate-hz over zenoh on\n"
            "127.0.0.1 after a signed start. Measures the time from each frame's publication to the reception\n"
            "of the command it triggered (latency_us), and reads the agent's onnxruntime time per tick from its\n"
            "status (inference_us). Frames whose command never came are reported as unanswered."
        ),
        epilog=(
            "Examples:\n"
            "  meca bench onboard\n"
            "  meca bench onboard --model deploy/models/meca_rg.onnx --duration-s 10 --json"
        ),
        formatter_class=formatter_class,
    )
    add_fleet_mission_args(bench)
    _add_model_args(bench)
    bench.add_argument("--robot", default="r1", metavar="ID", help="the robot whose agent runs (default: r1)")
    bench.add_argument("--rate-hz", type=_positive_float, default=100.0, help="mocap rate (default: 100)")
    bench.add_argument(
        "--duration-s", type=_positive_float, default=5.0, help="measured time [s] (default: 5)"
    )
    bench.add_argument("--warmup-s", type=float, default=1.0, help="frames before measuring [s] (default: 1)")
    bench.add_argument(
        "--agent-cpus",
        type=cpu_list,
        metavar="LIST",
        help="run the agent with `--cpus LIST` and keep this process (the mocap publisher) off those CPUs\n"
        "where others are left (default: no pinning)",
    )
    bench.add_argument(
        "--decoder-baseline",
        metavar="REV",
        help="also time the mocap frame decoder of git revision REV of this checkout on the same frames\n"
        "(e.g. HEAD~1), beside today's: tick_stages_us.decode_baseline and decoder_baseline.speedup_p50",
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    bench.set_defaults(func=_bench_onboard)


def _bench_onboard(args: argparse.Namespace) -> int:
    from onboard.bench_onboard import format_table, run_bench

    def path(value: str | None) -> Path | None:
        return None if value is None else Path(value)

    result = run_bench(
        fleet_path=Path(args.fleet),
        mission_path=Path(args.mission),
        model_path=path(args.model),
        manifest_path=path(args.manifest),
        robot_id=args.robot,
        rate_hz=args.rate_hz,
        duration_s=args.duration_s,
        warmup_s=max(0.0, args.warmup_s),
        agent_cpus=args.agent_cpus,
        decoder_baseline=args.decoder_baseline,
    )
    print(json.dumps(result) if args.json else format_table(result))
    return 0


def _display_path(path: Path) -> str:
    """A path relative to the current directory when it lies below it, else absolute."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _check_zenoh_configs(fleet: FleetConfig, warnings: list[str] | None = None) -> dict[str, list[str]]:
    """Parse every zenoh session config the fleet names with zenoh itself; {file: [key paths naming it]}.
    What a config exposes to the network is added to `warnings` (`_zenoh_exposure`)."""
    import zenoh

    from onboard.errors import ConfigError

    named = [(f"zenoh.{role}", getattr(fleet.zenoh, role)) for role in ("ground", "robot", "plant")]
    named += [(f"robots[{i}].zenoh", r.zenoh) for i, r in enumerate(fleet.robots)]
    checked: dict[Path, list[str]] = {}
    for key, path in named:
        if path in checked:
            checked[path].append(key)
            continue
        if not path.is_file():
            raise ConfigError(f"{fleet.source}: {key}: file not found: {_display_path(path)}")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            message = _zenoh_message(exc)
            raise ConfigError(
                f"{fleet.source}: {key}: {_display_path(path)}: zenoh rejects it: {message}"
            ) from None
        checked[path] = [key]
        if warnings is not None:
            warnings += [f"{_display_path(path)} ({key}): {w}" for w in _zenoh_exposure(config)]
    return {_display_path(path): keys for path, keys in checked.items()}


_ALL_INTERFACES = re.compile(r"^(tcp|udp|quic|ws)/(0\.0\.0\.0|\[::\]):")


def _zenoh_exposure(config) -> list[str]:
    """What a zenoh config opens to the network: a peer or router listening on every interface without
    TLS, where anyone who reaches the host can publish and subscribe (a client listens on nothing)."""
    mode = json.loads(config.get_json("mode"))
    if mode not in ("peer", "router"):
        return []
    listen = json.loads(config.get_json("listen/endpoints"))
    if isinstance(listen, dict):  # per-mode defaults: {"router": [...], "peer": [...]}
        listen = listen.get(mode, [])
    exposed = [e for e in listen if _ALL_INTERFACES.match(str(e))]
    if not exposed:
        return []
    return [
        f"a {mode} listening on every interface without TLS ({', '.join(exposed)}): anyone on the network "
        "can publish to the fleet; bind 127.0.0.1 or a lab interface, or use the TLS configs"
    ]


def _zenoh_message(exc: Exception) -> str:
    """zenoh's error text on one line, without the Rust debug wrapping and source location."""
    message = " ".join(str(exc).split())
    parsed = re.search(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+), column: (\d+)', message)
    if parsed:
        return f"line {parsed[2]}, column {parsed[3]}: {parsed[1]}"
    return re.sub(r" at \S+\.rs:\d+\.?$", "", message)


_ROBOT_COLUMNS = ("id", "body", "type", "radius_m", "max_speed_mps", "max_accel_mps2", "enabled", "zenoh")


def _table(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
    cells = [[str(row[c]) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    lines = [columns, *cells]
    return "\n".join(
        "  " + "  ".join(v.ljust(w) for v, w in zip(line, widths, strict=True)).rstrip() for line in lines
    )


def _config_check(args: argparse.Namespace) -> int:
    from onboard.config import fleet_key, fleet_key_source, is_dev_key, to_dict

    fleet, mission = load_fleet_mission(args)
    key = fleet_key(fleet, allow_dev=args.dev)
    from_file = fleet_key_source(fleet).startswith("file ")
    key_note: dict[str, Any] = {
        "source": f"file {_display_path(fleet.auth.key_file)}" if from_file else f"env {fleet.auth.key_env}",
        "bytes": len(key),
        "sha256_prefix": hashlib.sha256(key).hexdigest()[:12],
    }
    if is_dev_key(key):  # by its content, whatever file or variable holds it
        key_note["warning"] = "the public demo key: a lab replaces it (docs/deploy.md)"
    warnings: list[str] = []
    zenoh_files = _check_zenoh_configs(fleet, warnings)
    if fleet.backend == "real" and fleet.auth.robot_keys == "derived":
        warnings.append(
            f"{_display_path(fleet.source)}: auth.robot_keys is derived: every holder of the fleet key (every "
            "robot) can make any robot's key, so a compromised robot could drive another; give each robot its "
            "own key (a folder of <robot id>.key files, docs/security.md)"
        )
    if not mission.safety.collision_shield:
        warnings.append(
            f"{_display_path(mission.source)}: safety.collision_shield is false: nothing slows a robot before "
            "it touches another robot, a target or an obstacle"
        )
    derived = {
        "enabled_robots": [r.id for r in fleet.enabled_robots],
        "policy_period_s": mission.policy_period_s,
        "time_limit_steps": mission.time_limit_steps,
        "model_exists": mission.model.is_file(),
    }
    fleet_d, mission_d = to_dict(fleet, _display_path), to_dict(mission, _display_path)
    if args.json:
        checks = {"fleet_key": key_note, "zenoh_configs": zenoh_files, "warnings": warnings}
        report = {"fleet": fleet_d, "mission": mission_d, "derived": derived, "checks": checks}
        print(json.dumps(report, indent=2))
        return 0
    import yaml

    def dump(data: dict[str, Any]) -> str:
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=110).rstrip("\n")

    robots = fleet_d.pop("robots")
    print(
        f"# valid: {fleet.source} and {mission.source} (relative paths below are relative to {os.getcwd()})"
    )
    print(dump({"fleet": fleet_d}))
    print(f"  robots: {len(robots)}, enabled: {', '.join(derived['enabled_robots'])}")
    print(_table(robots, _ROBOT_COLUMNS))
    print(dump({"mission": mission_d}))
    print(dump({"derived": derived}))
    warning = f"  WARNING: {key_note['warning']}" if "warning" in key_note else ""
    print(
        f"# fleet key: {key_note['source']}, {len(key)} bytes, sha256 {key_note['sha256_prefix']}...{warning}"
    )
    for path, keys in zenoh_files.items():
        roles = [k for k in keys if not k.startswith("robots[")]
        if len(roles) < len(keys):
            roles.append(f"{len(keys) - len(roles)} robot(s)")
        print(f"# zenoh accepts {path} (used by {', '.join(roles)})")
    for w in warnings:
        print(f"# WARNING: {w}")
    if not derived["model_exists"]:
        print(f"# note: the model {_display_path(mission.model)} does not exist yet (train and export one)")
    return 0
