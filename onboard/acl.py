"""Per-robot access control in the zenoh router: a router config generated from the fleet file.

The router listens on TLS only and requires a client certificate signed by the lab CA (mutual TLS). Every
client is recognised by its certificate's common name (CN):

    <fleet>-<robot id>   one per robot of the fleet file, disabled ones too (its agent and its base driver)
    <fleet>-ground       the ground station: mission control, mocap bridge, recorder, monitor, HIL driver
    <fleet>-plant        the simulated plant (only for `backend: sim`)

What each role may do, for fleet F (anything else is denied: `default_permission: "deny"`):

    robot rX  put/delete    meca/F/robot/rX/**           (its commands and statuses)
              token         meca/F/alive/robot/rX        (its liveliness token)
              subscribe     meca/F/mocap, meca/F/mission, meca/F/model_switch, meca/F/robot/rX/**
                            (and query them)
              query         meca/F/model/*               (fetch a model it is told to switch to)
    ground    put/delete    meca/F/mocap, meca/F/mission, meca/F/model_switch, meca/F/ground/**,
                            meca/F/plant/control
              token         meca/F/alive/ground/*
              queryable     meca/F/model/*               (the model server, and its replies)
              subscribe     meca/F/** (also liveliness subscribe and query, and query)
    plant     put/delete    meca/F/plant/mocap_raw, meca/F/plant/truth
              token         meca/F/alive/plant/*
              subscribe     meca/F/robot/*/cmd, meca/F/ground/mission_state, meca/F/plant/control

A robot's certificate therefore cannot publish another robot's commands or statuses, a mocap frame, a
mission command or a model switch order, nor serve a model (it may neither declare a queryable nor reply); a
certificate with a name not listed here connects (the CA signed it) but can neither publish nor subscribe.
The router only filters what passes through it: processes that talk to each other without it (zenoh peers on
one host, loopback) are not covered, which is why mission commands, switch orders and model entries are signed
(onboard/auth.py, onboard/model_auth.py).

Zenoh applies a rule on one side of the router: `ingress` on what a client sends to it, `egress` on what it
forwards to a client. A publication needs both: ingress `put` from the publisher, egress `put` to each
subscriber (whose `declare_subscriber` must be allowed on ingress). Robots and the plant also get egress
`declare_subscriber` on meca/F/**: a client's declared publisher sends only once it has heard of a matching
subscriber, and zenoh checks a subscriber declaration by its whole key expression (the recorder's meca/F/**
is not within meca/F/robot/rX/**). A client thus learns which key expressions are subscribed, not their data.

Standard library only; tests/onboard/test_acl_router.py runs the result in a real router.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from onboard import keys
from onboard.errors import MecaError

if TYPE_CHECKING:
    from onboard.config import FleetConfig

GROUND = "ground"
PLANT = "plant"
ROBOT = "robot"
CN_MAX_LEN = 64  # X.509 upper bound of a common name (RFC 5280 ub-common-name)

DEFAULT_LISTEN = ("tls/0.0.0.0:7447",)
DEFAULT_CA = "/etc/meca/tls/ca.pem"
DEFAULT_CERT = "/etc/meca/tls/router.pem"
DEFAULT_KEY = "/etc/meca/tls/router.key"

CONFIG_NAME = "router-acl.json5"
SUBJECTS_NAME = "subjects.txt"

# Every message kind zenoh 1.x access control knows; the ground station's egress rule allows them all, on the
# fleet's keys only (it may see everything of the fleet).
DATA_OUT = ("put", "delete", "reply")
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)


def all_models(fleet: str) -> str:
    """onboard.model_auth.all_models, kept here so that this module needs the standard library only."""
    return f"{keys.ROOT}/{keys.check_id(fleet, 'fleet id')}/model/*"


def model_switch(fleet: str) -> str:
    """onboard.model_auth.model_switch (the same reason)."""
    return f"{keys.ROOT}/{keys.check_id(fleet, 'fleet id')}/model_switch"


@dataclass(frozen=True)
class Subject:
    """One client identity: its role (robot, ground, plant), its id (robot id, or the role) and its CN."""

    role: str
    node: str
    common_name: str

    @property
    def label(self) -> str:
        return f"{ROBOT}:{self.node}" if self.role == ROBOT else self.role


def common_name(fleet: str, node: str) -> str:
    """The certificate common name of a robot (node = its id) or a role (node = ground or plant)."""
    cn = f"{keys.check_id(fleet, 'fleet id')}-{keys.check_id(node, 'id')}"
    if len(cn) > CN_MAX_LEN:
        raise MecaError(
            f"certificate name {cn!r} is {len(cn)} characters; X.509 allows {CN_MAX_LEN}: "
            "use a shorter fleet or robot id"
        )
    return cn


def with_plant(fleet: FleetConfig) -> bool:
    """Whether the fleet has a simulated plant that needs its own certificate."""
    return fleet.backend == "sim"


def subjects(fleet: FleetConfig, plant: bool | None = None) -> list[Subject]:
    """The ground station, the plant (backend sim, or plant=True) and every robot of the fleet file."""
    plant = with_plant(fleet) if plant is None else plant
    roles = [GROUND, PLANT] if plant else [GROUND]
    for r in fleet.robots:
        if r.id in (GROUND, PLANT):
            raise MecaError(
                f"{fleet.source}: robot id {r.id!r} would have the certificate name of the {r.id} role "
                f"({common_name(fleet.fleet, r.id)}): rename the robot"
            )
    out = [Subject(role, role, common_name(fleet.fleet, role)) for role in roles]
    out += [Subject(ROBOT, r.id, common_name(fleet.fleet, r.id)) for r in fleet.robots]
    return out


def _rule(rule_id: str, messages: tuple[str, ...], flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": key_exprs,
    }


def _rules_of(fleet: str, s: Subject) -> list[dict[str, Any]]:
    f = f"{keys.ROOT}/{fleet}"
    if s.role == ROBOT:
        own = f"{f}/robot/{s.node}/**"
        heard = [keys.mocap(fleet), keys.mission(fleet), model_switch(fleet), own]
        return [
            _rule(f"robot-{s.node}-publish", ("put", "delete"), "ingress", [own]),
            _rule(
                f"robot-{s.node}-token", ("liveliness_token",), "ingress", [keys.alive(fleet, ROBOT, s.node)]
            ),
            _rule(f"robot-{s.node}-subscribe", ("declare_subscriber", "query"), "ingress", heard),
            _rule(f"robot-{s.node}-receive", DATA_OUT, "egress", heard),
            _rule(f"robot-{s.node}-fetch", ("query",), "ingress", [all_models(fleet)]),
            _rule(f"robot-{s.node}-models", ("reply",), "egress", [all_models(fleet)]),
            _rule(f"robot-{s.node}-listeners", ("declare_subscriber",), "egress", [keys.all_under(fleet)]),
        ]
    if s.role == GROUND:
        return [
            _rule(
                "ground-publish",
                ("put", "delete"),
                "ingress",
                [
                    keys.mocap(fleet),
                    keys.mission(fleet),
                    model_switch(fleet),
                    f"{f}/ground/**",
                    keys.plant_control(fleet),
                ],
            ),
            _rule("ground-token", ("liveliness_token",), "ingress", [keys.alive_role(fleet, GROUND)]),
            _rule("ground-serve", ("declare_queryable", "reply"), "ingress", [all_models(fleet)]),
            _rule(
                "ground-subscribe",
                ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"),
                "ingress",
                [keys.all_under(fleet)],
            ),
            _rule("ground-receive", ALL_MESSAGES, "egress", [keys.all_under(fleet)]),
        ]
    if s.role == PLANT:
        heard = [keys.all_cmd(fleet), keys.mission_state(fleet), keys.plant_control(fleet)]
        own = [keys.raw_mocap(fleet), keys.plant_truth(fleet)]
        return [
            _rule("plant-publish", ("put", "delete"), "ingress", own),
            _rule("plant-token", ("liveliness_token",), "ingress", [keys.alive_role(fleet, PLANT)]),
            _rule("plant-subscribe", ("declare_subscriber",), "ingress", heard),
            _rule("plant-receive", DATA_OUT, "egress", heard),
            _rule("plant-listeners", ("declare_subscriber",), "egress", [keys.all_under(fleet)]),
        ]
    raise ValueError(f"unknown role {s.role!r}")


def router_config(
    fleet: FleetConfig,
    *,
    listen: tuple[str, ...] | list[str] = DEFAULT_LISTEN,
    ca: str = DEFAULT_CA,
    cert: str = DEFAULT_CERT,
    key: str = DEFAULT_KEY,
    plant: bool | None = None,
) -> dict[str, Any]:
    """The zenoh 1.x router config (a JSON-serialisable dict): TLS with client certificates, deny by default,
    one subject and one policy per role and robot."""
    for endpoint in listen:
        if not endpoint.startswith("tls/"):
            raise MecaError(f"listen endpoint {endpoint!r}: the router listens on TLS only (tls/HOST:PORT)")
    rules: list[dict[str, Any]] = []
    subject_entries: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for s in subjects(fleet, plant):
        own = _rules_of(fleet.fleet, s)
        rules += own
        sid = s.label.replace(":", "-")
        subject_entries.append({"id": sid, "cert_common_names": [s.common_name], "link_protocols": ["tls"]})
        policies.append({"id": sid, "rules": [r["id"] for r in own], "subjects": [sid]})
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(ca),
                    "listen_certificate": str(cert),
                    "listen_private_key": str(key),
                    "enable_mtls": True,
                    "close_link_on_expiration": True,
                },
            }
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subject_entries,
            "policies": policies,
        },
    }


def render_config(fleet: FleetConfig, config: dict[str, Any]) -> str:
    """The router config as json5 text, after a comment saying where it comes from and how to run it."""
    header = (
        f"// Zenoh router of fleet {fleet.fleet} with mutual TLS and access control per robot, generated by\n"
        f"// `meca keys acl` from {fleet.source}: regenerate it when robots change; do not edit it by hand.\n"
        "// Every client presents a certificate signed by root_ca_certificate; its common name picks its rights\n"
        f"// ({SUBJECTS_NAME} lists the names). Anything no rule allows is denied.\n"
        f"// Run: meca router --zenoh {CONFIG_NAME}   (or zenohd -c {CONFIG_NAME})\n"
    )
    return header + _dump(config) + "\n"


def _dump(value: Any, indent: str = "") -> str:
    """JSON (valid json5) with two-space indents, and a list of strings, numbers or booleans on one line."""
    inner = indent + "  "
    if isinstance(value, dict) and value:
        items = [f"{inner}{json.dumps(k)}: {_dump(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        return "[\n" + ",\n".join(inner + _dump(v, inner) for v in value) + f"\n{indent}]"
    return json.dumps(value, separators=(", ", ": "))


def render_subjects(fleet: FleetConfig, plant: bool | None = None) -> str:
    """One line per client certificate to issue: its role and its subject (as `openssl req -subj` takes it)."""
    lines = [
        f"# Client certificates for the zenoh router of fleet {fleet.fleet} (meca keys acl), one per line:",
        "# ROLE SUBJECT. Each is signed by the CA of root_ca_certificate and used with enable_mtls: true.",
        "# The router's own certificate is not listed: its common name and subjectAltName are the host name",
        "# that clients connect to (e.g. DNS:ground.meca.lan).",
    ]
    subs = subjects(fleet, plant)
    width = max(len(s.label) for s in subs)
    lines += [f"{s.label:<{width}}  /CN={s.common_name}" for s in subs]
    return "\n".join(lines) + "\n"


def _write_new(path: Path, text: str, force: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        raise MecaError(f"{path}: exists; give --force to replace it") from None
    except OSError as exc:
        raise MecaError(f"{path}: cannot write: {exc.strerror or exc}") from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def write_acl(
    fleet: FleetConfig,
    out_dir: Path,
    *,
    force: bool = False,
    plant: bool | None = None,
    **config_args: Any,
) -> tuple[Path, Path]:
    """Write OUT_DIR/router-acl.json5 and OUT_DIR/subjects.txt; MecaError (nothing written) when either
    exists and not force."""
    config_path, subjects_path = out_dir / CONFIG_NAME, out_dir / SUBJECTS_NAME
    config_text = render_config(fleet, router_config(fleet, plant=plant, **config_args))
    subjects_text = render_subjects(fleet, plant)
    if not force:
        for path in (config_path, subjects_path):
            if path.exists():
                raise MecaError(f"{path}: exists; give --force to replace it")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MecaError(f"{out_dir}: cannot create: {exc.strerror or exc}") from None
    _write_new(config_path, config_text, force)
    _write_new(subjects_path, subjects_text, force)
    return config_path, subjects_path
