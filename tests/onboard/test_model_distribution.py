"""Model distribution over zenoh: signed manifest entries, signed switch orders, and real `meca onboard`
processes that fetch a model from a model server (real zenoh on 127.0.0.1, scouting off, real onnxruntime),
check it, swap it in and keep it across a restart, or refuse it in one log line and keep the old one."""

from __future__ import annotations

import contextlib
import hashlib
import io
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from ground.model_server import ModelServer
from onboard import keys, protocol
from onboard.cli import main
from onboard.clock import RealClock
from onboard.messages import AuthError, ModelEntry, WireError, encode
from onboard.model import PolicyModel, load_manifest
from onboard.model_auth import (
    SwitchSigner,
    SwitchVerifier,
    check_entry,
    entry_of,
    model_key,
    model_switch,
    sign_manifest,
)
from onboard.model_fetch import ModelStore, ModelSwitcher, load_stored
from onboard.protocol import MissionSigner, RobotStatus
from tests.conftest import REPO_ROOT, wait_until
from tests.ground.helpers import FLEET, Files, Hub, client_session, stop_processes, write_files

PADS = {"robots": 5, "targets": 2, "obstacles": 2}
OTHER_KEY = bytes(range(32))


@dataclass(frozen=True)
class Models:
    """Two exported policies (a, b) and one with a metadata constant onboard.spec does not have (bad_spec),
    all in one manifest."""

    folder: Path
    manifest: Path
    a: Path
    b: Path
    bad_spec: Path

    def sha(self, path: Path) -> str:
        return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Models:
    pytest.importorskip("torch")
    onnx = pytest.importorskip("onnx")
    import torch

    from training.export import export_onnx, update_manifest
    from training.networks import Actor, ActorConfig

    folder = tmp_path_factory.mktemp("models")
    manifest = folder / "manifest.yaml"
    paths = {}
    for seed, name in enumerate(("a", "b", "bad_spec")):
        torch.manual_seed(seed)
        path = folder / f"{name}.onnx"
        meta = export_onnx(Actor(ActorConfig(hidden=32)).eval(), path, PADS, verify=False)
        if name == "bad_spec":  # trained for another policy period: PolicyModel must refuse it
            proto = onnx.load(str(path))
            for prop in proto.metadata_props:
                if prop.key == "dt_s":
                    prop.value = "0.2"
            onnx.save(proto, str(path))
            meta = {**meta, "dt_s": "0.2"}
        update_manifest(manifest, f"policy_{name}", path, meta)
        paths[name] = path
    return Models(folder, manifest, paths["a"], paths["b"], paths["bad_spec"])


def mission_with_model(files: Files, model: Path) -> None:
    text = files.mission.read_text()
    assert "model: no-model.onnx" in text
    files.mission.write_text(text.replace("model: no-model.onnx", f"model: {model}"))


def start_agent(files: Files, robot_id: str, model_dir: Path, log: Path, *extra: str) -> subprocess.Popen:
    """`meca onboard` for robot_id with the fleet and mission of `files`; stdout and stderr to `log`."""
    args = ["onboard", "--robot", robot_id, "--fleet", str(files.fleet), "--mission", str(files.mission)]
    args += ["--model-dir", str(model_dir), *extra]
    with open(log, "a") as out:  # the child has its own copy
        return subprocess.Popen(
            [sys.executable, "-m", "onboard.cli", *args], cwd=REPO_ROOT, stdout=out, stderr=out
        )


class Statuses:
    """The newest RobotStatus of each robot, decoded from its status key on this test's own session."""

    def __init__(self, port: int) -> None:
        self.zs = client_session(port)
        self._lock = threading.Lock()
        self.newest: dict[str, RobotStatus] = {}
        self._sub = self.zs.session.declare_subscriber(keys.all_status(FLEET), self._on_status)

    def _on_status(self, sample) -> None:
        msg = protocol.decode_robot_status(sample.payload.to_bytes())
        with self._lock:
            self.newest[msg.robot_id] = msg

    def get(self, robot_id: str) -> RobotStatus | None:
        with self._lock:
            return self.newest.get(robot_id)

    def sha(self, robot_id: str) -> str | None:
        s = self.get(robot_id)
        return None if s is None else s.model_sha256

    def close(self) -> None:
        self.zs.close()


@pytest.fixture
def hub():
    """A zenoh router on a free 127.0.0.1 port for one test."""
    h = Hub()
    yield h
    h.close()


@pytest.fixture
def setup(hub, tmp_path, models):
    """Fleet and mission files (the mission's model: a), the manifest signed with the fleet key, a model
    server on the hub, and this test's view of the statuses."""
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    mission_with_model(files, models.a)
    sign_manifest(models.manifest, files.key)
    server = ModelServer(hub.session, FLEET, models.manifest, lambda line: None)
    statuses = Statuses(hub.port)
    procs: dict[str, subprocess.Popen] = {}
    yield files, server, statuses, procs
    stop_processes(procs)
    statuses.close()
    server.close()


def wait_sha(statuses: Statuses, proc: subprocess.Popen, log: Path, want: str | None = None) -> str:
    """Wait until the agent's status reports `want` (None: any model); the agent's log if it does not."""

    def done() -> bool:
        sha = statuses.sha("r1")
        return proc.poll() is not None or (sha is not None and (want is None or sha == want))

    assert wait_until(done, timeout_s=60.0) and proc.poll() is None, log_of(log)
    return statuses.sha("r1")


def log_of(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def wait_log(path: Path, pattern: str, timeout_s: float = 30.0) -> str:
    assert wait_until(lambda: re.search(pattern, log_of(path)), timeout_s=timeout_s), log_of(path)
    return next(line for line in log_of(path).splitlines() if re.search(pattern, line))


def meca(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(list(argv))
    return rc, out.getvalue()


def send_switch(session, key: bytes, entry_name: str, sha: str) -> None:
    """One signed switch order on the fleet's switch topic, once a subscriber is there."""
    pub = session.declare_publisher(model_switch(FLEET))
    assert wait_until(lambda: pub.matching_status.matching, timeout_s=10.0)
    pub.put(SwitchSigner(key, FLEET, sender="test").sign(entry_name, sha))
    pub.undeclare()


# --- Signatures and orders, without zenoh --------------------------------------------------------------------


def test_a_signed_entry_verifies_and_any_change_or_other_key_does_not(models, tmp_path):
    key = bytes(range(1, 33))
    sign_manifest(models.manifest, key)
    raw = load_manifest(models.manifest)[0]
    entry = entry_of(raw)
    check_entry(entry, key)
    with pytest.raises(AuthError, match="bad signature"):
        check_entry(entry, OTHER_KEY)
    altered = ModelEntry(entry.name, entry.sha256, {**entry.metadata, "pad_robots": "9"}, entry.signature)
    with pytest.raises(AuthError, match="bad signature"):
        check_entry(altered, key)
    renamed = ModelEntry("another", entry.sha256, dict(entry.metadata), entry.signature)
    with pytest.raises(AuthError, match="bad signature"):
        check_entry(renamed, key)
    with pytest.raises(AuthError, match="not signed"):
        check_entry(ModelEntry(entry.name, entry.sha256, dict(entry.metadata)), key)
    assert load_manifest(models.manifest)[0]["file"] == raw["file"]  # signing keeps the entries


def test_switch_orders_are_refused_when_forged_replayed_stale_or_for_another_fleet():
    key = bytes(range(1, 33))
    now = [1_000_000_000_000]
    verifier = SwitchVerifier(key, FLEET, clock=lambda: now[0], not_before_ns=0)
    signer = SwitchSigner(key, FLEET, sender="op", clock=lambda: now[0])
    first = signer.sign("policy_b", "b" * 64)
    assert verifier.verify(first).sha256 == "b" * 64
    with pytest.raises(AuthError, match="not above"):
        verifier.verify(first)
    with pytest.raises(AuthError, match="bad MAC"):
        verifier.verify(SwitchSigner(OTHER_KEY, FLEET, sender="op", clock=lambda: now[0]).sign("x", "c" * 64))
    with pytest.raises(AuthError, match="fleet"):
        verifier.verify(SwitchSigner(key, "other", sender="op2", clock=lambda: now[0]).sign("x", "c" * 64))
    late = signer.sign("policy_b", "d" * 64)
    now[0] += 5_000_000_000
    with pytest.raises(AuthError, match="off this clock"):
        verifier.verify(late)
    with pytest.raises(WireError):
        verifier.verify(b'{"v":1}')


def test_a_stored_model_that_changed_on_disk_is_refused(models, tmp_path):
    key = bytes(range(1, 33))
    sign_manifest(models.manifest, key)
    raw = next(e for e in load_manifest(models.manifest) if e["name"] == "policy_b")
    store = ModelStore(tmp_path / "store")
    path = store.save(models.b.read_bytes(), entry_of(raw))
    model, entry = load_stored(store, entry_of(raw).sha256, key)
    assert model.sha256 == entry.sha256 == models.sha(models.b)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(Exception, match="does not match its name"):
        load_stored(store, entry.sha256, key)


def test_an_order_while_a_mission_is_active_is_refused_in_one_line_and_nothing_is_fetched(models, tmp_path):
    key = bytes(range(1, 33))
    lines: list[str] = []
    switcher = ModelSwitcher(FLEET, "r1", key, tmp_path / "store", RealClock(), lines.append)
    running = PolicyModel(models.a)
    order = SwitchSigner(key, FLEET, sender="op").sign("policy_b", models.sha(models.b))

    switcher.offer(order)
    assert switcher.poll("RUNNING", running) is None
    assert len(lines) == 1 and "refused: a mission is RUNNING" in lines[0], lines
    assert not (tmp_path / "store").exists()
    switcher.offer(SwitchSigner(key, FLEET, sender="op2").sign("policy_a", models.sha(models.a)))
    assert switcher.poll("STOPPED", running) is None and lines[-1].endswith("already running it"), lines
    switcher.offer(SwitchSigner(OTHER_KEY, FLEET, sender="op3").sign("policy_b", models.sha(models.b)))
    assert switcher.poll("IDLE", running) is None and "bad MAC" in lines[-1], lines
    assert len(lines) == 3 and not (tmp_path / "store").exists()


# --- Real agents -----------------------------------------------------------------------------------------------


def test_a_model_swaps_over_zenoh_with_its_sha_checked_and_a_restart_keeps_it(setup, models, tmp_path, hub):
    files, server, statuses, procs = setup
    log, store = tmp_path / "r1.log", tmp_path / "r1-models"
    procs["r1"] = start_agent(files, "r1", store, log)
    sha_a, sha_b = models.sha(models.a), models.sha(models.b)
    wait_sha(statuses, procs["r1"], log, sha_a)

    t0 = time.monotonic()
    rc, out = meca(
        "models", "switch", "policy_b", "--fleet", str(files.fleet), "--mission", str(files.mission),
        "--robots", "r1", "--timeout", "30",
    )  # fmt: skip
    took_s = time.monotonic() - t0
    assert rc == 0, (out, log_of(log))
    assert "r1 run policy_b" in out and statuses.sha("r1") == sha_b
    assert server.served == 1
    assert (store / f"{sha_b}.onnx").read_bytes() == models.b.read_bytes()
    assert (store / "current").read_text().strip() == sha_b
    assert "switched to model 'policy_b'" in log_of(log)
    print(f"switch to policy_b confirmed after {took_s:.2f} s")

    procs["r1"].terminate()
    assert procs["r1"].wait(timeout=20) == 0
    statuses.newest.clear()
    procs["r1"] = start_agent(files, "r1", store, log)  # no --model: the folder's current model runs
    assert wait_sha(statuses, procs["r1"], log) == sha_b, log_of(log)
    assert "running the switched model 'policy_b'" in log_of(log)


def test_tampered_bytes_and_a_wrong_entry_signature_are_refused_and_the_old_model_stays(
    setup, models, tmp_path, hub
):
    files, server, statuses, procs = setup
    server.close()  # a rogue server answers instead
    log = tmp_path / "r1.log"
    procs["r1"] = start_agent(files, "r1", tmp_path / "r1-models", log)
    sha_a, sha_b = models.sha(models.a), models.sha(models.b)
    wait_sha(statuses, procs["r1"], log, sha_a)
    raw_b = next(e for e in load_manifest(models.manifest) if e["name"] == "policy_b")
    signed_b = entry_of(raw_b)
    data_b = bytearray(models.b.read_bytes())
    data_b[len(data_b) // 2] ^= 0x01  # one bit of a weight
    served = {"data": bytes(data_b), "entry": signed_b}

    def rogue(query) -> None:
        query.reply(model_key(FLEET, sha_b), served["data"], attachment=encode(served["entry"]))

    queryable = hub.session.declare_queryable(model_key(FLEET, sha_b), rogue)
    try:
        send_switch(statuses.zs.session, files.key, "policy_b", sha_b)
        line = wait_log(log, r"policy_b.*refused")
        assert "sha256" in line and "still running a.onnx" in line, line
        time.sleep(0.5)  # statuses at 5 Hz after the refusal
        assert statuses.sha("r1") == sha_a

        # the right bytes, but an entry signed with another key
        other = ModelEntry(signed_b.name, signed_b.sha256, dict(signed_b.metadata), "")
        from onboard.model_auth import entry_mac

        served.update(
            data=models.b.read_bytes(),
            entry=ModelEntry(other.name, other.sha256, dict(other.metadata), entry_mac(other, OTHER_KEY)),
        )
        send_switch(statuses.zs.session, files.key, "policy_b", sha_b)
        line = wait_log(log, r"policy_b.*refused: manifest entry 'policy_b': bad signature")
        time.sleep(0.5)
        assert statuses.sha("r1") == sha_a
        assert not (tmp_path / "r1-models" / "current").exists()
    finally:
        queryable.undeclare()


def test_a_model_not_in_the_manifest_a_model_for_another_spec_and_an_armed_robot_are_refused(
    setup, models, tmp_path, hub
):
    files, server, statuses, procs = setup
    log = tmp_path / "r1.log"
    procs["r1"] = start_agent(files, "r1", tmp_path / "r1-models", log)
    sha_a = models.sha(models.a)
    wait_sha(statuses, procs["r1"], log, sha_a)
    session = statuses.zs.session

    send_switch(session, files.key, "policy_x", "e" * 64)  # not served
    wait_log(log, r"policy_x.*refused: the model server refused: .*not in the manifest")

    send_switch(session, files.key, "policy_bad_spec", models.sha(models.bad_spec))
    line = wait_log(log, r"policy_bad_spec.*refused")
    assert "dt_s=0.2" in line, line
    assert not (tmp_path / "r1-models" / f"{models.sha(models.bad_spec)}.onnx").exists()

    pub = session.declare_publisher(keys.mission(FLEET))
    assert wait_until(lambda: pub.matching_status.matching, timeout_s=10.0)
    pub.put(MissionSigner(files.key, FLEET, sender="test").sign("start", "m1"))
    assert wait_until(lambda: (s := statuses.get("r1")) is not None and s.state == "ARMED", timeout_s=10.0)
    send_switch(session, files.key, "policy_b", models.sha(models.b))
    wait_log(log, r"policy_b.*refused: a mission is ARMED; still running a.onnx")
    time.sleep(0.5)
    assert statuses.sha("r1") == sha_a and server.served == 1  # only bad_spec was fetched


def test_a_served_model_above_the_size_cap_is_refused_in_one_line_and_the_old_model_stays(
    models, tmp_path, hub
):
    key = bytes(range(1, 33))
    sign_manifest(models.manifest, key)
    server = ModelServer(hub.session, FLEET, models.manifest, lambda line: None)
    agent = client_session(hub.port)
    size_b = models.b.stat().st_size
    lines: list[str] = []
    wake = threading.Event()
    running = PolicyModel(models.a)
    try:
        for cap, sender in ((size_b - 1, "op1"), (size_b, "op2")):  # one byte short, then exactly its size
            switcher = ModelSwitcher(
                FLEET, "r1", key, tmp_path / "store", RealClock(), lines.append, max_model_bytes=cap
            )
            switcher.start(agent.session, wake)
            lines.clear()
            order = SwitchSigner(key, FLEET, sender=sender).sign("policy_b", models.sha(models.b))
            switcher.offer(order)
            swapped: list[PolicyModel | None] = []

            def done(s=switcher, got=swapped) -> bool:
                got.append(s.poll("IDLE", running))
                return got[-1] is not None or any("refused" in line for line in lines)

            assert wait_until(done, timeout_s=20.0), lines
            switcher.close()
            if cap < size_b:
                assert swapped[-1] is None and len(lines) == 1, lines
                assert f"is {size_b} bytes, above the cap of {size_b - 1} bytes" in lines[0], lines
                assert lines[0].endswith("; still running a.onnx"), lines
                assert not (tmp_path / "store").exists()
                assert server.served >= 1  # the server answered; the agent refused the reply by its size
        assert swapped[-1] is not None and swapped[-1].sha256 == models.sha(models.b), lines
        assert (tmp_path / "store" / "current").read_text().strip() == models.sha(models.b)
    finally:
        agent.close()
        server.close()
    with pytest.raises(Exception, match="positive number of bytes"):
        ModelSwitcher(FLEET, "r1", key, tmp_path / "s", RealClock(), lines.append, max_model_bytes=0)
