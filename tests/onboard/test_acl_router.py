"""Per-robot access control in the zenoh router (`meca keys acl`, onboard/acl.py).

The fast tests check the generated files. The slow ones make a throw-away PKI with the openssl command (a lab
CA, a second CA, a router certificate for 127.0.0.1 and client certificates), write the router config with the
real `meca keys acl`, run it in a real `meca router` process listening on TLS on 127.0.0.1, and connect client
sessions that present those certificates (mutual TLS, multicast scouting off).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import pytest

from onboard import acl
from onboard.config import load_fleet
from onboard.errors import MecaError
from tests.conftest import REPO_ROOT, free_port, wait_until
from tests.onboard.pki import make_pki

FLEET = REPO_ROOT / "deploy" / "fleet.yaml"  # fleet demo, backend sim, robots r1..r6
NEGATIVE_WAIT_S = 1.0  # how long a denied publication is given to arrive anyway


def _fleet_file(
    tmp_path: Path, fleet: str = "demo", backend: str = "sim", ids: tuple[str, ...] = ("r1",)
) -> Path:
    key = REPO_ROOT / "deploy" / "keys" / "dev.key"
    robots = "\n".join(f"  - {{id: {i}}}" for i in ids)
    peer = REPO_ROOT / "deploy" / "zenoh" / "peer-loopback.json5"
    text = (
        f"fileversion: 1\nfleet: {fleet}\nbackend: {backend}\nauth: {{key_file: {key}}}\n"
        f"zenoh: {{ground: {peer}, robot: {peer}, plant: {peer}}}\n"
        "all: {type: omni_base}\n"
        "robot_types: {omni_base: {radius_m: 0.05, max_speed_mps: 1.0, max_accel_mps2: 8.0}}\n"
        f"robots:\n{robots}\n"
    )
    path = tmp_path / "fleet.yaml"
    path.write_text(text, encoding="utf-8")
    return path


# --- The generated files ------------------------------------------------------------------------------------


def test_every_robot_the_ground_station_and_the_sim_plant_get_one_certificate_name():
    fleet = load_fleet(FLEET)
    names = [(s.label, s.common_name) for s in acl.subjects(fleet)]
    assert names == [
        ("ground", "demo-ground"),
        ("plant", "demo-plant"),
        *[(f"robot:r{i}", f"demo-r{i}") for i in range(1, 7)],
    ]
    lines = [line for line in acl.render_subjects(fleet).splitlines() if not line.startswith("#")]
    assert [line.split() for line in lines[:3]] == [
        ["ground", "/CN=demo-ground"],
        ["plant", "/CN=demo-plant"],
        ["robot:r1", "/CN=demo-r1"],
    ]
    assert len(lines) == 8


def test_a_real_fleet_has_no_plant_certificate_unless_asked(tmp_path):
    fleet = load_fleet(_fleet_file(tmp_path, backend="real"))
    assert [s.common_name for s in acl.subjects(fleet)] == ["demo-ground", "demo-r1"]
    assert [s.common_name for s in acl.subjects(fleet, plant=True)][1] == "demo-plant"


def test_robot_rules_name_only_its_own_robot_keys():
    fleet = load_fleet(FLEET)
    config = acl.router_config(fleet)
    ac = config["access_control"]
    assert ac["enabled"] is True and ac["default_permission"] == "deny"
    assert config["transport"]["link"]["tls"]["enable_mtls"] is True
    assert config["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    rules = {r["id"]: r for r in ac["rules"]}
    (r1,) = [p for p in ac["policies"] if p["id"] == "robot-r1"]
    ingress_put = [
        k
        for rid in r1["rules"]
        for k in rules[rid]["key_exprs"]
        if rules[rid]["flows"] == ["ingress"] and {"put", "liveliness_token"} & set(rules[rid]["messages"])
    ]
    assert ingress_put == ["meca/demo/robot/r1/**", "meca/demo/alive/robot/r1"]
    assert all(r["permission"] == "allow" for r in ac["rules"])
    subject = next(s for s in ac["subjects"] if s["id"] == "robot-r1")
    assert subject == {"id": "robot-r1", "cert_common_names": ["demo-r1"], "link_protocols": ["tls"]}


def test_zenoh_accepts_the_written_config_and_nothing_is_overwritten_without_force(tmp_path):
    zenoh = pytest.importorskip("zenoh")
    fleet = load_fleet(FLEET)
    config_path, subjects_path = acl.write_acl(
        fleet, tmp_path / "out", ca="ca.pem", cert="r.pem", key="r.key"
    )
    zenoh.Config.from_file(str(config_path))
    assert "/CN=demo-r3" in subjects_path.read_text(encoding="utf-8")
    subjects_path.write_text("kept\n", encoding="utf-8")
    with pytest.raises(MecaError, match="exists; give --force"):
        acl.write_acl(fleet, tmp_path / "out")
    assert subjects_path.read_text(encoding="utf-8") == "kept\n"
    acl.write_acl(fleet, tmp_path / "out", force=True)
    assert "/CN=demo-r3" in subjects_path.read_text(encoding="utf-8")


def test_the_cli_refuses_to_overwrite_and_names_the_file(tmp_path):
    (tmp_path / acl.CONFIG_NAME).write_text("{}\n", encoding="utf-8")
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "keys", "acl", "--fleet", str(FLEET), "--out", str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert (
        out.stderr.strip() == f"meca: error: {tmp_path / acl.CONFIG_NAME}: exists; give --force to replace it"
    )
    assert not (tmp_path / acl.SUBJECTS_NAME).exists()


def test_ids_that_would_share_a_certificate_name_with_a_role_or_exceed_x509_are_refused(tmp_path):
    with pytest.raises(MecaError, match="robot id 'ground' would have the certificate name"):
        acl.subjects(load_fleet(_fleet_file(tmp_path, ids=("r1", "ground"))))
    with pytest.raises(MecaError, match="X.509 allows 64"):
        acl.subjects(load_fleet(_fleet_file(tmp_path, fleet="f" * 40, ids=("r" * 30,))))
    with pytest.raises(MecaError, match="TLS only"):
        acl.router_config(load_fleet(FLEET), listen=("tcp/127.0.0.1:7447",))


# --- A real router ------------------------------------------------------------------------------------------


def _make_pki(folder: Path) -> None:
    """ca.pem (the lab CA), other-ca.pem, and NAME.pem/NAME.key for the router and each client below."""
    certs = [
        ("router", "localhost", "ca", "DNS:localhost,IP:127.0.0.1"),
        ("ground", "demo-ground", "ca", "DNS:demo-ground"),
        ("plant", "demo-plant", "ca", "DNS:demo-plant"),
        ("r1", "demo-r1", "ca", "DNS:demo-r1"),
        ("r2", "demo-r2", "ca", "DNS:demo-r2"),
        ("unknown", "demo-r9", "ca", "DNS:demo-r9"),  # signed by the lab CA, not a robot of the fleet
        ("foreign-r1", "demo-r1", "other-ca", "DNS:demo-r1"),  # r1's name, another CA
    ]
    make_pki(folder, certs)


class Router(NamedTuple):
    pki: Path
    endpoint: str


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    """`meca keys acl` for deploy/fleet.yaml, then `meca router` with it on a free 127.0.0.1 port."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command line to make the test certificates")
    pytest.importorskip("zenoh")
    pki = tmp_path_factory.mktemp("pki")
    _make_pki(pki)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    gen = [
        "keys", "acl", "--fleet", str(FLEET), "--out", str(pki / "zenoh"), "--listen", endpoint,
        "--ca", str(pki / "ca.pem"), "--cert", str(pki / "router.pem"), "--key", str(pki / "router.key"),
    ]  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-m", "onboard", *gen], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr[-2000:]
    log = (pki / "router.log").open("w", encoding="utf-8")
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard", "router", "--zenoh", str(pki / "zenoh" / acl.CONFIG_NAME)],
        cwd=REPO_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=log,
    )
    try:
        if not wait_until(
            lambda: "listening" in (pki / "router.log").read_text() or proc.poll() is not None, 20
        ):
            pytest.fail("meca router did not start within 20 s")
        assert proc.poll() is None, (pki / "router.log").read_text()[-2000:]
        yield Router(pki, endpoint)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()


@pytest.fixture
def connect(router: Router):
    """connect(name, timeout_ms=5000) -> a zenoh client session presenting PKI/NAME.pem; closed at teardown."""
    import zenoh

    opened: list[zenoh.Session] = []

    def make(name: str, timeout_ms: int = 5000) -> zenoh.Session:
        tls = {
            "root_ca_certificate": str(router.pki / "ca.pem"),
            "connect_certificate": str(router.pki / f"{name}.pem"),
            "connect_private_key": str(router.pki / f"{name}.key"),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
        conf = {
            "mode": "client",
            "connect": {"endpoints": [router.endpoint], "timeout_ms": timeout_ms, "exit_on_failure": True},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"protocols": ["tls"], "tls": tls}},
        }
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        opened.append(session)
        return session

    yield make
    for session in reversed(opened):
        session.close()


class Heard:
    """(key, payload) of every sample a subscriber got."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample) -> None:
        self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def has(self, key: str, payload: bytes) -> bool:
        return (key, payload) in self.samples

    def forged(self) -> list[tuple[str, bytes]]:
        return [s for s in self.samples if b"forged" in s[1]]


def _delivered(heard: Heard, key: str, payload: bytes, send, timeout_s: float = 5.0) -> bool:
    """Send until `heard` has (key, payload): the first puts may go before the subscription is routed."""
    return wait_until(lambda: (send(), heard.has(key, payload))[1], timeout_s=timeout_s, interval_s=0.05)


def _undeclare(*declared) -> None:
    """Undeclare liveliness tokens, subscribers and publishers, in the order given."""
    for entity in declared:
        entity.undeclare()


R1_CMD, R1_STATUS = "meca/demo/robot/r1/cmd", "meca/demo/robot/r1/status"
R2_CMD, R2_STATUS = "meca/demo/robot/r2/cmd", "meca/demo/robot/r2/status"
MISSION, MOCAP = "meca/demo/mission", "meca/demo/mocap"


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_r1_commands_and_status_reach_the_ground_and_the_plant_and_the_ground_reaches_r1(connect):
    ground, plant, r1 = connect("ground"), connect("plant"), connect("r1")
    at_ground, at_plant, at_r1 = Heard(), Heard(), Heard()
    subs = [
        ground.declare_subscriber("meca/demo/**", at_ground),
        plant.declare_subscriber("meca/demo/robot/*/cmd", at_plant),
        r1.declare_subscriber(MISSION, at_r1),
        r1.declare_subscriber(MOCAP, at_r1),
    ]
    alive = ground.liveliness().declare_subscriber("meca/demo/alive/**", at_ground, history=True)
    cmd, status = r1.declare_publisher(R1_CMD), r1.declare_publisher(R1_STATUS)  # as the agent does
    token = r1.liveliness().declare_token("meca/demo/alive/robot/r1")
    assert _delivered(at_ground, R1_CMD, b"go", lambda: cmd.put(b"go"))
    assert _delivered(at_plant, R1_CMD, b"go", lambda: cmd.put(b"go"))
    assert _delivered(at_ground, R1_STATUS, b"ok", lambda: status.put(b"ok"))
    assert wait_until(lambda: ("meca/demo/alive/robot/r1", b"") in at_ground.samples)
    mission, mocap = ground.declare_publisher(MISSION), ground.declare_publisher(MOCAP)
    assert _delivered(at_r1, MISSION, b"start", lambda: mission.put(b"start"))
    assert _delivered(at_r1, MOCAP, b"frame", lambda: mocap.put(b"frame"))
    _undeclare(token, alive, *subs)


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_r1_cannot_publish_r2_commands_or_statuses_nor_mission_or_mocap(connect):
    ground, plant, r2, r1 = connect("ground"), connect("plant"), connect("r2"), connect("r1")
    at_ground, at_plant, at_r2 = Heard(), Heard(), Heard()
    subs = [
        ground.declare_subscriber("meca/demo/**", at_ground),
        plant.declare_subscriber("meca/demo/robot/*/cmd", at_plant),
        r2.declare_subscriber("meca/demo/robot/r2/**", at_r2),  # r2's base listening to its commands
        r2.declare_subscriber(MISSION, at_r2),
    ]
    forged_alive = Heard()
    alive = ground.liveliness().declare_subscriber("meca/demo/alive/**", forged_alive, history=True)
    forgeries = [r1.declare_publisher(k) for k in (R2_CMD, R2_STATUS, MISSION, MOCAP)]
    token = r1.liveliness().declare_token("meca/demo/alive/robot/r2")
    own = r1.declare_publisher(R1_CMD)

    def send() -> None:
        for pub in forgeries:
            pub.put(b"forged")
        r1.put(R2_CMD, b"forged")
        r1.put(R2_STATUS, b"forged")
        own.put(b"after")  # the positive control, on the same link after the forgeries

    assert _delivered(at_ground, R1_CMD, b"after", send)
    assert _delivered(at_plant, R1_CMD, b"after", send)
    # r2's own status still reaches the ground: the denial is r1's, not the key's
    r2_status = r2.declare_publisher(R2_STATUS)
    assert _delivered(at_ground, R2_STATUS, b"r2 ok", lambda: r2_status.put(b"r2 ok"))
    send()
    time.sleep(NEGATIVE_WAIT_S)
    assert at_ground.forged() == [] and at_plant.forged() == [] and at_r2.forged() == []
    assert "meca/demo/alive/robot/r2" not in [k for k, _ in forged_alive.samples]
    _undeclare(token, alive, *subs)


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_a_certificate_from_another_ca_cannot_connect_or_deliver(connect):
    import zenoh

    ground, r1 = connect("ground"), connect("r1")
    at_ground = Heard()
    sub = ground.declare_subscriber("meca/demo/**", at_ground)
    own = r1.declare_publisher(R1_CMD)
    assert _delivered(at_ground, R1_CMD, b"control", lambda: own.put(b"control"))
    t0 = time.monotonic()
    try:
        foreign = connect("foreign-r1", timeout_ms=1500)
    except zenoh.ZError as exc:
        assert "Unable to connect" in str(exc) or "Timeout" in str(exc), exc
        assert time.monotonic() - t0 < 5.0
    else:  # the session opened (zenoh may not report the refused handshake): nothing it sends may arrive
        for _ in range(10):
            foreign.put(R1_CMD, b"forged")
            foreign.put(MISSION, b"forged")
            time.sleep(0.05)
        own.put(b"after")
        assert wait_until(lambda: at_ground.has(R1_CMD, b"after"))
        time.sleep(NEGATIVE_WAIT_S)
        assert at_ground.forged() == []
    sub.undeclare()


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_a_lab_certificate_with_an_unknown_name_connects_but_is_neither_heard_nor_hears(connect):
    ground, r1 = connect("ground"), connect("r1")
    unknown = connect("unknown")  # CN demo-r9: signed by the lab CA, not in the fleet file
    assert wait_until(lambda: any(True for _ in unknown.info.routers_zid()))
    at_ground, at_unknown, at_r1 = Heard(), Heard(), Heard()
    subs = [
        ground.declare_subscriber("meca/demo/**", at_ground),
        unknown.declare_subscriber("meca/demo/**", at_unknown),
        r1.declare_subscriber(MISSION, at_r1),
    ]
    token = unknown.liveliness().declare_token("meca/demo/alive/robot/r9")
    pubs = [unknown.declare_publisher(k) for k in ("meca/demo/robot/r9/cmd", R1_CMD, MISSION, MOCAP)]
    own, mission = r1.declare_publisher(R1_CMD), ground.declare_publisher(MISSION)

    def send() -> None:
        for pub in pubs:
            pub.put(b"forged")
        unknown.put("meca/demo/robot/r9/status", b"forged")
        own.put(b"after")

    assert _delivered(at_ground, R1_CMD, b"after", send)
    assert _delivered(at_r1, MISSION, b"start", lambda: mission.put(b"start"))
    send()
    time.sleep(NEGATIVE_WAIT_S)
    assert at_ground.forged() == [] and at_r1.forged() == []
    # it hears neither the mission nor r1's commands (only its own puts, which zenoh delivers in the session)
    assert [s for s in at_unknown.samples if b"forged" not in s[1]] == []
    assert not [k for k, _ in at_ground.samples if "/r9/" in k or k.endswith("/r9")]
    _undeclare(token, *subs)


# --- Model distribution under the router ------------------------------------------------------------------------

MODEL_SWITCH = "meca/demo/model_switch"


def test_model_keys_are_model_auths_and_robots_may_neither_serve_nor_order():
    from onboard import model_auth

    assert acl.all_models("demo") == model_auth.all_models("demo")
    assert acl.model_switch("demo") == model_auth.model_switch("demo") == MODEL_SWITCH
    ac = acl.router_config(load_fleet(FLEET))["access_control"]
    rules = {r["id"]: r for r in ac["rules"]}
    (r1,) = [p for p in ac["policies"] if p["id"] == "robot-r1"]
    ingress = [rules[rid] for rid in r1["rules"] if rules[rid]["flows"] == ["ingress"]]
    assert not [r for r in ingress if "declare_queryable" in r["messages"] or "reply" in r["messages"]]
    assert not [r for r in ingress if "put" in r["messages"] and MODEL_SWITCH in r["key_exprs"]]
    assert [r["key_exprs"] for r in ingress if r["messages"] == ["query"]] == [["meca/demo/model/*"]]


def _served_model(folder: Path) -> tuple[Path, bytes, str]:
    """A manifest of one entry signed with the fleet key, its file, and the entry's sha256."""
    import hashlib

    import yaml

    from onboard.config import fleet_key
    from onboard.model_auth import sign_manifest

    data = b"model bytes " * 1000  # the server and the fetch check bytes and signature, not ONNX
    sha = hashlib.sha256(data).hexdigest()
    folder.mkdir(exist_ok=True)
    (folder / "m.onnx").write_bytes(data)
    manifest = folder / "manifest.yaml"
    entry = {"name": "policy_m", "file": "m.onnx", "sha256": sha, "metadata": {"arch": "rg"}}
    manifest.write_text(yaml.safe_dump({"models": [entry]}), encoding="utf-8")
    sign_manifest(manifest, fleet_key(load_fleet(FLEET), allow_dev=True))
    return manifest, data, sha


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_r1_fetches_a_model_from_the_ground_server_and_hears_its_switch_orders(connect, tmp_path):
    from ground.model_server import ModelServer
    from onboard.config import fleet_key
    from onboard.messages import ModelSwitch
    from onboard.model_fetch import fetch

    ground, r1 = connect("ground"), connect("r1")
    manifest, data, sha = _served_model(tmp_path / "models")
    server = ModelServer(ground, "demo", manifest, lambda line: None)
    key = fleet_key(load_fleet(FLEET), allow_dev=True)
    order = ModelSwitch(1, 0, "demo", "op", (), "policy_m", sha)

    def fetched() -> bool:
        try:
            return fetch(r1, "demo", order, key, timeout_s=1.0)[0] == data
        except Exception:  # noqa: BLE001 - the queryable may not be routed to r1 yet
            return False

    assert wait_until(fetched, timeout_s=10.0)
    assert server.served >= 1
    at_r1 = Heard()
    sub = r1.declare_subscriber(MODEL_SWITCH, at_r1)
    pub = ground.declare_publisher(MODEL_SWITCH)
    assert _delivered(at_r1, MODEL_SWITCH, b"order", lambda: pub.put(b"order"))
    _undeclare(sub)
    server.close()


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_r1_cannot_send_a_switch_order_to_r2_nor_answer_its_model_queries(connect):
    ground, r2, r1 = connect("ground"), connect("r2"), connect("r1")
    at_r2, at_ground = Heard(), Heard()
    subs = [r2.declare_subscriber(MODEL_SWITCH, at_r2), ground.declare_subscriber("meca/demo/**", at_ground)]
    forged = r1.declare_publisher(MODEL_SWITCH)
    rogue = r1.declare_queryable("meca/demo/model/*", lambda q: q.reply(str(q.key_expr), b"forged"))
    honest = ground.declare_queryable("meca/demo/model/*", lambda q: q.reply(str(q.key_expr), b"served"))
    order = ground.declare_publisher(MODEL_SWITCH)

    def send() -> None:
        forged.put(b"forged")
        r1.put(MODEL_SWITCH, b"forged")
        order.put(b"after")  # the positive control: the ground's order reaches r2

    assert _delivered(at_r2, MODEL_SWITCH, b"after", send)

    def answers() -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in r2.get("meca/demo/model/" + "a" * 64, timeout=1.0) if r.ok]

    assert wait_until(lambda: b"served" in answers(), timeout_s=10.0)
    send()
    time.sleep(NEGATIVE_WAIT_S)
    assert at_r2.forged() == [] and at_ground.forged() == []
    assert b"forged" not in answers()
    _undeclare(rogue, honest, *subs)
