"""`meca models sign|serve|switch`: sign a manifest's entries, serve its models, switch robots to one.

Only the standard library is imported here; each handler imports what it needs (see onboard/cli.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

SWITCH_TIMEOUT_S = 20.0  # a fetch, onnxruntime's load and a status: seconds on a robot's computer


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < x < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return x


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    from onboard.commands import add_fleet_mission_args  # stdlib only

    models = sub.add_parser(
        "models",
        help="sign a model manifest, serve its models over zenoh, switch robots to one of them",
        description=(
            "Model distribution over zenoh. A manifest entry (name, sha256, ONNX metadata) is signed with\n"
            "the fleet key (`sign`); a model server (`serve`, and `meca ground` for the manifest beside the\n"
            "mission's model) answers meca/<fleet>/model/<sha256> with the file and its signed entry; a signed\n"
            "switch order (`switch`) makes the agents fetch the model, check its sha256, the entry's signature\n"
            "and its metadata, and run it from their model folder, only while no mission is active.\n"
            "Exit code 0 on success, 1 when a robot did not switch, 2 on a configuration error."
        ),
        epilog=(
            "Examples:\n"
            "  meca models sign deploy/models/manifest.yaml --fleet deploy/fleet-lab.yaml\n"
            "  meca models serve --fleet deploy/fleet-lab.yaml --manifest deploy/models/manifest.yaml\n"
            "  meca models switch meca_rg_ring --fleet deploy/fleet-lab.yaml --robots r1,r2"
        ),
        formatter_class=formatter_class,
    )
    models_sub = models.add_subparsers(dest="models_command", metavar="<action>", required=True)
    sign = models_sub.add_parser(
        "sign",
        help="write the fleet key's signature into every entry of a manifest",
        description=(
            "Sign each entry of MANIFEST with the fleet key: HMAC-SHA256 over the entry's name, sha256 and\n"
            "ONNX metadata, written as its `signature`. Agents switch only to signed entries. Sign again\n"
            "after `meca export` adds or replaces an entry (or export with --sign-key)."
        ),
        epilog="Example:\n  meca models sign deploy/models/manifest.yaml --fleet deploy/fleet-lab.yaml",
        formatter_class=formatter_class,
    )
    sign.add_argument("manifest", metavar="MANIFEST", type=Path, help="the model manifest (manifest.yaml)")
    add_fleet_mission_args(sign, mission=False)
    sign.set_defaults(func=_sign)

    manifest_help = "model manifest (default: manifest.yaml in the folder of the mission file's model)"
    serve = models_sub.add_parser(
        "serve",
        help="serve a manifest's models by sha256 until SIGINT/SIGTERM",
        description=(
            "Answer queries on meca/<fleet>/model/<sha256> with the model file and its manifest entry, for\n"
            "agents told to switch. Files missing or changed since the manifest was written are left out\n"
            "with a line; unsigned entries are served but agents refuse them. Needs no key."
        ),
        epilog="Example:\n  meca models serve --fleet deploy/fleet.yaml --manifest deploy/models/manifest.yaml",
        formatter_class=formatter_class,
    )
    switch = models_sub.add_parser(
        "switch",
        help="tell the robots to run another model of the manifest, and wait until they report it",
        description=(
            "Send a signed switch order for MODEL (an entry's name or full sha256) of the manifest, then wait\n"
            "until every robot it is for that is not lost reports the model's sha256 in its status. Agents\n"
            "with a mission ARMED, RUNNING or in HOLD refuse (one line in their log). A model server must\n"
            "serve the manifest (`meca ground` or `meca models serve`). Exit code 0 when every such robot\n"
            "reports it, 1 naming the robots that do not."
        ),
        epilog="Example:\n  meca models switch meca_rg_ring --fleet deploy/fleet.yaml --robots r1,r3",
        formatter_class=formatter_class,
    )
    switch.add_argument("model", metavar="MODEL", help="the manifest entry's name, or its sha256")
    switch.add_argument(
        "--robots", metavar="IDS", help="comma-separated robot ids (default: every enabled robot)"
    )
    switch.add_argument(
        "--timeout",
        type=_positive,
        default=SWITCH_TIMEOUT_S,
        metavar="S",
        help="give up waiting for the robots' statuses after S seconds (default: %(default)s)",
    )
    for p in (serve, switch):
        add_fleet_mission_args(p)
        p.add_argument("--manifest", metavar="PATH", type=Path, help=manifest_help)
        p.add_argument(
            "--zenoh",
            metavar="PATH",
            type=Path,
            help="zenoh session config to use instead of the fleet's zenoh.ground file",
        )
    serve.set_defaults(func=_serve)
    switch.set_defaults(func=_switch)


def _manifest(args: argparse.Namespace, mission_path: str) -> Path:
    if args.manifest is not None:
        return args.manifest
    from onboard.config import load_mission

    return load_mission(mission_path).model.parent / "manifest.yaml"


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _sign(args: argparse.Namespace) -> int:
    from onboard.config import fleet_key, load_fleet
    from onboard.model_auth import sign_manifest

    fleet = load_fleet(args.fleet)
    names = sign_manifest(args.manifest, fleet_key(fleet, allow_dev=args.dev))
    print(f"signed {len(names)} entries of {args.manifest} for fleet {fleet.fleet}: {', '.join(names)}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from ground.model_server import ModelServer
    from onboard.config import load_fleet
    from onboard.zsession import open_session

    fleet = load_fleet(args.fleet)
    manifest = _manifest(args, args.mission)
    with open_session(args.zenoh if args.zenoh is not None else fleet.zenoh.ground) as zs:
        server = ModelServer(zs.session, fleet.fleet, manifest, _say)
        if not server.models:
            server.close()
            from onboard.errors import ConfigError

            raise ConfigError(f"{manifest}: no model to serve")
        names = ", ".join(f"{s.entry.name} ({sha[:12]}...)" for sha, s in server.models.items())
        print(f"serving {names} on meca/{fleet.fleet}/model/<sha256>; SIGINT/SIGTERM to stop", flush=True)
        zs.stop.wait()
        server.close()
        print(f"served {server.served} model(s); {server.refused} request(s) for models not in the manifest")
    return 0


def _switch(args: argparse.Namespace) -> int:
    from ground.model_switch import switch_fleet
    from onboard.config import fleet_key, load_fleet
    from onboard.errors import ConfigError
    from onboard.zsession import open_session

    fleet = load_fleet(args.fleet)
    robots: tuple[str, ...] = ()
    if args.robots:
        robots = tuple(r.strip() for r in args.robots.split(",") if r.strip())
        unknown = [r for r in robots if r not in fleet.robot_ids]
        if unknown:
            raise ConfigError(f"--robots: {', '.join(unknown)} not in the fleet {fleet.fleet}")
    key = fleet_key(fleet, allow_dev=args.dev)
    manifest = _manifest(args, args.mission)
    with open_session(args.zenoh if args.zenoh is not None else fleet.zenoh.ground) as zs:
        rc, lines = switch_fleet(zs, fleet, key, manifest, args.model, robots, args.timeout)
    print("\n".join(lines))
    return rc
