"""Running `meca` as a user does in tests: a real subprocess of this interpreter, from any folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def meca(*args: str, cwd: Path = ROOT, env_key: str | None = None) -> subprocess.CompletedProcess[str]:
    """`meca ARGS` run in `cwd` with the checkout importable; MECA_FLEET_KEY is env_key (unset when None)."""
    env = {k: v for k, v in os.environ.items() if k != "MECA_FLEET_KEY"}
    if env_key is not None:
        env["MECA_FLEET_KEY"] = env_key
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return subprocess.run(
        [sys.executable, "-m", "onboard", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=60
    )
