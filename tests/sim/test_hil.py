"""End-to-end HIL runs (router, plant, ground station and agents as processes over zenoh) and their clean-up."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard.model import file_sha256
from tests.conftest import run_hil

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "deploy" / "models" / "meca_rg.onnx"
pytestmark = [
    pytest.mark.hil,
    pytest.mark.slow,
    pytest.mark.skipif(not MODEL.exists(), reason="no shipped model in deploy/models yet"),
]


def _processes(tmp_path: Path) -> dict[int, str]:
    """pid -> command line of the processes whose arguments name tmp_path (the run's children)."""
    ps = subprocess.run(
        ["ps", "-ww", "-eo", "pid=,args="], capture_output=True, text=True
    ).stdout  # -ww: untruncated
    out = {}
    for line in ps.splitlines():
        pid, _, args = line.strip().partition(" ")
        if str(tmp_path) in args and int(pid) != os.getpid():  # (tmp_path itself contains "pytest")
            out[int(pid)] = args
    return out


def _leftovers(tmp_path: Path) -> list[str]:
    deadline = time.monotonic() + 3.0  # a child killed a moment ago may still be on its way out
    while (left := list(_processes(tmp_path).values())) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def _start_hil(tmp_path: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "onboard", "hil", "--out", str(tmp_path), "--json", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_child(proc: subprocess.Popen, tmp_path: Path, needle: str, timeout_s: float = 90.0) -> int:
    """The pid of the run's child whose command line holds `needle`, once it exists."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        for pid, args in _processes(tmp_path).items():
            if needle in args and pid != proc.pid:
                return pid
        time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"no child with {needle!r} appeared: {proc.communicate()[1][-2000:]}")


def test_missions_run_record_and_clean_up(tmp_path):
    s = run_hil(tmp_path, "--missions", "2", "--seed", "3")
    assert s["missions"] == 2 and 0.0 <= s["success_rate"] <= 1.0
    assert s["model_sha256"] == file_sha256(MODEL) and s["errors"] == []
    assert s["success_rate_strict"] <= s["success_rate"]
    assert s["latency_ms_p99"] is not None and s["latency_ms_p99"] < 100
    for m in s["per_mission"]:
        assert m["state"] in ("SUCCEEDED", "TIMED_OUT", "ABORTED")
        assert m["mcap"] and Path(m["mcap"]).stat().st_size > 10_000
    assert not _leftovers(tmp_path), "child processes outlived meca hil"


def test_agents_that_cannot_load_the_model_fail_the_run_in_one_line_and_leave_no_process(tmp_path):
    missing = tmp_path / "missing.onnx"
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "hil", "--out", str(tmp_path), "--json", "--model", str(missing)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr[-3000:]
    assert out.stdout == ""
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("meca: error: agent-r") and "exited with code 2" in last, out.stderr[-3000:]
    assert "no such model file" in last and str(missing) in last  # the agent's own one-line reason
    assert not _leftovers(tmp_path), "child processes outlived meca hil"


def test_a_plant_that_dies_mid_mission_ends_the_run_with_its_error_and_no_process_left(tmp_path):
    proc = _start_hil(tmp_path, "--missions", "2")
    _wait_for_child(proc, tmp_path, " ground ")  # the first mission is under way
    plant = _wait_for_child(proc, tmp_path, " sim plant ")
    os.kill(plant, signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err[-3000:]
    assert "meca: error: plant was killed by signal 9" in err.strip().splitlines()[-1], err[-3000:]
    assert not _leftovers(tmp_path), "child processes outlived meca hil"


def test_sigterm_to_meca_hil_ends_every_child(tmp_path):
    proc = _start_hil(tmp_path, "--missions", "2")
    _wait_for_child(proc, tmp_path, " ground ")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-3000:]  # the CLI's code for an interrupted command
    assert not _leftovers(tmp_path), "child processes outlived meca hil"


def test_meca_hil_exits_1_below_min_success_and_refuses_a_bad_bound_before_starting(tmp_path):
    estop = REPO / "deploy" / "faults" / "estop.yaml"  # the e-stop aborts the mission: success 0%
    args = ["--missions", "1", "--seed", "3", "--faults", str(estop)]
    proc = _start_hil(tmp_path / "run", *args, "--min-success", "0.5")
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 1, err[-3000:]
    assert json.loads(out)["success_rate"] == 0.0  # the summary is still printed
    assert err.strip().splitlines()[-1] == "meca hil: success 0.0% is below --min-success 50%"
    assert not _leftovers(tmp_path / "run"), "child processes outlived meca hil"
    for bad in ("nan", "-0.1", "1.5", "x"):
        refused = subprocess.run(
            [sys.executable, "-m", "onboard", "hil", "--out", str(tmp_path / bad), "--min-success", bad],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert refused.returncode == 2 and "--min-success" in refused.stderr, refused.stderr
        assert not (tmp_path / bad).exists()  # refused before anything was created
