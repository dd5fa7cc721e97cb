"""`meca init DIR` writes a lab's config folder from the shipped templates, and commands run from any folder."""

from __future__ import annotations

import fnmatch
import hashlib
import json
import subprocess
from pathlib import Path

import pytest

from onboard.init_lab import KEY_FILE, lab_files
from tests.cli import meca as _meca

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = ROOT / "onboard" / "templates"
DEPLOY = ROOT / "deploy"
KEY_HEX = "3c" * 32


def _one_line_error(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def _templates() -> set[str]:
    return {p.relative_to(TEMPLATES).as_posix() for p in TEMPLATES.rglob("*") if p.is_file()}


def test_the_templates_are_the_deploy_files():
    # Copies rather than a build step: a wheel has no deploy/ folder, and this test keeps them equal.
    zenoh = {f"zenoh/{p.name}" for p in (DEPLOY / "zenoh").glob("*.json5")}
    assert _templates() == {"fleet.yaml", "fleet-lab.yaml", "mission.yaml", "faults/mixed.yaml", *zenoh}
    for name in sorted(_templates()):
        assert (TEMPLATES / name).read_bytes() == (DEPLOY / name).read_bytes(), (
            f"onboard/templates/{name} differs from deploy/{name}: copy deploy/{name} over it"
        )


def test_pyproject_ships_every_template_as_package_data():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    globs = pyproject["tool"]["setuptools"]["package-data"]["onboard"]
    for name in _templates():
        assert any(fnmatch.fnmatch(f"templates/{name}", g) for g in globs), name


def test_init_writes_the_lab_folder_with_no_key(tmp_path):
    lab = tmp_path / "lab"
    result = _meca("init", str(lab), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    written = {p.relative_to(lab).as_posix() for p in lab.rglob("*") if p.is_file()}
    assert written == set(lab_files(lab)) == {*_templates(), "keys/README", "models/README"}
    assert f"wrote {len(written)} files to {lab}:" in result.stdout
    assert not (lab / KEY_FILE).exists() and not list((lab / "keys").glob("*.key"))
    fleet = (lab / "fleet.yaml").read_text(encoding="utf-8")
    assert f"  key_file: {KEY_FILE}\n" in fleet and "dev.key" not in fleet
    readme = (lab / "keys" / "README").read_text(encoding="utf-8")
    assert "meca keys new" in readme and str(lab / KEY_FILE) in readme
    for name in ("mission.yaml", "zenoh/peer-loopback.json5", "zenoh/client-robot.json5"):
        assert (lab / name).read_bytes() == (DEPLOY / name).read_bytes()
    # comments that name the repository's deploy/zenoh/ folder name the lab's zenoh/ folder
    for name in ("fleet-lab.yaml", "zenoh/router-ground.json5", "zenoh/router-ground-tls.json5"):
        text = (lab / name).read_text(encoding="utf-8")
        assert "deploy/" not in text and "zenohd -c zenoh/router-ground" in text, name


def test_the_lab_folder_passes_config_check_run_from_another_folder(tmp_path):
    lab, elsewhere = tmp_path / "lab", tmp_path / "elsewhere"
    elsewhere.mkdir()
    assert _meca("init", str(lab), cwd=tmp_path).returncode == 0
    for fleet in ("fleet.yaml", "fleet-lab.yaml"):
        result = _meca(
            "config", "check", "--fleet", str(lab / fleet), "--mission", str(lab / "mission.yaml"), "--json",
            cwd=elsewhere, env_key=KEY_HEX,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout)
        for path in report["checks"]["zenoh_configs"]:  # resolved inside the lab folder, not the cwd
            assert Path(path).parent == lab / "zenoh", path
        assert report["mission"]["model"] == str(lab / "models" / "meca_rg.onnx")
        assert report["derived"]["model_exists"] is False
        assert report["checks"]["fleet_key"]["source"] == "env MECA_FLEET_KEY"
    assert json.loads(result.stdout)["fleet"]["auth"]["key_file"] is None  # fleet-lab.yaml: env only


def test_the_key_made_with_keys_new_where_the_lab_folder_names_it_passes_config_check(tmp_path):
    lab = tmp_path / "lab"
    assert _meca("init", str(lab), cwd=tmp_path).returncode == 0
    yaml = pytest.importorskip("yaml")
    named = yaml.safe_load((lab / "fleet.yaml").read_text(encoding="utf-8"))["auth"]["key_file"]
    key = lab / named  # relative to the lab folder, as config check resolves it
    made = _meca("keys", "new", str(key), cwd=tmp_path)
    assert made.returncode == 0, made.stderr
    assert key.stat().st_mode & 0o777 == 0o600
    result = _meca(
        "config", "check", "--fleet", str(lab / "fleet.yaml"), "--mission", str(lab / "mission.yaml"), "--json",
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    checked = report["checks"]["fleet_key"]
    assert checked["source"].startswith("file ") and (tmp_path / checked["source"][5:]).resolve() == key
    hex_lines = [ln for ln in key.read_text(encoding="utf-8").splitlines() if not ln.startswith("#")]
    made_key = bytes.fromhex("".join(hex_lines).strip())
    assert f"sha256 {checked['sha256_prefix']}" in made.stdout  # the key keys new made is the one checked
    assert checked["bytes"] == 32 and hashlib.sha256(made_key).hexdigest().startswith(
        checked["sha256_prefix"]
    )


def test_without_a_key_config_check_names_the_key_file_to_make(tmp_path):
    lab = tmp_path / "lab"
    assert _meca("init", str(lab), cwd=tmp_path).returncode == 0
    line = _one_line_error(
        _meca("config", "check", "--fleet", str(lab / "fleet.yaml"), "--mission", str(lab / "mission.yaml"),
              cwd=tmp_path)
    )  # fmt: skip
    assert line.startswith(f"meca: error: {lab / 'fleet.yaml'}: auth.key_file: cannot read {lab / KEY_FILE}")


def test_init_refuses_to_overwrite_unless_forced(tmp_path):
    lab = tmp_path / "lab"
    assert _meca("init", str(lab), cwd=tmp_path).returncode == 0
    mission = lab / "mission.yaml"
    mission.write_text("# edited by the lab\n", encoding="utf-8")
    line = _one_line_error(_meca("init", str(lab), cwd=tmp_path))
    n = len(lab_files(lab))
    assert line == (
        f"meca: error: {lab / 'fleet.yaml'}: exists (and {n - 1} more of the files it writes); "
        "give --force to overwrite"
    )
    assert mission.read_text(encoding="utf-8") == "# edited by the lab\n"
    assert _meca("init", str(lab), "--force", cwd=tmp_path).returncode == 0
    assert mission.read_bytes() == (DEPLOY / "mission.yaml").read_bytes()


def test_init_refuses_a_single_existing_file_and_writes_nothing(tmp_path):
    lab = tmp_path / "lab"
    (lab / "zenoh").mkdir(parents=True)
    (lab / "zenoh" / "router-ground.json5").write_text("{}\n", encoding="utf-8")
    line = _one_line_error(_meca("init", str(lab), cwd=tmp_path))
    assert line == f"meca: error: {lab / 'zenoh' / 'router-ground.json5'}: exists; give --force to overwrite"
    assert [p.name for p in lab.rglob("*") if p.is_file()] == ["router-ground.json5"]


def test_init_into_a_file_is_an_error(tmp_path):
    target = tmp_path / "lab"
    target.write_text("", encoding="utf-8")
    assert _one_line_error(_meca("init", str(target), cwd=tmp_path)) == (
        f"meca: error: {target}: exists and is not a folder"
    )


def test_a_missing_default_config_names_the_path_and_the_ways_out(tmp_path):
    line = _one_line_error(_meca("config", "check", cwd=tmp_path))
    assert line == (
        "meca: error: deploy/fleet.yaml: file not found "
        "(pass --fleet PATH, or write a lab's config folder with `meca init DIR`)"
    )
    assert _meca("init", "lab", cwd=tmp_path).returncode == 0
    line = _one_line_error(
        _meca("config", "check", "--fleet", "lab/fleet.yaml", cwd=tmp_path, env_key=KEY_HEX)
    )
    assert line == (
        "meca: error: deploy/mission.yaml: file not found "
        "(pass --mission PATH, or write a lab's config folder with `meca init DIR`)"
    )
