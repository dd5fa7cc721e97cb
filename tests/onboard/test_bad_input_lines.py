"""Bad input to a real `meca onboard` agent gets one clear line and a safe state (real processes, real zenoh on
127.0.0.1 with multicast scouting off, real onnxruntime, a throw-away PKI for the TLS case).

Covered elsewhere, and not repeated here:
- a model whose bytes do not have the ordered sha256: refused in one log line, the old model stays
  (tests/onboard/test_model_distribution.py::test_tampered_bytes_and_a_wrong_entry_signature_are_refused_and_the_old_model_stays)
- a base driver that cannot open its port: one line naming it, exit code 2
  (tests/onboard/test_base_driver.py::test_a_port_that_cannot_be_opened_gives_one_line_naming_it_and_exit_code_2)
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from onboard import acl, keys, protocol
from onboard.protocol import MissionSigner
from tests.conftest import REPO_ROOT, free_port, wait_until
from tests.ground import test_mission_cli
from tests.ground.helpers import FLEET, Hub, client_session, start_real_agents, stop_processes, write_files
from tests.onboard.pki import make_pki

pytestmark = pytest.mark.slow

model = test_mission_cli.model  # the fixture: a small exported policy and its manifest

OTHER_KEY = bytes(range(32))
FLOOD_S = 4.0  # how long forged mission commands are sent
FLOOD_HZ = 50.0
IGNORED = re.compile(r"^meca onboard r1: ignored (\d+) mission command\(s\) \(.*bad_mac.*\)$")
WAITING = "meca: waiting for the zenoh router at "


def _log(folder: Path, robot_id: str = "r1") -> str:
    path = folder / f"{robot_id}.log"
    return path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""


class Heard:
    """Decoded statuses and commands of r1, and every key heard, on a session of the test's own."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.statuses: list[protocol.RobotStatus] = []
        self.commands: list[protocol.RobotCommand] = []
        self.keys: list[str] = []
        self.subs = [
            session.declare_subscriber(keys.robot_status(FLEET, "r1"), self._status),
            session.declare_subscriber(keys.robot_cmd(FLEET, "r1"), self._cmd),
            session.declare_subscriber(keys.all_under(FLEET), self._any),
        ]

    def _status(self, sample) -> None:
        with self.lock:
            self.statuses.append(protocol.decode_robot_status(sample.payload.to_bytes()))

    def _cmd(self, sample) -> None:
        with self.lock:
            self.commands.append(protocol.decode_robot_command(sample.payload.to_bytes()))

    def _any(self, sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


@dataclass(frozen=True)
class Flood:
    """What a real agent did while mission commands signed with another key came at FLOOD_HZ for FLOOD_S."""

    sent: int
    statuses: list[protocol.RobotStatus]
    commands: list[protocol.RobotCommand]
    log: str

    @property
    def lines(self) -> list[str]:
        return [line for line in self.log.splitlines() if "mission command" in line]


@pytest.fixture(scope="module")
def flood(tmp_path_factory, model) -> Flood:
    folder = tmp_path_factory.mktemp("wrong-key")
    hub = Hub()
    files = write_files(folder, hub.port, n_robots=3, n_targets=1)
    zs = client_session(hub.port)
    heard = Heard(zs.session)
    procs = start_real_agents(files, model, folder, ("r1",))
    try:
        assert wait_until(lambda: heard.statuses or procs["r1"].poll() is not None, timeout_s=60.0)
        assert procs["r1"].poll() is None, _log(folder)
        pub = zs.session.declare_publisher(keys.mission(FLEET))
        assert wait_until(lambda: pub.matching_status.matching, timeout_s=10.0)
        forger = MissionSigner(OTHER_KEY, FLEET, sender="ground")  # the right fleet and sender, the wrong key
        sent, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < FLOOD_S:
            pub.put(forger.sign(("start", "heartbeat")[sent % 2], "m1"))
            sent += 1
            time.sleep(1.0 / FLOOD_HZ)
        time.sleep(1.5)  # the last count's line, at most a second later
        assert procs["r1"].poll() is None, _log(folder)
        with heard.lock:
            return Flood(sent, list(heard.statuses), list(heard.commands), _log(folder))
    finally:
        stop_processes(procs)
        heard.close()
        zs.close()
        hub.close()


def test_mission_commands_signed_with_another_key_are_refused_said_and_r1_stays_idle_at_zero(flood):
    assert flood.statuses and {s.state for s in flood.statuses} == {"IDLE"}, {s.state for s in flood.statuses}
    assert flood.statuses[-1].auth_rejected >= flood.sent * 0.9, (
        flood.statuses[-1].auth_rejected,
        flood.sent,
    )
    assert flood.commands and all(list(c.velocity_mps) == [0.0, 0.0] for c in flood.commands)
    assert "ARMED" not in flood.log and "RUNNING" not in flood.log, flood.log
    lines = flood.lines
    assert lines and all(IGNORED.match(line) for line in lines), lines  # one line each, naming the reason
    assert sum(int(IGNORED.match(line).group(1)) for line in lines) >= flood.sent * 0.9, (lines, flood.sent)


def test_refused_mission_commands_cost_at_most_a_line_a_second(flood):
    # at most one line a second while the flood lasts, and one for what came after the last line
    lines = flood.lines
    assert len(lines) <= FLOOD_S + 2, f"{len(lines)} lines for a {FLOOD_S:g} s flood"


def test_a_missing_fleet_key_file_is_one_line_naming_it_and_exit_code_2(tmp_path, model):
    files = write_files(tmp_path, free_port(), n_robots=3, n_targets=1)
    (tmp_path / "fleet.key").unlink()
    model_path, manifest = model
    args = ["onboard", "--robot", "r1", "--fleet", str(files.fleet), "--mission", str(files.mission)]
    args += ["--model", str(model_path), "--manifest", str(manifest)]
    out = subprocess.run(
        [sys.executable, "-m", "onboard.cli", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.splitlines()) == 1, out.stderr
    assert str(tmp_path / "fleet.key") in out.stderr and out.stderr.startswith("meca: error: "), out.stderr


# --- A certificate from another CA ---------------------------------------------------------------------------


def _tls_client(pki: Path, name: str, endpoint: str) -> str:
    """A robot client config as deploy/zenoh/client-robot.json5 (wait for the router forever), over mutual TLS
    with PKI/NAME.pem."""
    conf = {
        "mode": "client",
        "connect": {
            "endpoints": [endpoint],
            "timeout_ms": -1,
            "exit_on_failure": False,
            "retry": {"period_init_ms": 500, "period_max_ms": 1000, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(pki / "ca.pem"),
                    "connect_certificate": str(pki / f"{name}.pem"),
                    "connect_private_key": str(pki / f"{name}.key"),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        },
    }
    return json.dumps(conf, indent=2)


def test_an_agent_with_a_certificate_of_another_ca_never_connects_says_so_and_never_publishes(
    tmp_path, model, monkeypatch
):
    import zenoh

    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command line to make the test certificates")
    pki = tmp_path / "pki"
    pki.mkdir()
    make_pki(
        pki,
        [
            ("router", "localhost", "ca", "DNS:localhost,IP:127.0.0.1"),
            ("ground", f"{FLEET}-ground", "ca", f"DNS:{FLEET}-ground"),
            ("r1", f"{FLEET}-r1", "ca", f"DNS:{FLEET}-r1"),
            ("foreign-r1", f"{FLEET}-r1", "other-ca", f"DNS:{FLEET}-r1"),  # r1's name, another CA
        ],
    )
    endpoint = f"tls/127.0.0.1:{free_port()}"
    files = write_files(tmp_path, free_port(), n_robots=3, n_targets=1)
    fleet_text = files.fleet.read_text(encoding="utf-8")
    assert "robot: client.json5" in fleet_text
    files.fleet.write_text(
        fleet_text.replace("robot: client.json5", "robot: robot-tls.json5"), encoding="utf-8"
    )
    gen = [
        "keys", "acl", "--fleet", str(files.fleet), "--out", str(pki / "zenoh"), "--listen", endpoint,
        "--ca", str(pki / "ca.pem"), "--cert", str(pki / "router.pem"), "--key", str(pki / "router.key"),
    ]  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-m", "onboard", *gen], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    router_log = (pki / "router.log").open("w", encoding="utf-8")
    router = subprocess.Popen(
        [sys.executable, "-m", "onboard", "router", "--zenoh", str(pki / "zenoh" / acl.CONFIG_NAME)],
        cwd=REPO_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=router_log,
    )
    ground = heard = None
    procs: dict[str, subprocess.Popen] = {}
    try:
        assert wait_until(lambda: "listening" in (pki / "router.log").read_text(), 20), (
            pki / "router.log"
        ).read_text()
        ground = zenoh.open(zenoh.Config.from_json5(_tls_client(pki, "ground", endpoint)))
        heard = Heard(ground)
        alive: list[str] = []
        token_sub = ground.liveliness().declare_subscriber(
            keys.alive_all(FLEET), lambda s: alive.append(str(s.key_expr)), history=True
        )

        (tmp_path / "robot-tls.json5").write_text(_tls_client(pki, "foreign-r1", endpoint), encoding="utf-8")
        procs = start_real_agents(files, model, tmp_path, ("r1",))
        assert wait_until(lambda: WAITING in _log(tmp_path) or procs["r1"].poll() is not None, timeout_s=30.0)
        time.sleep(3.0)  # several failed TLS handshakes (retry every 0.5 to 1 s)
        assert procs["r1"].poll() is None, _log(tmp_path)
        waiting = [line for line in _log(tmp_path).splitlines() if WAITING in line]
        assert len(waiting) == 1, _log(tmp_path)  # once, then every 30 s
        assert (
            waiting[0].startswith(f"{WAITING}{endpoint}: no session yet") and "TLS certificate" in waiting[0]
        )
        assert " up: " not in _log(tmp_path)
        with heard.lock:
            assert heard.statuses == [] and heard.commands == [] and heard.keys == [], heard.keys
        assert alive == []
        stop_processes(procs)
        assert procs["r1"].returncode in (0, -15), _log(tmp_path)

        # With zenoh's connect log on, the agent's log names the reason (the router does not know its CA).
        with monkeypatch.context() as env:
            env.setenv("RUST_LOG", "zenoh::net::runtime::orchestrator=debug")
            procs = start_real_agents(files, model, tmp_path, ("r1",))
        assert wait_until(lambda: "UnknownCA" in _log(tmp_path), timeout_s=30.0), _log(tmp_path)[-3000:]
        stop_processes(procs)

        # The same agent with the lab CA's certificate: it connects and is heard (the setup is right).
        (tmp_path / "robot-tls.json5").write_text(_tls_client(pki, "r1", endpoint), encoding="utf-8")
        procs = start_real_agents(files, model, tmp_path, ("r1",))
        assert wait_until(lambda: heard.statuses or procs["r1"].poll() is not None, timeout_s=60.0), _log(
            tmp_path
        )
        assert procs["r1"].poll() is None and keys.alive(FLEET, "robot", "r1") in alive, _log(tmp_path)
        assert all(list(c.velocity_mps) == [0.0, 0.0] for c in heard.commands)
        token_sub.undeclare()
    finally:
        stop_processes(procs)
        if heard is not None:
            heard.close()
        if ground is not None:
            ground.close()
        router.terminate()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait(timeout=10)
        router_log.close()
