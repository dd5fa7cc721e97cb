"""The stack across hosts: each process in a network namespace of its own, over zenoh with mutual TLS and the
per-robot access rules of `meca keys acl`, with one robot's cable cut mid-mission.

Hosts (tests/sim/netns.py): router, ground, plant, r1, r2, r3, each with eth0 on 10.203.0.0/24 through a
bridge in a namespace of its own. The test makes a CA and one certificate per role (CN <fleet>-<id>), the
router config with `meca keys acl` and the client configs from deploy/zenoh/client-robot-tls.json5, with
zenoh's transport lease set to LEASE_MS in all of them. Every process is real: `meca router`, `meca sim
plant`, `meca onboard` per robot, `meca ground --start`, and an observer with the ground certificate
(tests/sim/netns_probe.py). The mission has one target, so the fleet has three robots (groups of at least
three); r2's link is the one cut.

Checked:
- a robot's certificate cannot publish mission commands: authentic e-stops (signed with the fleet key, which
  every robot holds) that r1's certificate publishes on the mission topic reach neither the agents nor the
  ground, while its own robot keys do; a client without a certificate is refused;
- r2's cable cut while RUNNING: the ground flags r2 lost within the lease (its statuses stop), r1 and r3 stay
  RUNNING and their commands keep arriving at the plant;
- the cable back: r2's statuses return (with its token) and it holds (HOLD while the fleet runs,
  onboard.link_watch) until a new start: `meca mission start` from the ground host, and all three run.
The lost-link detection time is printed, and whether the router withdrew r2's liveliness token during the cut:
over TLS, zenoh 1.10 does not close a dead link at the end of its lease while the router has data queued for
it (it closes over plain TCP), so the token stays until TCP carries again. docs/results.md has the figures.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from onboard import acl
from tests.conftest import REPO_ROOT, wait_until
from tests.ground import test_mission_cli
from tests.ground.helpers import write_files
from tests.onboard.pki import have_openssl, make_pki
from tests.sim.netns import Lab, why_not

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

model = test_mission_cli.model  # the fixture: a small exported policy and its manifest

FLEET = "gtest"  # write_files' fleet name
HOSTS = ("router", "ground", "plant", "r1", "r2", "r3")
ROBOTS = ("r1", "r2", "r3")
PORT = 7447
LEASE_MS = 3000  # zenoh transport lease in every config [ms]
KEEP_ALIVE = 4  # keep-alives per lease
CMD_AGE_MAX_S = 0.5  # a flying robot's newest command at the plant is younger than this (10 Hz commands)
HOLD_WATCH_S = 2.0  # how long the rejoined robot must keep holding while the others fly
OUTAGE_S = LEASE_MS / 1000 + 1.5  # how long r2's cable stays cut [s]: past the lease
REJOIN_TIMEOUT_S = 30.0  # r2's TLS link carries again after TCP's next retransmission (module docstring)
ROBOT_TLS = REPO_ROOT / "deploy" / "zenoh" / "client-robot-tls.json5"


def _meca() -> list[str]:
    script = Path(sys.executable).with_name("meca")
    return [str(script)] if script.exists() else [sys.executable, "-m", "onboard"]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("MECA_FLEET_KEY", "MECA_ZENOH")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return env


def client_tls(pki: Path, name: str, endpoint: str) -> str:
    """deploy/zenoh/client-robot-tls.json5 with PKI/NAME's key pair, aimed at endpoint, lease LEASE_MS."""
    text = ROBOT_TLS.read_text(encoding="utf-8")
    swaps = {
        "tls/ground.meca.lan:7447": endpoint,
        "/etc/meca/tls/ca.pem": str(pki / "ca.pem"),
        "/etc/meca/tls/robot.key": str(pki / f"{name}.key"),
        "/etc/meca/tls/robot.pem": str(pki / f"{name}.pem"),
        "  transport: {\n    link: {\n": (
            f"  transport: {{\n    link: {{\n      tx: {{ lease: {LEASE_MS}, keep_alive: {KEEP_ALIVE} }},\n"
        ),
    }
    for old, new in swaps.items():
        assert text.count(old) == 1, f"{ROBOT_TLS} no longer has {old!r}"
        text = text.replace(old, new)
    return text


def router_config(folder: Path, pki: Path, listen: str) -> Path:
    """`meca keys acl` for the fleet file, with the transport lease added."""
    out = _run_meca(
        "keys", "acl", "--fleet", str(folder / "fleet.yaml"), "--out", str(folder / "acl"), "--listen", listen,
        "--ca", str(pki / "ca.pem"), "--cert", str(pki / "router.pem"), "--key", str(pki / "router.key"),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    text = (folder / "acl" / acl.CONFIG_NAME).read_text(encoding="utf-8")
    conf = json.loads("\n".join(ln for ln in text.splitlines() if not ln.startswith("//")))
    conf["transport"]["link"]["tx"] = {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}
    path = folder / "router.json5"
    path.write_text(json.dumps(conf, indent=2) + "\n", encoding="utf-8")
    return path


def _run_meca(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*_meca(), *args], cwd=REPO_ROOT, env=_env(), capture_output=True, text=True, timeout=60
    )


class Observer:
    """The JSON lines of `netns_probe watch`, read from its log."""

    def __init__(self, log: Path) -> None:
        self.log = log

    def lines(self) -> list[dict]:
        out = []
        for ln in self.log.read_text(encoding="utf-8", errors="replace").splitlines():
            if ln.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):  # the line being written
                    out.append(json.loads(ln))
        return out

    def latest(self) -> dict | None:
        lines = self.lines()
        return lines[-1] if lines else None

    def wait(self, pred: Callable[[dict], bool], timeout_s: float) -> dict | None:
        """The first line from now on for which pred holds; None after timeout_s."""
        start = len(self.lines())
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines()[start:]:
                if pred(line):
                    return line
            time.sleep(0.05)
        return None

    def since(self, t: float) -> list[dict]:
        return [ln for ln in self.lines() if ln["t"] >= t]


@pytest.fixture
def lab():
    reason = why_not()
    if reason is not None:
        pytest.skip(reason)
    if not have_openssl():
        pytest.skip("needs the openssl command line to make the test certificates")
    pytest.importorskip("zenoh")
    with Lab.create(HOSTS) as made:
        yield made


def _log(folder: Path, name: str) -> str:
    path = folder / f"{name}.log"
    return path.read_text(encoding="utf-8", errors="replace")[-3000:] if path.exists() else ""


def test_a_fleet_across_hosts_with_mutual_tls_and_access_rules_survives_a_cut_cable(lab, tmp_path, model):
    files = write_files(tmp_path, PORT, n_robots=3, n_targets=1, time_limit_s=120.0, success="strict")
    pki = tmp_path / "pki"
    pki.mkdir()
    router_ip = lab.addr("router")
    certs = [("router", f"{FLEET}-router", "ca", f"IP:{router_ip}")]
    certs += [(n, f"{FLEET}-{n}", "ca", f"DNS:{FLEET}-{n}") for n in ("ground", "plant", *ROBOTS)]
    make_pki(pki, certs, cas=(("ca", "meca-test-ca"),))
    endpoint = f"tls/{router_ip}:{PORT}"
    router_cfg = router_config(tmp_path, pki, endpoint)
    cfg = {}
    for name in ("ground", "plant", *ROBOTS):
        cfg[name] = tmp_path / f"{name}-tls.json5"
        cfg[name].write_text(client_tls(pki, name, endpoint), encoding="utf-8")
    nocert = {
        "mode": "client",
        "connect": {"endpoints": [endpoint], "timeout_ms": 3000, "exit_on_failure": True},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {"root_ca_certificate": str(pki / "ca.pem"), "verify_name_on_connect": True},
            }
        },
    }
    (tmp_path / "nocert.json5").write_text(json.dumps(nocert), encoding="utf-8")
    model_path, manifest = model
    common = ["--fleet", str(files.fleet), "--mission", str(files.mission)]
    env, meca, probe = _env(), _meca(), [sys.executable, "-m", "tests.sim.netns_probe"]

    def start(host: str, name: str, argv: list[str]):
        return lab.start(host, argv, tmp_path / f"{name}.log", cwd=REPO_ROOT, env=env)

    router = start("router", "router", [*meca, "router", "--zenoh", str(router_cfg)])
    assert wait_until(lambda: "listening" in _log(tmp_path, "router") or router.poll() is not None, 30)
    assert router.poll() is None, _log(tmp_path, "router")
    start("ground", "watch", [*probe, "watch", "--zenoh", str(cfg["ground"]), *common[:2]])
    plant = start(
        "plant", "plant", [*meca, "sim", "plant", *common, "--zenoh", str(cfg["plant"]), "--seed", "3"]
    )
    agent_args = ["onboard", *common, "--model", str(model_path), "--manifest", str(manifest)]
    agents = {r: start(r, r, [*meca, *agent_args, "--robot", r, "--zenoh", str(cfg[r])]) for r in ROBOTS}
    obs = Observer(tmp_path / "watch.log")

    def every(line: dict, pred: Callable[[dict], bool], ids=ROBOTS) -> bool:
        return all(pred(line["robots"][r]) for r in ids)

    logs = lambda: {n: _log(tmp_path, n) for n in ("router", "plant", "watch", *ROBOTS)}  # noqa: E731
    up = obs.wait(lambda ln: every(ln, lambda h: h["health"] == "alive" and h["state"] == "IDLE"), 90.0)
    assert up is not None, logs()
    assert plant.poll() is None and all(p.poll() is None for p in agents.values())

    # --- Access rules: a robot cannot publish mission commands; a client without a certificate is refused.
    forge = start("r1", "forge", [*probe, "forge", "--zenoh", str(cfg["r1"]), *common[:2],
                                              "--robot", "r1", "--seconds", "2"])  # fmt: skip
    refused = start(
        "r2", "nocert", [*probe, "nocert", "--zenoh", str(tmp_path / "nocert.json5"), *common[:2]]
    )
    assert forge.wait(30) == 0 and refused.wait(30) == 0, (_log(tmp_path, "forge"), _log(tmp_path, "nocert"))
    sent = json.loads(_log(tmp_path, "forge").strip().splitlines()[-1])["sent"]
    nocert_report = json.loads(_log(tmp_path, "nocert").strip().splitlines()[-1])
    time.sleep(1.0)  # what was denied is given time to arrive anyway
    after = obs.latest()
    assert sent >= 10 and after["probe"] > 0, after  # the control: r1's own key went through the router
    assert after["forged"] == 0, after  # the ground never heard the forged e-stops
    assert every(after, lambda h: h["state"] == "IDLE"), after  # nor did the agents (they would latch ESTOP)
    assert nocert_report["opened"] is False or nocert_report.get("routers") == [], nocert_report
    for r in ROBOTS:
        assert "ESTOP" not in _log(tmp_path, r), _log(tmp_path, r)

    # --- A mission: the station arms, every robot alive and tracked, it runs.
    start("ground", "ground", [*meca, "ground", *common, "--zenoh", str(cfg["ground"]), "--start",
                               "--no-view", "--ready-timeout", "60"])  # fmt: skip
    running = obs.wait(
        lambda ln: ln["mission"] == "RUNNING" and every(ln, lambda h: h["state"] == "RUNNING"), 60.0
    )
    assert running is not None, (obs.latest(), _log(tmp_path, "ground"))
    time.sleep(1.5)
    flying = obs.latest()
    assert all(a is not None and a < CMD_AGE_MAX_S for a in flying["cmd_age_s"].values()), flying

    # --- r2's cable is cut for OUTAGE_S.
    t_cut = time.monotonic()
    lab.link("r2", up=False)
    lost = obs.wait(lambda ln: ln["robots"]["r2"]["health"] == "lost", OUTAGE_S)
    assert lost is not None, obs.latest()
    time.sleep(max(0.0, t_cut + OUTAGE_S - time.monotonic()))
    t_up = time.monotonic()
    lost_s = lost["t"] - t_cut
    gone = next((ln for ln in obs.since(t_cut) if not ln["robots"]["r2"]["token"]), None)
    token = f"after {gone['t'] - t_cut:.2f} s" if gone is not None else f"not within the {OUTAGE_S:g} s cut"
    print(f"\nr2's cable cut: the ground flags r2 lost after {lost_s:.2f} s (statuses stopped); its "
          f"liveliness token is withdrawn {token} (zenoh lease {LEASE_MS} ms)")  # fmt: skip
    assert lost_s <= LEASE_MS / 1000, lost_s
    during = [ln for ln in obs.since(t_cut) if ln["t"] < t_up]
    assert during and all(ln["mission"] == "RUNNING" for ln in during), during[-1:]
    assert all(every(ln, lambda h: h["state"] == "RUNNING", ("r1", "r3")) for ln in during), during[-1:]
    ages = [ln["cmd_age_s"][r] for ln in during for r in ("r1", "r3")]
    assert all(a is not None and a < CMD_AGE_MAX_S for a in ages), max(a or 99 for a in ages)
    assert max(ln["cmd_age_s"]["r2"] or 0 for ln in during) > 1.0  # nothing of r2's reached the plant
    assert "robot r2 lost" in _log(tmp_path, "ground"), _log(tmp_path, "ground")

    # --- The cable is back: r2 rejoins and holds while the others fly on.
    statuses = obs.latest()["robots"]["r2"]["statuses"]
    lab.link("r2", up=True)
    back = obs.wait(
        lambda ln: (
            (h := ln["robots"]["r2"])["token"] and h["health"] == "alive" and h["statuses"] > statuses + 2
        ),
        REJOIN_TIMEOUT_S,
    )
    assert back is not None, (obs.latest(), _log(tmp_path, "r2"))
    print(f"r2 rejoined {back['t'] - t_up:.2f} s after its cable was plugged in again")
    time.sleep(HOLD_WATCH_S)
    rejoined = obs.since(back["t"])
    assert rejoined and all(ln["robots"]["r2"]["state"] == "HOLD" for ln in rejoined), rejoined[-1]
    assert all(ln["mission"] == "RUNNING" for ln in rejoined), rejoined[-1]
    assert all(every(ln, lambda h: h["state"] == "RUNNING", ("r1", "r3")) for ln in rejoined), rejoined[-1]
    assert rejoined[-1]["cmd_age_s"]["r2"] < CMD_AGE_MAX_S  # its hold commands reach the plant again
    assert "link lost" in _log(tmp_path, "r2"), _log(tmp_path, "r2")

    # --- A new start from a shell on the ground host: r2 flies again with the others.
    restart = start("ground", "start", [*meca, "mission", "start", *common, "--zenoh", str(cfg["ground"]),
                                        "--mission-id", "after-the-cut"])  # fmt: skip
    assert restart.wait(60) == 0, _log(tmp_path, "start")
    again = obs.wait(
        lambda ln: ln["mission_id"] == "after-the-cut" and every(ln, lambda h: h["state"] == "RUNNING"), 15.0
    )
    assert again is not None, (obs.latest(), _log(tmp_path, "r2"))
