"""`meca keys new PATH`: a new fleet key, written so that only its owner can read it.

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


def new_key_file(path: Path, force: bool = False) -> bytes:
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
        os.write(fd, (_HEADER + key.hex() + "\n").encode())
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


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    keys = sub.add_parser(
        "keys",
        help="make a fleet key",
        formatter_class=formatter_class,
        description="Fleet keys: the HMAC-SHA256 key that signs mission commands.",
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
