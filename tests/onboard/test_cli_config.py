"""Tests of `meca config check`, run as a real process the way a user runs it."""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
from pathlib import Path

from onboard.commands import DEFAULT_FLEET, DEFAULT_MISSION, add_fleet_mission_args
from tests.cli import meca as _meca

ROOT = Path(__file__).resolve().parents[2]
FLEET = ROOT / "deploy" / "fleet.yaml"


def test_config_check_accepts_the_shipped_files():
    result = _meca("config", "check")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("# valid: deploy/fleet.yaml and deploy/mission.yaml")
    for robot in ("r1", "r6"):
        assert f"  {robot}  {robot}    omni_base  0.05" in result.stdout
    assert "time_limit_steps: 50" in result.stdout
    assert "# zenoh accepts deploy/zenoh/peer-loopback.json5" in result.stdout
    assert "WARNING: the public demo key" in result.stdout


def test_config_check_json_gives_the_resolved_configuration():
    key_hex = "5a" * 32
    result = _meca("config", "check", "--fleet", "deploy/fleet-lab.yaml", "--json", env_key=key_hex)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    robots = {r["id"]: r for r in report["fleet"]["robots"]}
    assert robots["r5"]["max_speed_mps"] == 0.6 and robots["r7"]["enabled"] is False
    assert report["derived"]["enabled_robots"] == ["r1", "r2", "r3", "r4", "r5", "r6"]
    assert report["mission"]["arena"]["x_m"] == [-1.5, 1.5]
    assert report["checks"]["fleet_key"]["source"] == "env MECA_FLEET_KEY"
    assert "warning" not in report["checks"]["fleet_key"]
    assert key_hex not in result.stdout  # the key itself is never printed
    assert set(report["checks"]["zenoh_configs"]) == {
        "deploy/zenoh/client-ground.json5",
        "deploy/zenoh/client-robot.json5",
    }


def _one_line_error(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 2
    assert result.stdout == ""
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def test_broken_fleet_prints_one_line_naming_file_and_key_and_exits_2(tmp_path):
    broken = tmp_path / "broken.yaml"
    text = FLEET.read_text(encoding="utf-8").replace("{id: r3, body: r3}", "{id: r3, body: r3, colour: red}")
    broken.write_text(text, encoding="utf-8")
    line = _one_line_error(_meca("config", "check", "--fleet", str(broken)))
    assert line == (
        f"meca: error: {broken}: robots[2].colour: unknown key "
        "(expected one of id, body, type, enabled, zenoh, command_frame, radius_m, max_speed_mps, max_accel_mps2)"
    )


def test_broken_mission_prints_one_line_and_exits_2(tmp_path):
    broken = tmp_path / "mission.yaml"
    text = (ROOT / DEFAULT_MISSION).read_text(encoding="utf-8").replace("rho_m: 0.2", "rho_m: -0.2")
    broken.write_text(text, encoding="utf-8")
    line = _one_line_error(_meca("config", "check", "--mission", str(broken)))
    assert line == f"meca: error: {broken}: rho_m: expected a number in (0, 2], got -0.2"


def test_outside_the_repository_the_default_files_are_reported_missing(tmp_path):
    line = _one_line_error(_meca("config", "check", cwd=tmp_path))
    assert line == (
        "meca: error: deploy/fleet.yaml: file not found "
        "(pass --fleet PATH, or write a lab's config folder with `meca init DIR`)"
    )


def test_a_zenoh_config_that_zenoh_rejects_is_reported_with_its_key(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoint: [] } }\n', encoding="utf-8")
    fleet = tmp_path / "fleet.yaml"
    text = FLEET.read_text(encoding="utf-8").replace(
        "  robot: zenoh/peer-loopback.json5", "  robot: bad.json5"
    )
    text = text.replace("zenoh/peer-loopback.json5", str(ROOT / "deploy" / "zenoh" / "peer-loopback.json5"))
    fleet.write_text(text.replace("key_file: keys/dev.key", "key_file: null"), encoding="utf-8")
    mission = ROOT / DEFAULT_MISSION
    line = _one_line_error(
        _meca("config", "check", "--fleet", str(fleet), "--mission", str(mission), env_key="ab" * 32)
    )
    assert line.startswith(
        f"meca: error: {fleet}: zenoh.robot: {bad}: zenoh rejects it: "
        "line 1, column 27: unknown field `endpoint`"
    )


def test_a_fleet_too_small_for_the_mission_is_reported(tmp_path):
    fleet = tmp_path / "fleet.yaml"
    text = FLEET.read_text(encoding="utf-8").replace("{id: r6, body: r6}", "{id: r6, enabled: false}")
    fleet.write_text(text, encoding="utf-8")
    line = _one_line_error(_meca("config", "check", "--fleet", str(fleet)))
    assert line == (
        f"meca: error: {DEFAULT_MISSION}: targets: 2 targets need at least 6 enabled robots "
        f"(groups of >= 3), {fleet} enables 5"
    )


def test_config_check_help_has_a_description_and_an_example():
    result = _meca("config", "check", "--help")
    assert result.returncode == 0
    assert "Validate the fleet and mission files" in result.stdout
    assert "Examples:\n  meca config check\n" in result.stdout


def test_fleet_and_mission_args_default_to_the_repository_files():
    parser = argparse.ArgumentParser()
    add_fleet_mission_args(parser)
    args = parser.parse_args([])
    assert (args.fleet, args.mission) == (DEFAULT_FLEET, DEFAULT_MISSION)
    assert (ROOT / args.fleet).is_file() and (ROOT / args.mission).is_file()
    only_fleet = argparse.ArgumentParser()
    add_fleet_mission_args(only_fleet, mission=False)
    assert vars(only_fleet.parse_args(["--fleet", "x.yaml"])) == {"fleet": "x.yaml", "dev": False}


DEV_KEY_HEX = next(
    ln.strip()
    for ln in (ROOT / "deploy" / "keys" / "dev.key").read_text().splitlines()
    if ln.strip()[:1] != "#"
)


def test_the_demo_key_is_known_by_its_content():
    from onboard.config import DEV_KEY_SHA256, is_dev_key

    assert is_dev_key(bytes.fromhex(DEV_KEY_HEX)) and not is_dev_key(bytes.fromhex("3c" * 32))
    assert hashlib.sha256(bytes.fromhex(DEV_KEY_HEX)).hexdigest() == DEV_KEY_SHA256


def test_the_demo_key_is_refused_under_backend_real_unless_dev_and_warned_about_under_any_name(tmp_path):
    lab = ("config", "check", "--fleet", "deploy/fleet-lab.yaml")  # backend: real, key from MECA_FLEET_KEY
    refused = _meca(*lab, env_key=DEV_KEY_HEX)
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert "public demo key, refused under backend: real" in refused.stderr and "--dev" in refused.stderr
    allowed = _meca(*lab, "--dev", env_key=DEV_KEY_HEX)
    assert allowed.returncode == 0, allowed.stderr
    assert "WARNING: the public demo key" in allowed.stdout
    assert "WARNING" not in _meca(*lab, env_key="3c" * 32).stdout  # a lab's own key
    # The demo key under another file name, on the sim backend: accepted, with the warning.
    fleet = (
        (ROOT / "deploy" / "fleet.yaml").read_text().replace("key_file: keys/dev.key", "key_file: lab.key")
    )
    (tmp_path / "lab.key").write_text(DEV_KEY_HEX + "\n")
    for rel in ("zenoh", "keys"):
        (tmp_path / rel).symlink_to(ROOT / "deploy" / rel)
    (tmp_path / "fleet.yaml").write_text(fleet)
    renamed = _meca("config", "check", "--fleet", str(tmp_path / "fleet.yaml"))
    assert renamed.returncode == 0, renamed.stderr
    assert "WARNING: the public demo key" in renamed.stdout


def test_config_check_warns_about_a_peer_listening_on_every_interface_and_a_disabled_shield(tmp_path):
    (tmp_path / "zenoh").mkdir()
    (tmp_path / "zenoh" / "open-peer.json5").write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/0.0.0.0:17999"] }, scouting: { multicast: { enabled: false } } }'
    )
    fleet = (ROOT / "deploy" / "fleet.yaml").read_text()
    fleet = fleet.replace("ground: zenoh/peer-loopback.json5", "ground: zenoh/open-peer.json5")
    fleet = fleet.replace(
        "robot: zenoh/peer-loopback.json5", f"robot: {ROOT}/deploy/zenoh/peer-loopback.json5"
    )
    fleet = fleet.replace(
        "plant: zenoh/peer-loopback.json5", f"plant: {ROOT}/deploy/zenoh/peer-loopback.json5"
    )
    fleet = fleet.replace("key_file: keys/dev.key", f"key_file: {ROOT}/deploy/keys/dev.key")
    (tmp_path / "fleet.yaml").write_text(fleet)
    mission = (ROOT / "deploy" / "mission.yaml").read_text()
    mission = mission.replace("collision_shield: true", "collision_shield: false")
    mission = mission.replace("model: models/meca_rg.onnx", f"model: {ROOT}/deploy/models/meca_rg.onnx")
    (tmp_path / "mission.yaml").write_text(mission)
    args = (
        "config",
        "check",
        "--fleet",
        str(tmp_path / "fleet.yaml"),
        "--mission",
        str(tmp_path / "mission.yaml"),
    )
    out = _meca(*args)
    assert out.returncode == 0, out.stderr
    warnings = [ln for ln in out.stdout.splitlines() if ln.startswith("# WARNING:")]
    assert len(warnings) == 2, out.stdout
    assert "open-peer.json5 (zenoh.ground): a peer listening on every interface without TLS" in warnings[0]
    assert "tcp/0.0.0.0:17999" in warnings[0]
    assert "safety.collision_shield is false" in warnings[1]
    report = json.loads(_meca(*args, "--json").stdout)
    assert len(report["checks"]["warnings"]) == 2
    shipped = json.loads(_meca("config", "check", "--json").stdout)
    assert shipped["checks"]["warnings"] == []  # the loopback demo configs expose nothing
