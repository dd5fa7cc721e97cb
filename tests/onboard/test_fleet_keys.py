"""`meca keys new`: a fresh fleet key with mode 0600 that the fleet file can name, never over an existing file
unless --force."""

from __future__ import annotations

import stat

from tests.cli import ROOT, meca


def test_a_new_key_is_private_random_and_read_by_the_fleet(tmp_path):
    path = tmp_path / "keys" / "fleet.key"
    out = meca("keys", "new", str(path), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and "mode 0600" in out.stdout
    other = tmp_path / "other.key"
    assert meca("keys", "new", str(other), cwd=tmp_path).returncode == 0
    assert path.read_text() != other.read_text()  # random
    fleet = (
        (ROOT / "deploy" / "fleet.yaml").read_text().replace("key_file: keys/dev.key", f"key_file: {path}")
    )
    for name in ("zenoh", "models"):
        (tmp_path / name).symlink_to(ROOT / "deploy" / name)
    (tmp_path / "fleet.yaml").write_text(fleet)
    check = meca(
        "config", "check", "--fleet", str(tmp_path / "fleet.yaml"), "--mission", "deploy/mission.yaml"
    )
    assert check.returncode == 0, check.stderr
    assert "32 bytes" in check.stdout and "WARNING: the public demo key" not in check.stdout


def test_an_existing_key_is_kept_unless_force(tmp_path):
    path = tmp_path / "fleet.key"
    path.write_text("# a lab's key\n" + "3c" * 32 + "\n")
    path.chmod(0o644)
    refused = meca("keys", "new", str(path), cwd=tmp_path)
    assert refused.returncode == 2 and "exists; give --force" in refused.stderr, refused.stderr
    assert "3c" * 32 in path.read_text()
    forced = meca("keys", "new", str(path), "--force", cwd=tmp_path)
    assert forced.returncode == 0, forced.stderr
    assert "3c" * 32 not in path.read_text() and stat.S_IMODE(path.stat().st_mode) == 0o600
