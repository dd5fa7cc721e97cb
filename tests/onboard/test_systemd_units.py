"""deploy/systemd/*.service: well-formed units whose ExecStart is a `meca` command the real CLI accepts."""

from __future__ import annotations

import configparser
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.cli import meca

ROOT = Path(__file__).resolve().parents[2]
UNITS = ROOT / "deploy" / "systemd"
NAMES = ("meca-onboard@.service", "meca-base@.service", "meca-router.service", "meca-ground.service")
SUBCOMMANDS = {
    "meca-onboard@.service": "onboard",
    "meca-base@.service": "base",
    "meca-router.service": "router",
    "meca-ground.service": "ground",
}


def _unit(name: str) -> configparser.ConfigParser:
    # systemd unit files are INI-like: sections, Key=Value, '#' comments; keys are case-sensitive.
    parser = configparser.ConfigParser(interpolation=None, strict=True, delimiters=("=",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string((UNITS / name).read_text(encoding="utf-8"), source=name)
    return parser


def _exec_start(name: str) -> list[str]:
    return shlex.split(_unit(name)["Service"]["ExecStart"])


def test_the_units_are_the_four_services():
    assert sorted(p.name for p in UNITS.iterdir()) == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_each_unit_has_unit_service_and_install_sections(name):
    unit = _unit(name)
    assert {"Unit", "Service", "Install"} <= set(unit.sections()), unit.sections()
    assert unit["Unit"]["Description"]
    assert "network-online.target" in unit["Unit"]["After"].split()
    assert "network-online.target" in unit["Unit"]["Wants"].split()
    service = unit["Service"]
    assert service["User"] and service["User"] != "root"
    assert service["Restart"] == "on-failure" and service["RestartSec"] == "2"
    assert service["EnvironmentFile"] == "-/etc/meca/meca.env"
    assert service["NoNewPrivileges"] == "yes" and service["PrivateTmp"] == "yes"
    assert service["ProtectSystem"] == "strict"
    assert unit["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.parametrize("name", NAMES)
def test_exec_start_runs_meca_with_flags_its_help_lists(name):
    argv = _exec_start(name)
    assert Path(argv[0]).name == "meca" and argv[0].startswith("/"), argv  # systemd wants an absolute path
    sub = argv[1]
    assert sub == SUBCOMMANDS[name]
    result = meca(sub, "--help")
    assert result.returncode == 0, result.stderr
    flags = [a for a in argv[2:] if a.startswith("--")]
    assert flags, argv
    for flag in flags:
        assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", result.stdout), (
            f"{name}: `meca {sub} --help` does not list {flag}"
        )


@pytest.mark.parametrize("name", ["meca-onboard@.service", "meca-base@.service"])
def test_the_robot_units_are_templates_on_the_robot_id(name):
    argv = _exec_start(name)
    assert argv[argv.index("--robot") + 1] == "%i"
    assert _unit(name)["Service"]["Restart"] == "on-failure"


def test_the_base_unit_drives_the_serial_port_it_may_open():
    unit = _unit("meca-base@.service")["Service"]
    argv = _exec_start("meca-base@.service")
    assert argv[argv.index("--driver") + 1] == "serial"
    assert "dialout" in unit["SupplementaryGroups"].split()
    assert unit.get("PrivateDevices", "no") == "no"  # a private /dev would hide the port


def test_the_ground_unit_records_where_it_may_write():
    unit = _unit("meca-ground.service")
    argv = _exec_start("meca-ground.service")
    record = argv[argv.index("--record") + 1]
    assert record == "/var/lib/meca/flights"
    writable = unit["Service"]["ReadWritePaths"].split()
    assert any(record == w or record.startswith(w.rstrip("/") + "/") for w in writable), writable


def test_systemd_analyze_verify_accepts_the_units(tmp_path):
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    # verify checks that ExecStart's program exists: point the copies at this checkout's meca.
    exe = Path(sys.executable).with_name("meca")
    if not exe.is_file():
        pytest.skip(f"{exe}: no meca executable next to the interpreter")
    for name in NAMES:
        text = (UNITS / name).read_text(encoding="utf-8")
        assert "ExecStart=/usr/local/bin/meca " in text, name
        (tmp_path / name).write_text(text.replace("/usr/local/bin/meca ", f"{exe} "), encoding="utf-8")
    result = subprocess.run(
        [analyze, "verify", *(str(tmp_path / n) for n in NAMES)], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stdout + result.stderr
