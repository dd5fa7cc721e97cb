"""The run's clock from the environment (`onboard.clock.clock_from_env`): a bad MECA_TIME_SCALE or
MECA_EPOCH_NS is refused in one line with exit 2, before anything starts."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from onboard.clock import RealClock, ScaledClock, clock_from_env
from onboard.errors import ConfigError
from tests.cli import ROOT


@pytest.mark.parametrize("value", ["abc", "0", "-1", "nan", "1e9"])
def test_a_bad_time_scale_in_the_environment_is_a_config_error(monkeypatch, value):
    monkeypatch.setenv("MECA_TIME_SCALE", value)
    with pytest.raises(ConfigError, match="MECA_TIME_SCALE|time scale"):
        clock_from_env()


def test_a_good_time_scale_and_epoch_make_the_clock(monkeypatch):
    monkeypatch.setenv("MECA_TIME_SCALE", "0.5")
    monkeypatch.setenv("MECA_EPOCH_NS", "1000")
    clock = clock_from_env()
    assert isinstance(clock, ScaledClock) and clock.scale == 0.5 and clock.epoch_ns == 1000
    monkeypatch.setenv("MECA_TIME_SCALE", "1")
    assert isinstance(clock_from_env(), RealClock)
    monkeypatch.setenv("MECA_TIME_SCALE", "2")
    monkeypatch.setenv("MECA_EPOCH_NS", "soon")
    with pytest.raises(ConfigError, match="MECA_EPOCH_NS"):
        clock_from_env()


def test_a_command_with_a_bad_time_scale_exits_2_in_one_line():
    env = dict(os.environ, MECA_TIME_SCALE="abc", PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "mission", "status", "--gather", "0.1"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().splitlines() == [
        "meca: error: MECA_TIME_SCALE: expected a number in (0, 1e4), got 'abc'"
    ]
