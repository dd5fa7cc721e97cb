"""Fixtures of the ground tests: a zenoh hub per test, and flight logs recorded once by real HIL missions
(`meca hil`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, run_hil
from tests.ground.helpers import Hub

MODEL = REPO_ROOT / "deploy" / "models" / "meca_rg.onnx"
HIL_MISSIONS = 3
ESTOP_MISSION = 2  # the last mission is e-stopped 0.3 s after it starts


@dataclass(frozen=True)
class HilFlights:
    """What `meca hil --json` reported (its live verdicts come from its own zenoh observer) and the files."""

    summary: dict
    mission_file: Path
    folder: Path

    @property
    def missions(self) -> list[dict]:
        return self.summary["per_mission"]

    @property
    def mcaps(self) -> list[Path]:
        return [Path(m["mcap"]) for m in self.missions]


@pytest.fixture(scope="session")
def hil_flights(tmp_path_factory) -> HilFlights:
    """Three HIL missions (router, pymunk plant, ground station and 6 agents as processes) recorded into MCAP
    files, about 25 s. The arena is 1.4 x 1.4 m and the collision shield is off, so robots, targets and
    obstacles crowd and touch (contacts the plant reports); the third mission gets a signed e-stop 0.3 s after
    it starts."""
    if not MODEL.exists():
        pytest.skip("no shipped model in deploy/models yet")
    folder = tmp_path_factory.mktemp("hil-review")
    text = (REPO_ROOT / "deploy" / "mission.yaml").read_text()
    text = text.replace("model: models/meca_rg.onnx", f"model: {MODEL}")
    text = text.replace("x_m: [-1.5, 1.5]", "x_m: [-0.7, 0.7]").replace(
        "y_m: [-1.5, 1.5]", "y_m: [-0.7, 0.7]"
    )
    # Shield off: with it, robots keep clear of each other and of obstacles, and the review's contact
    # reporting needs recordings with contacts.
    text = text.replace("collision_shield: true", "collision_shield: false")
    assert "x_m: [-0.7, 0.7]" in text and str(MODEL) in text and "collision_shield: false" in text, (
        "deploy/mission.yaml changed: update the fixture"
    )
    mission = folder / "crowded-mission.yaml"
    mission.write_text(text)
    faults = folder / "estop.yaml"  # early, so that the mission cannot succeed before the e-stop
    faults.write_text(f"faults:\n  - {{at_s: 0.3, kind: estop}}\nmissions: [{ESTOP_MISSION}]\n")
    summary = run_hil(
        folder / "run",
        *("--missions", str(HIL_MISSIONS), "--seed", "2", "--mission", str(mission), "--faults", str(faults)),
    )
    assert len(summary["per_mission"]) == HIL_MISSIONS and all(m["mcap"] for m in summary["per_mission"])
    return HilFlights(summary, mission, folder)


@pytest.fixture
def hub() -> Iterator[Hub]:
    """A zenoh router on a free 127.0.0.1 port (`helpers.Hub`) for one test, closed at teardown."""
    h = Hub()
    yield h
    h.close()
