"""`meca keys new PATH`: a new fleet key, written so that only its owner can read it; `meca keys robots
FOLDER`: one key per robot (onboard.robot_auth); `meca keys acl`: the zenoh router config with access control
per robot (onboard.acl).

The key is 32 random bytes (`secrets.token_bytes`) in hex on one line, after a comment saying what it is, in
the format `onboard.config.fleet_key` reads. The file is created with mode 0600 (no group or other access,
whatever the umask) and never replaces an existing file unless `--force`. Standard library only.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import secrets
from pathlib import Path

from onboard.errors import MecaError

KEY_BYTES = 32

_HEADER = """\
# MECA fleet key, made by `meca keys new`. Whoever holds it can sign mission commands (start, stop, e-stop)
# for the fleet: keep it readable only by the user that runs meca (mode 0600) and out of version control.
"""


_ROBOT_HEADER = """\
# MECA robot key of {robot}, made by `meca keys robots`. Whoever holds it can command {robot}'s base and speak
# for {robot} to the ground station: only {robot}'s computer, the ground station and a simulated plant hold it.
"""


def new_key_file(path: Path, force: bool = False, header: str = _HEADER) -> bytes:
    """Write a new key to `path` (mode 0600) and return it; MecaError when the file exists and not force."""
    key = secrets.token_bytes(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise MecaError(
            f"{path}: exists; give --force to replace it (every machine then needs the new key)"
        ) from None
    except OSError as exc:
        raise MecaError(f"{path}: cannot write: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, 0o600)  # also when --force replaced a file that had other permissions
        os.write(fd, (header + key.hex() + "\n").encode())
    finally:
        os.close(fd)
    return key


def _keys_new(args: argparse.Namespace) -> int:
    path = Path(args.path)
    key = new_key_file(path, args.force)
    print(
        f"{path}: new fleet key, {len(key)} bytes, sha256 {hashlib.sha256(key).hexdigest()[:12]}..., mode 0600"
    )
    print(
        "point auth.key_file of the fleet file at it, and copy it (mode 0600) to the ground station and every robot"
    )
    return 0


def _keys_robots(args: argparse.Namespace) -> int:
    from onboard.config import load_fleet

    fleet = load_fleet(args.fleet)
    folder = Path(args.folder)
    existing = [r for r in fleet.robot_ids if (folder / f"{r}.key").exists()]
    if existing and not args.force:  # all or nothing: a half-written folder helps no one
        raise MecaError(
            f"{folder}: {', '.join(r + '.key' for r in existing)} exist; give --force to replace them"
        )
    for r in fleet.robot_ids:
        new_key_file(folder / f"{r}.key", force=True, header=_ROBOT_HEADER.format(robot=r))
    print(f"{folder}: {len(fleet.robot_ids)} robot keys ({', '.join(fleet.robot_ids)}), mode 0600")
    print(
        "point auth.robot_keys of the fleet file at the folder; copy rX.key to robot rX only, and the folder "
        "to the ground station"
    )
    return 0


def _keys_acl(args: argparse.Namespace) -> int:
    from onboard import acl
    from onboard.config import load_fleet

    fleet = load_fleet(args.fleet)
    plant = None if args.plant is None else args.plant == "yes"
    config_path, subjects_path = acl.write_acl(
        fleet,
        Path(args.out),
        force=args.force,
        plant=plant,
        listen=tuple(args.listen or acl.DEFAULT_LISTEN),
        ca=args.ca,
        cert=args.cert,
        key=args.key,
    )
    names = acl.subjects(fleet, plant)
    print(
        f"{config_path}: zenoh router config, mutual TLS, deny by default, {len(names)} client certificates"
    )
    print(f"{subjects_path}: the certificate subjects to issue ({', '.join(s.common_name for s in names)})")
    print(f"run it with: meca router --zenoh {config_path}")
    return 0


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    keys = sub.add_parser(
        "keys",
        help="make a fleet key, robot keys, or the zenoh router's access control per robot",
        formatter_class=formatter_class,
        description=(
            "Fleet keys: the HMAC-SHA256 key that signs mission commands (keys new), one key per robot for its\n"
            "commands and statuses (keys robots), and the zenoh router config that gives each robot's\n"
            "certificate the right to publish its own keys only (keys acl)."
        ),
    )
    ks = keys.add_subparsers(dest="keys_command", required=True, metavar="COMMAND")
    new = ks.add_parser(
        "new",
        help="write a new random fleet key to PATH with mode 0600",
        formatter_class=formatter_class,
        description=(
            "Write 32 random bytes in hex to PATH, readable and writable by its owner only (mode 0600), in\n"
            "the format the fleet file's auth.key_file names. An existing file is kept unless --force."
        ),
        epilog="example:\n  meca keys new ~/.config/meca/fleet.key",
    )
    new.add_argument("path", metavar="PATH", help="the key file to write")
    new.add_argument("--force", action="store_true", help="replace an existing file")
    new.set_defaults(func=_keys_new)
    robots = ks.add_parser(
        "robots",
        help="write one random key per robot of the fleet into FOLDER (mode 0600)",
        formatter_class=formatter_class,
        description=(
            "Write FOLDER/<robot id>.key for every robot of the fleet file: the keys robot commands and\n"
            "statuses are signed with when the fleet file's auth.robot_keys names FOLDER. Robot rX's computer\n"
            "gets rX.key only, so it cannot command another robot's base; the ground station and a simulated\n"
            "plant get them all. Existing keys are kept unless --force."
        ),
        epilog="example:\n  meca keys robots --fleet deploy/fleet-lab.yaml /etc/meca/robot-keys",
    )
    from onboard.commands import DEFAULT_FLEET

    robots.add_argument("folder", metavar="FOLDER", help="the folder to write the keys into")
    robots.add_argument("--fleet", default=DEFAULT_FLEET, help=f"fleet file (default {DEFAULT_FLEET})")
    robots.add_argument("--force", action="store_true", help="replace existing keys")
    robots.set_defaults(func=_keys_robots)
    _register_acl(ks, formatter_class)


def _register_acl(ks: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    from onboard import acl as acl_defaults
    from onboard.commands import DEFAULT_FLEET

    acl = ks.add_parser(
        "acl",
        help="write a zenoh router config with mutual TLS and access control per robot",
        formatter_class=formatter_class,
        description=(
            "From the fleet file, write OUT/router-acl.json5, a zenoh router config that listens on TLS only,\n"
            "requires a client certificate signed by the lab CA, and denies whatever it does not allow, and\n"
            "OUT/subjects.txt, the certificate subjects a lab CA must issue. Certificate common names:\n"
            "  <fleet>-<robot id>  a robot: publishes meca/<fleet>/robot/<id>/** and its liveliness token only;\n"
            "                      hears mocap, mission and its own robot keys\n"
            "  <fleet>-ground      the ground station: publishes mocap, mission, ground/** and plant/control;\n"
            "                      hears everything of the fleet\n"
            "  <fleet>-plant       the simulated plant (backend sim): publishes plant/mocap_raw and\n"
            "                      plant/truth; hears the robot commands, mission state and plant control\n"
            "A certificate with any other name connects but can neither publish nor subscribe. The router\n"
            "does not see processes that talk to each other without it (peers, loopback): mission commands\n"
            "are signed for that. Existing files are kept unless --force."
        ),
        epilog=(
            "example:\n"
            "  meca keys acl --fleet deploy/fleet-lab.yaml --out /etc/meca/zenoh \\\n"
            "      --ca /etc/meca/tls/ca.pem --cert /etc/meca/tls/router.pem --key /etc/meca/tls/router.key\n"
            "  meca router --zenoh /etc/meca/zenoh/router-acl.json5"
        ),
    )
    acl.add_argument(
        "--fleet", default=DEFAULT_FLEET, metavar="PATH", help="fleet file (default: %(default)s)"
    )
    acl.add_argument("--out", required=True, metavar="DIR", help="folder to write the two files to")
    acl.add_argument(
        "--ca",
        default=acl_defaults.DEFAULT_CA,
        metavar="PATH",
        help="the lab CA certificate (PEM) that client certificates must chain to (default: %(default)s)",
    )
    acl.add_argument(
        "--cert",
        default=acl_defaults.DEFAULT_CERT,
        metavar="PATH",
        help="the router's certificate (PEM), named for the host clients connect to (default: %(default)s)",
    )
    acl.add_argument(
        "--key",
        default=acl_defaults.DEFAULT_KEY,
        metavar="PATH",
        help="the router's private key (PEM) (default: %(default)s)",
    )
    acl.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"a TLS endpoint to listen on, repeatable (default: {acl_defaults.DEFAULT_LISTEN[0]})",
    )
    acl.add_argument(
        "--plant",
        choices=("yes", "no"),
        help="give a simulated plant its certificate (default: yes under backend sim, no under real)",
    )
    acl.add_argument("--force", action="store_true", help="replace existing files")
    acl.set_defaults(func=_keys_acl)
