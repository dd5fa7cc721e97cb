"""`meca init DIR`: write a lab's config folder, so that every command can run outside the checkout.

The folder is written from the templates shipped in onboard/templates/ (copies of the repository's deploy/
files, kept equal by tests/onboard/test_init_lab.py): fleet.yaml (the single-machine sim fleet), fleet-lab.yaml
(a ground-station router with robots as clients), mission.yaml, zenoh/*.json5 (router, ground and robot
client configs, plain and TLS, and the loopback peer), faults/mixed.yaml (a `meca hil --faults` example),
and READMEs in keys/ and models/ that say what goes there. No key is written: fleet.yaml reads keys/fleet.key,
which the lab makes itself (keys/README says how). Relative paths in the files are relative to the file's
folder (onboard.config), so they resolve inside DIR wherever the commands run. Standard library only.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from onboard.errors import MecaError

KEY_FILE = "keys/fleet.key"
MODEL_FILE = "models/meca_rg.onnx"
TEMPLATES = "templates"

# deploy/fleet.yaml points at the public demo key; a lab's fleet.yaml points at its own key file instead.
_DEMO_KEY_LINES = (
    (
        "# keys/dev.key is a PUBLIC demo key: a lab replaces it (see the comment in that file).\n",
        f"# {KEY_FILE} is this lab's secret key; keys/README says how to make it. Keep it out of version control.\n",
    ),
    ("  key_file: keys/dev.key\n", f"  key_file: {KEY_FILE}\n"),
)


def _lab_fleet(text: str) -> str:
    for old, new in _DEMO_KEY_LINES:
        if old not in text:
            raise AssertionError(f"templates/fleet.yaml no longer holds {old.strip()!r}")
        text = text.replace(old, new)
    return text


def _lab_paths(text: str) -> str:
    """Comments name the repository's deploy/zenoh/ folder; in a lab folder it is zenoh/."""
    return text.replace("deploy/zenoh/", "zenoh/")


def _keys_readme(lab: Path) -> str:
    key = shlex.quote(str(lab / KEY_FILE))
    return f"""\
The fleet key
=============

Mission commands (start, stop, e-stop) are signed with HMAC-SHA256 under the fleet key: whoever holds it can
command the fleet. Keep it secret and out of version control.

fleet.yaml reads the key from {KEY_FILE} (auth.key_file), unless the environment variable MECA_FLEET_KEY
(auth.key_env) is set, which then wins. The file holds the key in hex on one line (at least 32 bytes);
lines starting with '#' are comments.

Make one:

  meca keys new {key}

and give the same key to the ground station and to every robot. Or set auth.key_file: null and
export MECA_FLEET_KEY=<hex> on each machine (fleet-lab.yaml does that).

Then check the configuration:

  meca config check --fleet {shlex.quote(str(lab / "fleet.yaml"))} --mission {shlex.quote(str(lab / "mission.yaml"))}
"""


def _models_readme(lab: Path) -> str:
    model = shlex.quote(str(lab / MODEL_FILE))
    manifest = shlex.quote(str(lab / "models" / "manifest.yaml"))
    return f"""\
Policy models
=============

mission.yaml flies {MODEL_FILE}. An agent runs a model only when its sha256 is listed in the manifest
next to it (models/manifest.yaml). `meca export` writes both:

  meca export CHECKPOINT.pt -o {model} --manifest {manifest}

or copy an exported model together with its manifest into this folder.
"""


def lab_files(lab: Path) -> dict[str, Callable[[], str]]:
    """{path relative to the lab folder: a function giving its text}, in the order they are written."""
    root = resources.files("onboard") / TEMPLATES

    def template(name: str, edit: Callable[[str], str] = _lab_paths) -> Callable[[], str]:
        return lambda: edit((root / name).read_text(encoding="utf-8"))

    files: dict[str, Callable[[], str]] = {
        "fleet.yaml": template("fleet.yaml", lambda t: _lab_paths(_lab_fleet(t))),
        "fleet-lab.yaml": template("fleet-lab.yaml"),
        "mission.yaml": template("mission.yaml"),
    }
    for entry in sorted((root / "zenoh").iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".json5"):
            files[f"zenoh/{entry.name}"] = template(f"zenoh/{entry.name}")
    files["faults/mixed.yaml"] = template("faults/mixed.yaml")
    files["keys/README"] = lambda: _keys_readme(lab)
    files["models/README"] = lambda: _models_readme(lab)
    return files


def init_lab(lab: Path, force: bool = False) -> list[Path]:
    """Write the lab folder `lab`; MecaError (nothing written) when a file exists and not force."""
    if lab.exists() and not lab.is_dir():
        raise MecaError(f"{lab}: exists and is not a folder")
    files = lab_files(lab.absolute())
    targets = [lab / name for name in files]
    existing = [p for p in targets if p.exists() or p.is_symlink()]
    if existing and not force:
        more = f" (and {len(existing) - 1} more of the files it writes)" if len(existing) > 1 else ""
        raise MecaError(f"{existing[0]}: exists{more}; give --force to overwrite")
    for path, text in zip(targets, files.values(), strict=True):
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_symlink():
            path.unlink()
        path.write_text(text(), encoding="utf-8")
    return targets


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    init = sub.add_parser(
        "init",
        help="write a lab's config folder (fleet, mission, zenoh configs) to run meca outside the checkout",
        description=(
            "Write DIR/fleet.yaml (a single-machine sim fleet on loopback zenoh), DIR/fleet-lab.yaml (a\n"
            "ground-station router with robots as clients), DIR/mission.yaml, DIR/zenoh/*.json5 (router,\n"
            "ground and robot client configs, plain and TLS), DIR/faults/mixed.yaml (a `meca hil --faults`\n"
            "example) and READMEs in DIR/keys and DIR/models, from the templates that ship with meca.\n"
            "No key is written: fleet.yaml reads DIR/keys/fleet.key, which DIR/keys/README says how to make.\n"
            "Paths in the files are relative to DIR. An existing file is never overwritten without --force."
        ),
        epilog=(
            "Examples:\n"
            "  meca init ~/meca-lab\n"
            "  meca config check --fleet ~/meca-lab/fleet.yaml --mission ~/meca-lab/mission.yaml"
        ),
        formatter_class=formatter_class,
    )
    init.add_argument("dir", metavar="DIR", type=Path, help="the folder to write (made when missing)")
    init.add_argument("--force", action="store_true", help="overwrite files that exist")
    init.set_defaults(func=_init)


def _init(args: argparse.Namespace) -> int:
    lab: Path = args.dir
    written = init_lab(lab, force=args.force)
    print(f"wrote {len(written)} files to {lab}:")
    for path in written:
        print(f"  {path.relative_to(lab)}")
    q = shlex.quote
    print(
        "next:\n"
        f"  make the fleet key: {q(str(lab / 'keys' / 'README'))} says how\n"
        f"  put the policy at {q(str(lab / MODEL_FILE))}: {q(str(lab / 'models' / 'README'))} says how\n"
        f"  meca config check --fleet {q(str(lab / 'fleet.yaml'))} --mission {q(str(lab / 'mission.yaml'))}"
    )
    return 0
