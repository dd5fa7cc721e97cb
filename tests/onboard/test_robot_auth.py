"""Robot commands and statuses are authenticated under each robot's own key (onboard.robot_auth), and an
authentic e-stop is obeyed whatever its time and seq, also when signed with the e-stop-only key
(onboard.auth.MissionVerifier)."""

from __future__ import annotations

import secrets

import msgspec
import pytest

from onboard import robot_auth
from onboard.auth import MissionSigner, MissionVerifier
from onboard.errors import ConfigError
from onboard.messages import AuthError, RobotCommand, RobotStatus, decode, encode
from onboard.robot_auth import RobotKeys, RobotVerifier, derive_robot_key, sign

FLEET_KEY = bytes(range(32))
T0 = 1_700_000_000_000_000_000


def _cmd(robot="r1", t=T0, seq=0, v=(0.5, 0.0)) -> RobotCommand:
    return RobotCommand(seq, t, robot, 1, v, "run")


def _verifier(cls=RobotCommand, now=T0) -> RobotVerifier:
    return RobotVerifier(cls, RobotKeys.load("derived", FLEET_KEY, ["r1", "r2"]), clock=lambda: now)


def _reason(verifier: RobotVerifier, payload: bytes, robot: str | None = "r1") -> str:
    with pytest.raises(AuthError) as exc:
        verifier.verify(payload, robot)
    return exc.value.reason


def test_a_signed_command_verifies_and_every_forgery_is_refused_by_its_reason():
    k1, k2 = derive_robot_key(FLEET_KEY, "r1"), derive_robot_key(FLEET_KEY, "r2")
    assert k1 != k2 and len(k1) == 32
    v = _verifier()
    good = sign(_cmd(), k1)
    assert v.verify(good, "r1").velocity_mps == (0.5, 0.0)
    assert _reason(v, good) == "replayed"  # the same bytes again
    assert _reason(v, encode(_cmd(t=T0 + 1))) == "unsigned"
    assert _reason(v, sign(_cmd(t=T0 + 2), k2)) == "bad_mac"  # r2's key cannot speak for r1
    assert _reason(v, sign(_cmd(robot="r2", t=T0 + 3), k2)) == "wrong_robot"  # r2's command on r1's topic
    assert _reason(v, sign(_cmd(robot="r9", t=T0 + 4), k1), None) == "unknown_robot"
    altered = decode(RobotCommand, sign(_cmd(t=T0 + 5), k1))
    altered = msgspec.structs.replace(altered, velocity_mps=(3.0, 0.0))
    assert _reason(v, encode(altered)) == "bad_mac"  # the MAC covers every field
    # A status's MAC does not pass as a command's.
    status = RobotStatus(9, T0 + 6, "r1", "RUNNING", None, None, None, 0, 0, 0, "")
    as_cmd = robot_auth.robot_mac(status, k1)
    assert as_cmd != robot_auth.robot_mac(_cmd(t=T0 + 6), k1)
    assert _verifier(RobotStatus).verify(sign(status, k1), "r1").state == "RUNNING"


def test_time_and_seq_must_grow_and_an_old_command_is_refused_by_a_restarted_receiver():
    k1 = derive_robot_key(FLEET_KEY, "r1")
    v = _verifier()
    v.verify(sign(_cmd(t=T0, seq=5), k1), "r1")
    v.verify(sign(_cmd(t=T0, seq=6), k1), "r1")  # same clock reading, next seq
    assert _reason(v, sign(_cmd(t=T0 - 1, seq=7), k1)) == "replayed"
    restarted = _verifier(now=T0 + 3_000_000_000)
    assert _reason(restarted, sign(_cmd(t=T0, seq=8), k1)) == "stale"  # a capture replayed 3 s later


def test_robot_keys_from_a_folder_and_a_missing_one_is_named(tmp_path):
    (tmp_path / "r1.key").write_text(secrets.token_bytes(32).hex() + "\n")
    (tmp_path / "r1.key").chmod(0o600)
    keys = RobotKeys.load(tmp_path, FLEET_KEY, ["r1"])
    assert "r1" in keys and keys.for_robot("r1") != derive_robot_key(FLEET_KEY, "r1")
    with pytest.raises(ConfigError, match="r2.key"):
        RobotKeys.load(tmp_path, FLEET_KEY, ["r1", "r2"])
    (tmp_path / "r3.key").write_text("abcd\n")
    with pytest.raises(ConfigError, match="r3.key: expected a key of 32"):
        RobotKeys.load(tmp_path, FLEET_KEY, ["r3"])


def test_an_authentic_estop_is_obeyed_whatever_its_time_and_seq_and_nothing_else_is():
    now = [T0]
    agent = MissionVerifier(FLEET_KEY, clock=lambda: now[0], fleet="f", not_before_ns=T0)
    ground = MissionSigner(FLEET_KEY, "f", sender="ground", clock=lambda: now[0])
    agent.verify(ground.sign("stop", "m1"))
    ahead = MissionSigner(FLEET_KEY, "f", sender="cli-1", clock=lambda: now[0] + 3_000_000_000)
    assert agent.verify(ahead.sign("estop", "m1")).kind == "estop"  # 3 s ahead
    with pytest.raises(AuthError, match="ahead"):
        agent.verify(ahead.sign("stop", "m1"))
    behind = MissionSigner(FLEET_KEY, "f", sender="ground", clock=lambda: now[0] - 1_500_000_000)
    assert agent.verify(behind.sign("estop", "m1")).kind == "estop"  # restarted, seq behind
    with pytest.raises(AuthError, match="not above"):
        agent.verify(behind.sign("stop", "m1"))
    old = MissionSigner(FLEET_KEY, "f", sender="old", clock=lambda: T0 - 60_000_000_000).sign("estop", "m1")
    assert agent.verify(old).kind == "estop"  # a replayed e-stop only stops the robot again
    forged = MissionSigner(bytes(32), "f", sender="ground", clock=lambda: now[0]).sign("estop", "m1")
    with pytest.raises(AuthError, match="bad MAC"):
        agent.verify(forged)


def test_the_estop_key_signs_estops_and_nothing_else():
    estop_key = bytes(range(100, 132))
    agent = MissionVerifier(FLEET_KEY, clock=lambda: T0, fleet="f", estop_key=estop_key)
    console = MissionSigner(estop_key, "f", sender="console", clock=lambda: T0)
    assert agent.verify(console.sign("estop", "m1")).kind == "estop"
    for kind in ("start", "stop"):
        with pytest.raises(AuthError, match="bad MAC"):
            agent.verify(console.sign(kind, "m1"))
    without = MissionVerifier(FLEET_KEY, clock=lambda: T0, fleet="f")
    with pytest.raises(AuthError, match="bad MAC"):
        without.verify(console.sign("estop", "m2"))


def test_meca_keys_robots_writes_a_private_key_per_robot_that_the_fleet_file_can_name(tmp_path):
    import stat

    from onboard.config import load_fleet
    from tests.cli import ROOT, meca

    done = meca("keys", "robots", "--fleet", str(ROOT / "deploy" / "fleet.yaml"), str(tmp_path / "rk"))
    assert done.returncode == 0, done.stderr
    fleet = load_fleet(ROOT / "deploy" / "fleet.yaml")
    files = sorted((tmp_path / "rk").iterdir())
    assert [f.name for f in files] == [f"{r}.key" for r in sorted(fleet.robot_ids)]
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in files)
    keys = RobotKeys.load(tmp_path / "rk", FLEET_KEY, fleet.robot_ids)
    assert len({keys.for_robot(r) for r in fleet.robot_ids}) == len(fleet.robot_ids)  # all different
    again = meca("keys", "robots", "--fleet", str(ROOT / "deploy" / "fleet.yaml"), str(tmp_path / "rk"))
    assert again.returncode == 2 and "exist; give --force" in again.stderr
    assert RobotKeys.load(tmp_path / "rk", FLEET_KEY, ["r1"]).for_robot("r1") == keys.for_robot("r1")


def test_a_key_file_other_users_may_read_is_refused_and_the_public_demo_key_is_not(tmp_path):
    import shutil

    from tests.cli import ROOT, meca

    key = tmp_path / "lab.key"
    key.write_text(secrets.token_hex(32) + "\n")
    key.chmod(0o644)
    fleet = (ROOT / "deploy" / "fleet.yaml").read_text().replace("key_file: keys/dev.key", f"key_file: {key}")
    (tmp_path / "fleet.yaml").write_text(fleet)
    for name in ("mission.yaml", "zenoh", "models"):
        src = ROOT / "deploy" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, tmp_path / name)
    files = [str(tmp_path / name) for name in ("fleet.yaml", "mission.yaml")]
    check = ("config", "check", "--fleet", files[0], "--mission", files[1])
    refused = meca(*check)
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        f"meca: error: {key} (auth.key_file of {tmp_path / 'fleet.yaml'}): readable by other users (mode 0644): "
        f"a key must be private to its owner; run: chmod 600 {key}"
    ]
    key.chmod(0o600)
    assert meca(*check).returncode == 0
    (tmp_path / "rk").mkdir()
    (tmp_path / "rk" / "r1.key").write_text(secrets.token_hex(32) + "\n")
    (tmp_path / "rk" / "r1.key").chmod(0o640)
    with pytest.raises(ConfigError, match="r1.key: readable by other users"):
        RobotKeys.load(tmp_path / "rk", FLEET_KEY, ["r1"])
    demo = ROOT / "deploy" / "keys" / "dev.key"
    assert demo.stat().st_mode & 0o044  # the repository's public key, readable by all, is still read
    assert meca("config", "check").returncode == 0
