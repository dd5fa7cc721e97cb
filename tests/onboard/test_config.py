"""Tests of the fleet and mission loader (onboard/config.py) and of the shipped deploy/ files."""

from __future__ import annotations

import ast
import dataclasses
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard import config, spec
from onboard.config import (
    MissionConfig,
    check_compatible,
    fleet_key,
    fleet_key_source,
    load_fleet,
    load_mission,
    to_dict,
)
from onboard.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
FLEET = DEPLOY / "fleet.yaml"
MISSION = DEPLOY / "mission.yaml"


@pytest.fixture(autouse=True)
def _no_key_in_env(monkeypatch):
    monkeypatch.delenv("MECA_FLEET_KEY", raising=False)


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _edited(tmp_path: Path, source: Path, old: str, new: str) -> Path:
    text = source.read_text(encoding="utf-8")
    assert old in text, f"test setup: {old!r} not in {source.name}"
    return _write(tmp_path, source.name, text.replace(old, new, 1))


def _last_line_of(path: Path, new: str) -> int:
    """1-based line number of the last line of the text `new` inserted in the file at `path`."""
    text = path.read_text(encoding="utf-8")
    return text[: text.index(new) + len(new.rstrip("\n"))].count("\n") + 1


# --- The shipped files --------------------------------------------------------------------------------------


def test_shipped_fleet_resolves_six_enabled_omni_bases():
    fleet = load_fleet(FLEET)
    assert fleet.fleet == "demo" and fleet.backend == "sim"
    assert fleet.robot_ids == ("r1", "r2", "r3", "r4", "r5", "r6")
    assert [r.id for r in fleet.enabled_robots] == list(fleet.robot_ids)
    for robot in fleet.robots:
        assert robot.body == robot.id and robot.type == "omni_base"
        assert robot.radius_m == spec.ROBOT_RADIUS_M
        assert robot.max_speed_mps == spec.ROBOT_MAX_SPEED_MPS
        assert robot.zenoh == DEPLOY / "zenoh" / "peer-loopback.json5"
    assert fleet.auth.key_file == DEPLOY / "keys" / "dev.key"
    assert fleet.zenoh.ground.is_file() and fleet.zenoh.plant.is_file()


def test_shipped_mission_holds_the_papers_parameters():
    mission = load_mission(MISSION)
    assert mission.target_ids == ("t1", "t2")
    assert mission.obstacle_ids == ("o1", "o2")
    assert all(o.radius_m == spec.OBSTACLE_RADIUS_M for o in mission.obstacles)
    assert all(t.radius_m == spec.TARGET_RADIUS_M for t in mission.targets)
    half_box_m = spec.TARGET_BOX_SIDE_M / 2
    assert mission.arena.x_m == (-half_box_m, half_box_m) and mission.arena.y_m == (-half_box_m, half_box_m)
    assert mission.rho_m == spec.RHO_M and mission.d_thred_m == spec.D_THRED_M
    assert mission.time_limit_steps == spec.T_MAX_STEPS
    assert mission.policy_period_s == pytest.approx(spec.DT_S)
    assert mission.mocap_rate_hz == 100.0 and mission.target_max_speed_mps == 0.4
    assert mission.success == "paper"
    assert mission.model == DEPLOY / "models" / "meca_rg.onnx"
    check_compatible(load_fleet(FLEET), mission)


def test_loader_constants_and_defaults_agree_with_spec():
    assert config.MIN_GROUP_SIZE == spec.B_MIN
    assert pytest.approx(1.0) == config.POLICY_RATE_HZ * spec.DT_S
    defaults = {f.name: f.default for f in dataclasses.fields(MissionConfig)}
    assert defaults["rho_m"] == spec.RHO_M and defaults["d_thred_m"] == spec.D_THRED_M
    assert round(defaults["time_limit_s"] * defaults["policy_rate_hz"]) == spec.T_MAX_STEPS
    assert {f.name: f.default for f in dataclasses.fields(config.ObstacleConfig)}["radius_m"] == (
        spec.OBSTACLE_RADIUS_M
    )


def test_shipped_lab_fleet_is_valid_and_reads_its_key_from_the_environment(monkeypatch):
    fleet = load_fleet(DEPLOY / "fleet-lab.yaml")
    assert fleet.backend == "real" and fleet.auth.key_file is None
    assert fleet.robot("r5").type == "omni_base_slow" and fleet.robot("r5").max_speed_mps == 0.6
    assert [r.id for r in fleet.enabled_robots] == ["r1", "r2", "r3", "r4", "r5", "r6"]
    with pytest.raises(
        ConfigError, match=r"fleet-lab\.yaml: auth: no fleet key: environment variable MECA_FL"
    ):
        fleet_key(fleet)
    monkeypatch.setenv("MECA_FLEET_KEY", "ab" * 32)
    assert fleet_key(fleet) == bytes([0xAB]) * 32


@pytest.mark.parametrize(
    "name", ["r1", "R_2-b", "9", "x" * 64, "x" * 65, "-r", "_r", "a/b", "a*", "a b", "", "r1\n"]
)
def test_config_names_follow_the_key_expression_id_rule(name):
    from onboard import keys

    assert bool(config.NAME_RE.fullmatch(name)) == bool(keys.ID_RE.match(name))


def test_configs_are_frozen():
    fleet = load_fleet(FLEET)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fleet.robots[0].max_speed_mps = 3.0  # type: ignore[misc]
    assert isinstance(fleet.robots, tuple)


def test_to_dict_gives_json_data():
    data = json.loads(
        json.dumps({"fleet": to_dict(load_fleet(FLEET)), "mission": to_dict(load_mission(MISSION))})
    )
    assert data["fleet"]["robots"][2]["id"] == "r3"
    assert data["mission"]["obstacles"][0]["position_m"] == [0.4, 0.3]


# --- Layering and defaults ----------------------------------------------------------------------------------

_LAYERED = """\
fileversion: 1
fleet: t
backend: real
auth: {key_file: null}
zenoh: {ground: g.json5, robot: r.json5, plant: p.json5}
all: {type: base, max_speed_mps: 0.5, max_accel_mps2: 2, enabled: false}
robot_types:
  base: {radius_m: 0.1, max_speed_mps: 0.8}
  tiny: {radius_m: 0.02}
robots:
  - {id: a}
  - {id: b, body: rb_b, max_speed_mps: 0.3, enabled: true, zenoh: sub/b.json5}
  - {id: c, type: tiny, radius_m: 0.03}
"""


def test_robot_keys_override_their_type_which_overrides_all(tmp_path):
    fleet = load_fleet(_write(tmp_path, "fleet.yaml", _LAYERED))
    a, b, c = fleet.robots
    assert (a.body, a.type, a.radius_m, a.max_speed_mps, a.max_accel_mps2, a.enabled) == (
        "a", "base", 0.1, 0.8, 2.0, False
    )  # fmt: skip
    assert (b.body, b.max_speed_mps, b.enabled) == ("rb_b", 0.3, True)
    assert (c.type, c.radius_m, c.max_speed_mps) == ("tiny", 0.03, 0.5)
    assert isinstance(a.max_accel_mps2, float)  # an int is accepted where a float is expected
    # Relative paths are relative to the file's folder; robots default to the fleet's robot config.
    assert a.zenoh == tmp_path / "r.json5" and b.zenoh == tmp_path / "sub" / "b.json5"
    assert fleet.auth.key_env == "MECA_FLEET_KEY"
    assert fleet.enabled_robots == (b,)


def test_omitted_mission_keys_take_the_documented_defaults(tmp_path):
    path = _write(tmp_path, "m.yaml", "fileversion: 1\nmodel: x.onnx\ntargets: [{id: t, body: T}]\n")
    mission = load_mission(path)
    assert mission.obstacles == () and mission.arena == config.ArenaConfig()
    assert mission.safety == config.SafetyConfig() and mission.heartbeat == config.HeartbeatConfig()
    assert mission.safety.collision_shield is True and mission.mocap_rate_hz == 100.0
    assert mission.model == tmp_path / "x.onnx" and mission.source == path


def test_yaml_1_2_exponent_floats_are_numbers(tmp_path):
    mission = load_mission(_edited(tmp_path, MISSION, "mocap_rate_hz: 100", "mocap_rate_hz: 1.2e2"))
    assert mission.mocap_rate_hz == 120.0
    mission = load_mission(_edited(tmp_path, MISSION, "mocap_rate_hz: 100", "mocap_rate_hz: 2e2"))
    assert mission.mocap_rate_hz == 200.0


# --- Errors: one line naming the file and the key -----------------------------------------------------------

NAME_RULE = "a name of 1 to 64 letters, digits, '_' or '-' that starts with a letter or digit"
# Messages are compared whole; {line} stands for the line of the edit's last line.
_FLEET_ERRORS = [
    ("{id: r3, body: r3}", "{id: r3, body: r3, max_speed_mps: fast}",
     "robots[2].max_speed_mps: expected a number in (0, 5], got 'fast'"),
    ("{id: r3, body: r3}", "{id: r3, body: r3, max_sped: 1}",
     "robots[2].max_sped: unknown key (did you mean 'max_speed_mps'?)"),
    ("{id: r3, body: r3}", "{id: r3, body: r3, radius_m: true}",
     "robots[2].radius_m: expected a number in (0, 1], got True"),
    ("{id: r3, body: r3}", "{id: r3, body: r3, radius_m: .nan}",
     "robots[2].radius_m: expected a number in (0, 1], got nan"),
    ("{id: r3, body: r3}", "{id: r3, body: r3, max_accel_mps2: 0}",
     "robots[2].max_accel_mps2: expected a number in (0, 50], got 0"),
    ("{id: r2, body: r2}", "{body: r2}", "robots[1].id: missing required key"),
    ("{id: r2, body: r2}", "{id: r1}", "robots[1].id: 'r1' is already used by robots[0]"),
    ("{id: r2, body: r2}", "{id: r2, body: r1}", "robots[1].body: 'r1' is already used by robots[0]"),
    ("{id: r2, body: r2}", "{id: r2, type: tank}",
     "robots[1].type: unknown robot type 'tank' (robot_types has: omni_base)"),
    ("{id: r2, body: r2}", "{id: r2/x}",
     f"robots[1].id: expected {NAME_RULE}, got 'r2/x'"),
    ("{id: r2, body: r2}", "{id: r2, id: r7}", "robots[1].id: duplicate key (again on line {line})"),
    ("{id: r2, body: r2}", "{id: r2, enabled: 1}", "robots[1].enabled: expected true or false, got 1"),
    ("    radius_m: 0.05\n", "",
     "robots[0].radius_m: missing (set it in all, robot_types.omni_base or the robot)"),
    ("  type: omni_base\n", "", "robots[0].type: missing (set it here or in all.type)"),
    ("  enabled: true\n", "  enabled: false\n", "robots: no robot is enabled"),
    ("backend: sim", "backend: simulation", "backend: expected one of 'sim', 'real', got 'simulation'"),
    ("{id: r2, body: r2}", "{id: r2, body: no}",
     "robots[1].body: expected a non-empty string, got False (quote it to mean the word)"),
    ("fleet: demo", "fleet: 'my fleet'",
     f"fleet: expected {NAME_RULE}, got 'my fleet'"),
    ("fileversion: 1", "fileversion: true", "fileversion: expected 1, got True"),
    ("fileversion: 1", "fileversion: 1.0", "fileversion: expected 1, got 1.0"),
    ("fileversion: 1", "fileversion: 2", "fileversion: expected 1, got 2"),
    ("fileversion: 1\n", "", "fileversion: missing required key (this loader reads fileversion: 1)"),
    ("key_env: MECA_FLEET_KEY", "key_env: MECA-KEY",
     "auth.key_env: expected an environment variable name, got 'MECA-KEY'"),
    ("key_file: keys/dev.key", "key_file: 3", "auth.key_file: expected a file path or null, got 3"),
    ("  plant: zenoh/peer-loopback.json5\n", "", "zenoh.plant: missing required key"),
    ("  omni_base:\n", "  omni_base:\n    max_speed_mps: 2\n  omni_base:\n",
     "robot_types.omni_base: duplicate key (again on line {line})"),
    ("  omni_base:\n", "  omni base:\n",
     f"robot_types.omni base: expected the key to be {NAME_RULE}"),
    ("robots:\n", "robot:\n", "robot: unknown key (did you mean 'robots'?)"),
]  # fmt: skip


@pytest.mark.parametrize(("old", "new", "message"), _FLEET_ERRORS)
def test_invalid_fleet_raises_one_line_naming_file_and_key(tmp_path, old, new, message):
    path = _edited(tmp_path, FLEET, old, new)
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    assert str(info.value) == f"{path}: {message.format(line=_last_line_of(path, new))}"


_MISSION_ERRORS = [
    ("mocap_rate_hz: 100", "mocap_rate_hz: 400", "mocap_rate_hz: expected a number in [50, 360], got 400"),
    ("mocap_rate_hz: 100", "mocap_rate_hz: '100'",
     "mocap_rate_hz: expected a number in [50, 360], got '100'"),
    ("policy_rate_hz: 10", "policy_rate_hz: 20",
     "policy_rate_hz: expected 10 (the policy's training step is 0.1 s), got 20"),
    ("success: paper", "success: lenient", "success: expected one of 'paper', 'strict', got 'lenient'"),
    ("x_m: [-1.5, 1.5]", "x_m: [1.5, -1.5]",
     "arena.x_m: expected [min, max] with min < max, got [1.5, -1.5]"),
    ("x_m: [-1.5, 1.5]", "x_m: [-1.5]", "arena.x_m: expected a list of 2 numbers, got [-1.5]"),
    ("[0.4, 0.3]", "[2.4, 0.3]", "obstacles[0].position_m: [2.4, 0.3] is outside the arena"),
    ("[0.4, 0.3]", "[0.4, zero]", "obstacles[0].position_m[1]: expected a number in [-100, 100], got 'zero'"),
    ("timeout_s: 1.0", "timeout_s: 0.3",
     "heartbeat.timeout_s: expected at least two periods (2 x 0.2 s) so one lost heartbeat does not stop "
     "the fleet, got 0.3"),
    ("time_limit_s: 5.0", "time_limit_s: 5.05",
     "time_limit_s: expected a multiple of the policy period 0.1 s, got 5.05"),
    ("time_limit_s: 5.0", "time_limit_s: -5", "time_limit_s: expected a number in (0, 3600], got -5"),
    ("{id: t2, body: t2}", "{id: o1, body: t2}", "obstacles[0].id: 'o1' is already used by targets[1]"),
    ("{id: t2, body: t2}", "{id: t2, body: t1}", "targets[1].body: 't1' is already used by targets[0]"),
    ("{id: t2, body: t2}", "{id: t2}", "targets[1].body: missing required key"),
    ("  collision_shield: true", "  collision_shield: 1",
     "safety.collision_shield: expected true or false, got 1"),
    ("  collision_shield: true", "  colision_shield: true",
     "safety.colision_shield: unknown key (did you mean 'collision_shield'?)"),
    ("geofence_margin_m: 0.1", "geofence_margin_m: 1.5",
     "safety.geofence_margin_m: expected less than half the arena's smaller side (1.5 m), got 1.5"),
    ("targets:\n  - {id: t1, body: t1}\n  - {id: t2, body: t2}", "targets: []",
     "targets: expected a non-empty list, got []"),
    ("targets:\n  - {id: t1, body: t1}\n  - {id: t2, body: t2}", "targets: t1",
     "targets: expected a non-empty list, got 't1'"),
    ("model: models/meca_rg.onnx", "model:", "model: expected a file path, got None"),
    ("model: models/meca_rg.onnx\n", "", "model: missing required key"),
    ("target_escape: calibrated", "target_escape: teleport",
     "target_escape: unknown target preset 'teleport': expected mpe-f5, calibrated or "
     "<rule>-f<force>-<norm|axis>[-s<radius>], e.g. vertex-f2-axis"),
    ("target_escape: calibrated", "target_escape: vertex-f60-axis",
     "target_escape: target preset 'vertex-f60-axis': escape force must be in (0, 50] m/s^2, got 60"),
    ("rho_m: 0.2", "rho_m: !!python/object/apply:os.system ['echo hacked']",
     "line {line}, column 8: YAML error: could not determine a constructor for the tag "
     "'tag:yaml.org,2002:python/object/apply:os.system'"),
]  # fmt: skip


@pytest.mark.parametrize(("old", "new", "message"), _MISSION_ERRORS)
def test_invalid_mission_raises_one_line_naming_file_and_key(tmp_path, old, new, message):
    path = _edited(tmp_path, MISSION, old, new)
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    assert str(info.value) == f"{path}: {message.format(line=_last_line_of(path, new))}"


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_mission(tmp_path / "nope.yaml")
    assert str(info.value).startswith(f"{tmp_path / 'nope.yaml'}: file not found")


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    path = _edited(tmp_path, FLEET, "robots:\n", "robots: [\n")
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    # The parser stops at the first robot entry, on the line after the unclosed bracket.
    assert str(info.value).startswith(
        f"{path}: line {_last_line_of(path, 'robots: [') + 1}, column 3: YAML error: "
    )
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(("text", "message"), [("", "the file is empty"), ("- a\n", "expected a mapping")])
def test_a_file_that_is_not_a_mapping_is_rejected(tmp_path, text, message):
    path = _write(tmp_path, "fleet.yaml", text)
    with pytest.raises(ConfigError, match=message):
        load_fleet(path)


# --- Fleet key ----------------------------------------------------------------------------------------------


def test_fleet_key_is_read_from_the_key_file():
    fleet = load_fleet(FLEET)
    key = fleet_key(fleet)
    hex_lines = [
        ln for ln in (DEPLOY / "keys" / "dev.key").read_text().splitlines() if not ln.startswith("#")
    ]
    assert key == bytes.fromhex(hex_lines[0]) and len(key) == 32
    assert fleet_key_source(fleet) == f"file {DEPLOY / 'keys' / 'dev.key'}"


def test_env_var_takes_precedence_over_the_key_file(monkeypatch):
    monkeypatch.setenv("MECA_FLEET_KEY", "0f" * 40)
    fleet = load_fleet(FLEET)
    assert fleet_key(fleet) == bytes([0x0F]) * 40
    assert fleet_key_source(fleet) == "env MECA_FLEET_KEY"


def test_missing_key_file_is_a_config_error(tmp_path):
    fleet = load_fleet(_edited(tmp_path, FLEET, "key_file: keys/dev.key", "key_file: keys/none.key"))
    with pytest.raises(ConfigError) as info:
        fleet_key(fleet)
    assert str(info.value) == (
        f"{fleet.source}: auth.key_file: cannot read {tmp_path / 'keys' / 'none.key'}: "
        "No such file or directory"
    )


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("not-hex-secret-" * 5, "the key is not hex"),
        ("ab" * 16 + "\n" + "cd" * 32, "expected one line with the key in hex, found 2"),
        ("ab" * 31, "expected a key of 32 to 1024 bytes, got 31"),
    ],
)
def test_malformed_key_is_rejected_without_echoing_it(monkeypatch, value, message):
    monkeypatch.setenv("MECA_FLEET_KEY", value)
    with pytest.raises(ConfigError) as info:
        fleet_key(load_fleet(FLEET))
    text = str(info.value)
    assert text.startswith("environment variable MECA_FLEET_KEY (auth.key_env of ") and message in text
    assert value.splitlines()[0] not in text and "\n" not in text


# --- Fleet and mission together -----------------------------------------------------------------------------


def test_robot_lookup_by_id():
    fleet = load_fleet(FLEET)
    assert fleet.robot("r4").body == "r4"
    with pytest.raises(ConfigError, match=r"fleet\.yaml: robots: no robot 'r9' \(the fleet has r1, r2"):
        fleet.robot("r9")


def test_two_targets_need_six_enabled_robots(tmp_path):
    fleet = load_fleet(_edited(tmp_path, FLEET, "{id: r6, body: r6}", "{id: r6, body: r6, enabled: false}"))
    mission = load_mission(MISSION)
    with pytest.raises(ConfigError) as info:
        check_compatible(fleet, mission)
    assert str(info.value) == (
        f"{MISSION}: targets: 2 targets need at least 6 enabled robots (groups of >= 3), "
        f"{fleet.source} enables 5"
    )


def test_a_target_cannot_share_a_robots_mocap_body(tmp_path):
    mission = load_mission(_edited(tmp_path, MISSION, "{id: t2, body: t2}", "{id: t2, body: r3}"))
    with pytest.raises(ConfigError, match=r"targets\[1\]\.body: 'r3' is also the body of robot r3"):
        check_compatible(load_fleet(FLEET), mission)


# --- Layering of the code -----------------------------------------------------------------------------------


def test_config_module_imports_only_stdlib_and_yaml():
    imported = set()
    for name in ("config.py", "config_schema.py"):  # the loader and its validation engine
        tree = ast.parse((ROOT / "onboard" / name).read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                imported.add(node.module or "")
    imported.discard("onboard.config_schema")
    outside = {m for m in imported if m.split(".")[0] not in sys.stdlib_module_names}
    assert outside == {
        "yaml",
        "onboard.errors",
        "onboard.keys",
        "onboard.targets",
    }  # those three: stdlib only


def test_the_target_presets_module_imports_only_stdlib_at_the_top():
    tree = ast.parse((ROOT / "onboard" / "targets.py").read_text(encoding="utf-8"))
    top = {n.module for n in tree.body if isinstance(n, ast.ImportFrom)} | {
        a.name for n in tree.body if isinstance(n, ast.Import) for a in n.names
    }
    assert {m for m in top if m.split(".")[0] not in sys.stdlib_module_names} == set()


# --- Zenoh configs ------------------------------------------------------------------------------------------

ZENOH_FILES = sorted((DEPLOY / "zenoh").glob("*.json5"))


def test_the_documented_zenoh_configs_are_shipped():
    names = {p.name for p in ZENOH_FILES}
    assert {
        "peer-loopback.json5",
        "router-ground.json5",
        "client-robot.json5",
        "router-ground-tls.json5",
        "client-robot-tls.json5",
    } <= names


@pytest.mark.parametrize("path", ZENOH_FILES, ids=lambda p: p.name)
def test_zenoh_accepts_each_shipped_config(path):
    zenoh = pytest.importorskip("zenoh")
    zenoh.Config.from_file(str(path))


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _wait_for(predicate, timeout_s: float = 5.0, poke=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if poke is not None:
            poke()
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_loopback_peers_stay_linked_when_the_first_peer_exits():
    zenoh = pytest.importorskip("zenoh")
    (port,) = _free_ports(1)
    text = (DEPLOY / "zenoh" / "peer-loopback.json5").read_text(encoding="utf-8")
    assert text.count("tcp/127.0.0.1:17447") == 2  # the well-known port, in listen and in connect
    text = text.replace("tcp/127.0.0.1:17447", f"tcp/127.0.0.1:{port}")
    first, second, third = (zenoh.open(zenoh.Config.from_json5(text)) for _ in range(3))
    got: list[bytes] = []
    try:
        sub = third.declare_subscriber("meca/test/x", lambda s: got.append(s.payload.to_bytes()))
        # second and third reach each other only through gossip: neither listens on the well-known port.
        assert _wait_for(lambda: len(third.info.peers_zid()) == 2)
        first.close()
        assert _wait_for(lambda: bool(got), poke=lambda: second.put("meca/test/x", b"hello"))
        assert got[0] == b"hello"
        sub.undeclare()
    finally:
        for session in (first, second, third):
            session.close()


def _make_certs(folder: Path) -> None:
    """A lab CA, a router certificate for localhost and a robot certificate with CN r1.meca.lan."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    run = lambda *args: subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)  # noqa: E731
    run("req", "-x509", *ec, "-days", "2", "-keyout", "ca.key", "-out", "ca.pem", "-subj", "/CN=meca-test-ca")
    for name, cn in (("ground", "localhost"), ("robot", "r1.meca.lan")):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        (folder / f"{name}.ext").write_text(f"subjectAltName=DNS:{cn}\n")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-days", "2", "-out", f"{name}.pem", "-extfile", f"{name}.ext")  # fmt: skip


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make certificates")
def test_tls_router_lets_a_robot_publish_status_but_not_mission_commands(tmp_path):
    zenoh = pytest.importorskip("zenoh")
    _make_certs(tmp_path)
    tls_port, tcp_port = _free_ports(2)
    zdir = DEPLOY / "zenoh"

    def conf(name: str, edits: dict[str, str]):
        text = (zdir / name).read_text(encoding="utf-8")
        for old, new in edits.items():
            assert old in text, f"{old!r} not in {name}"
            text = text.replace(old, new)
        text = text.replace("/etc/meca/tls/", f"{tmp_path}/")
        return zenoh.Config.from_json5(text)

    router = zenoh.open(
        conf(
            "router-ground-tls.json5",
            {
                "tls/0.0.0.0:7447": f"tls/localhost:{tls_port}",
                "tcp/127.0.0.1:7448": f"tcp/127.0.0.1:{tcp_port}",
            },
        )
    )
    sessions = [router]
    try:
        ground = zenoh.open(conf("client-ground-tls.json5", {"7448": str(tcp_port)}))
        sessions.append(ground)
        robot = zenoh.open(
            conf("client-robot-tls.json5", {"tls/ground.meca.lan:7447": f"tls/localhost:{tls_port}"})
        )
        sessions.append(robot)
        at_ground: list[tuple[str, bytes]] = []
        at_robot: list[bytes] = []
        subs = [
            ground.declare_subscriber(
                "meca/lab/**", lambda s: at_ground.append((str(s.key_expr), s.payload.to_bytes()))
            ),
            robot.declare_subscriber("meca/lab/mission", lambda s: at_robot.append(s.payload.to_bytes())),
        ]
        status = ("meca/lab/robot/r1/status", b"ok")
        assert _wait_for(lambda: status in at_ground, poke=lambda: robot.put(*status))
        robot.put("meca/lab/mission", b"forged estop")
        robot.put("meca/lab/mocap", b"forged frame")
        robot.put("meca/lab/robot/r1/status", b"after")  # ordered after the forgeries on the same link
        assert _wait_for(lambda: ("meca/lab/robot/r1/status", b"after") in at_ground)
        time.sleep(0.2)
        assert [m for m in at_ground if b"forged" in m[1]] == []
        assert _wait_for(lambda: b"start" in at_robot, poke=lambda: ground.put("meca/lab/mission", b"start"))
        for sub in subs:
            sub.undeclare()
    finally:
        for session in reversed(sessions):
            session.close()


def test_the_ring_mission_flies_the_ring_model_on_the_strict_test():
    from onboard.model import PolicyModel
    from onboard.targets import canonical_name

    ring = load_mission(DEPLOY / "mission-ring.yaml")
    assert ring.success == "strict" and ring.model == DEPLOY / "models" / "meca_rg_ring.onnx"
    assert PolicyModel(ring.model).target_escape == canonical_name(
        ring.target_escape
    )  # trained on its targets
