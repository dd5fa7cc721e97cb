"""Wire messages over real zenoh sessions on 127.0.0.1; the session helper (configs, signals, fork guard)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading

import pytest
import zenoh

from onboard import keys, protocol
from onboard.errors import ConfigError
from onboard.protocol import MissionCommand, MissionVerifier, MocapFrame
from onboard.zsession import FORK_EXIT_CODE, ZenohSession, load_config, loopback_config, open_session
from tests.conftest import free_port, wait_until
from tests.messages import At, mocap_frame, robot_status

FLEET = "lab1"
KEY = b"k" * 32


class Inbox:
    """A zenoh callback that only appends (never blocks, never calls zenoh) and a way to wait for it."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def snapshot(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self.samples)


def publish_until_received(
    session: zenoh.Session, key: str, payload: bytes, inbox: Inbox, n: int = 1
) -> bool:
    """Publish until the subscriber has n samples: a new subscription takes a moment to propagate."""

    def got() -> bool:
        if len(inbox.snapshot()) >= n:
            return True
        session.put(key, payload)
        return False

    return wait_until(got, timeout_s=10.0, interval_s=0.02)


def frame() -> MocapFrame:
    return mocap_frame(
        42,
        1_700_000_000_123_456_789,
        robots={"r1": At((0.25, -0.5), (0.1, 0.0)), "r2": At((-1.0, 1.0), (0.0, -0.3), valid=False)},
        targets={"t0": At((0.0, 0.0), (0.05, 0.05))},
        obstacles={"o0": (0.4, 0.4)},
    )


def test_mocap_frame_published_by_one_peer_arrives_decoded_and_equal(zenoh_pair):
    inbox = Inbox()
    zenoh_pair.listener.declare_subscriber(keys.all_under(FLEET), inbox)
    sent = frame()
    assert publish_until_received(zenoh_pair.connector, keys.mocap(FLEET), protocol.encode(sent), inbox)
    key, payload = inbox.snapshot()[0]
    assert key == keys.mocap(FLEET)
    assert protocol.TOPIC_SCHEMAS[keys.parse(key).topic] == MocapFrame.SCHEMA_NAME
    assert protocol.decode_mocap_frame(payload) == sent


def test_signed_mission_from_one_peer_is_verified_by_the_other(zenoh_pair):
    inbox = Inbox()
    zenoh_pair.listener.declare_subscriber(keys.mission(FLEET), inbox)
    signer = protocol.MissionSigner(KEY, FLEET, sender="ground")
    payload = signer.sign("start", "m-001", {"n_robots": 6})
    assert publish_until_received(zenoh_pair.connector, keys.mission(FLEET), payload, inbox)
    verifier = MissionVerifier(KEY, fleet=FLEET)
    received = [p for _, p in inbox.snapshot()]
    cmd = verifier.verify(received[0])
    assert (cmd.kind, cmd.mission_id, dict(cmd.params)) == ("start", "m-001", {"n_robots": 6})
    # The publisher may have sent the same bytes more than once while the subscription propagated:
    # every copy after the first is a replay.
    for dup in received[1:]:
        with pytest.raises(protocol.AuthError) as info:
            verifier.verify(dup)
        assert info.value.reason == "replayed"


def test_status_wildcard_receives_every_robot(zenoh_pair):
    inbox = Inbox()
    zenoh_pair.listener.declare_subscriber(keys.all_status(FLEET), inbox)
    for n, rid in enumerate(("r1", "r2"), start=1):
        # Sent before the status on the same link, so it would have arrived first had the wildcard matched it.
        zenoh_pair.connector.put(keys.robot_cmd(FLEET, rid), b"not a status")
        payload = protocol.encode(robot_status(seq=1, t_ns=5, robot_id=rid, state="IDLE"))
        assert publish_until_received(
            zenoh_pair.connector, keys.robot_status(FLEET, rid), payload, inbox, n=n
        )
    assert wait_until(lambda: {keys.parse(k).robot_id for k, _ in inbox.snapshot()} == {"r1", "r2"})
    assert all(keys.parse(k).topic == keys.STATUS for k, _ in inbox.snapshot())


def test_liveliness_token_is_seen_under_alive_wildcard(zenoh_pair):
    inbox = Inbox()
    zenoh_pair.listener.liveliness().declare_subscriber(keys.alive_all(FLEET), inbox, history=True)
    token = zenoh_pair.connector.liveliness().declare_token(keys.alive(FLEET, "agent", "r1"))
    try:
        assert wait_until(lambda: len(inbox.snapshot()) >= 1, timeout_s=10.0)
        parsed = keys.parse(inbox.snapshot()[0][0])
        assert (parsed.topic, parsed.role, parsed.node_id) == ("alive", "agent", "r1")
    finally:
        token.undeclare()


def test_loopback_config_listens_on_loopback_with_multicast_off():
    conf = loopback_config(7447, (7448, 7449))
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert conf.get_json("connect/endpoints") == '["tcp/127.0.0.1:7448","tcp/127.0.0.1:7449"]'


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"listen_port": 70000}, "invalid TCP port"),
        ({"listen_port": 7447, "mode": "client", "connect_ports": (7448,)}, "cannot listen"),
        ({"mode": "client"}, "needs at least one connect port"),
        ({"mode": "bridge"}, "mode must be"),
    ],
)
def test_loopback_config_rejects_bad_arguments(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        loopback_config(**kwargs)


def test_load_config_reads_json5_file_and_applies_overrides(tmp_path):
    path = tmp_path / "agent.json5"
    path.write_text("{ mode: 'client', /* comment */ connect: { endpoints: ['tcp/127.0.0.1:7447'] }, }\n")
    conf = load_config(path, {"scouting/multicast/enabled": False})
    assert conf.get_json("mode") == '"client"'
    assert conf.get_json("scouting/multicast/enabled") == "false"


def test_load_config_names_the_file_or_key_that_is_wrong(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', oops ")
    with pytest.raises(ConfigError, match="bad.json5"):
        load_config(bad)
    with pytest.raises(ConfigError, match="no/such/key"):
        load_config(None, {"no/such/key": 1})


def test_opening_on_a_port_in_use_is_a_config_error(zenoh_pair):
    with pytest.raises(ConfigError, match="cannot open zenoh session"):
        ZenohSession(loopback_config(zenoh_pair.port), handle_signals=False)


def test_sigterm_sets_stop_and_close_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with open_session(loopback_config(free_port())) as zs:
        assert signal.getsignal(signal.SIGTERM) != before
        assert not zs.stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert zs.stop.wait(5.0)
    assert zs.closed
    assert signal.getsignal(signal.SIGTERM) == before


def test_open_session_accepts_overrides_and_closes_on_exception():
    with (
        pytest.raises(RuntimeError, match="boom"),
        open_session(
            None,
            overrides={"scouting/multicast/enabled": False, "listen/endpoints": []},
            handle_signals=False,
        ) as zs,
    ):
        raise RuntimeError("boom")
    assert zs.closed


def test_fork_after_session_exits_child_but_subprocess_still_works(repo_root):
    # Run in a fresh interpreter: the test process itself must not fork.
    script = textwrap.dedent(
        """
        import os, subprocess, sys
        from onboard.zsession import loopback_config, open_session
        with open_session(loopback_config(None), handle_signals=False):
            rc = subprocess.run([sys.executable, "-c", "print('child ok')"], capture_output=True, text=True)
            print("subprocess", rc.returncode, rc.stdout.strip())
            pid = os.fork()
            if pid == 0:
                print("forked child kept running", flush=True)
                os._exit(0)
            _, status = os.waitpid(pid, 0)
            print("fork", os.waitstatus_to_exitcode(status))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=repo_root
    )
    assert out.returncode == 0, out.stderr
    assert "subprocess 0 child ok" in out.stdout
    assert f"fork {FORK_EXIT_CODE}" in out.stdout
    assert "forked child kept running" not in out.stdout
    assert "spawn" in out.stderr


def test_mission_params_survive_the_wire_exactly(zenoh_pair):
    inbox = Inbox()
    zenoh_pair.listener.declare_subscriber(keys.mission(FLEET), inbox)
    cmd = MissionCommand(
        7, 1, "start", "m-2", FLEET, params={"speed": 0.5, "n": 3, "name": "ring"}, sender="ground"
    )
    payload = protocol.encode(cmd)
    assert publish_until_received(zenoh_pair.connector, keys.mission(FLEET), payload, inbox)
    got = protocol.decode_mission_command(inbox.snapshot()[0][1])
    assert got == cmd
    assert type(got.params["n"]) is int and type(got.params["speed"]) is float


def test_clients_of_one_hub_peer_reach_each_other(zenoh_factory):
    # The single-host fleet layout the zsession docstring recommends: one listening peer, the rest clients.
    hub_port = free_port()
    zenoh_factory(listen_port=hub_port)
    robot = zenoh_factory(connect_ports=(hub_port,), mode="client")
    ground = zenoh_factory(connect_ports=(hub_port,), mode="client")
    inbox = Inbox()
    ground.declare_subscriber(keys.all_status(FLEET), inbox)
    payload = protocol.encode(robot_status(seq=1, t_ns=1, robot_id="r1", state="IDLE"))
    assert publish_until_received(robot, keys.robot_status(FLEET, "r1"), payload, inbox)


def test_peers_with_gossip_find_each_other_through_the_first(zenoh_factory):
    first, second, third = free_port(), free_port(), free_port()
    zenoh_factory(listen_port=first, gossip=True)
    a = zenoh_factory(listen_port=second, connect_ports=(first,), gossip=True)
    b = zenoh_factory(listen_port=third, connect_ports=(first,), gossip=True)
    inbox = Inbox()
    b.declare_subscriber(keys.mocap(FLEET), inbox)
    assert publish_until_received(a, keys.mocap(FLEET), protocol.encode(frame()), inbox)
