"""The model check before a mission is armed: every live robot must run the mission's model.

The expected sha256 is the mission's `model` file's (`expected_model`): the file's own when the console has
it, else the one its manifest (manifest.yaml beside it) lists for that file. Each robot's model is the
`model_sha256` of its newest authenticated status (`ModelRoster`). `refusal` names every live robot that
runs another model or has not said which; when the console knows no expected sha256 it still refuses a
fleet whose robots report more than one model.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ground.roster import RobotHealth, Roster
from onboard.protocol import RobotStatus

if TYPE_CHECKING:
    from onboard.config import MissionConfig


@dataclass(frozen=True)
class ExpectedModel:
    name: str  # the mission's model file name
    sha256: str | None  # None: neither the file nor a manifest entry of it is on this console


def expected_model(mission: MissionConfig) -> ExpectedModel:
    """The sha256 the mission's model has (module docstring). ModelError for a manifest it cannot read."""
    from onboard.model import file_sha256, load_manifest

    path: Path = mission.model
    if path.is_file():
        return ExpectedModel(path.name, file_sha256(path))
    manifest = path.parent / "manifest.yaml"
    if manifest.is_file():
        for entry in load_manifest(manifest):
            if (manifest.parent / entry["file"]).resolve() == path.resolve():
                return ExpectedModel(path.name, entry["sha256"].lower())
    return ExpectedModel(path.name, None)


class ModelRoster(Roster):
    """A roster that also keeps each robot's newest reported model sha256 ("" for none)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.models: dict[str, str] = {}

    def status(self, msg: RobotStatus, recv_ns: int | None = None) -> None:
        super().status(msg, recv_ns)
        if msg.robot_id in self.robot_ids:
            self.models[msg.robot_id] = msg.model_sha256

    def reported(self, snapshot: Mapping[str, RobotHealth]) -> bool:
        """Every robot that is not lost has said which model it runs."""
        return all(r in self.models for r, h in snapshot.items() if h.health != "lost")


def _short(sha: str) -> str:
    return f"{sha[:12]}..." if sha else "no model"


def refusal(models: Mapping[str, str], snapshot: Mapping[str, RobotHealth], expected: ExpectedModel) -> str:
    """The empty string when every robot that is not lost runs the expected model, else one line naming
    those that do not, in fleet order (a robot with no status yet counts as one that does not)."""
    live = [r for r, h in snapshot.items() if h.health != "lost"]
    silent = [r for r in live if r not in models]
    if expected.sha256 is not None:
        named = [r for r in live if r in silent or models[r] != expected.sha256]
        if not named:
            return ""
        why = [
            f"{r} reported no model yet" if r in silent else f"{r} runs {_short(models[r])}" for r in named
        ]
        return (
            f"robots {', '.join(named)} do not run the mission's model {expected.name} "
            f"(sha256 {_short(expected.sha256)}): {'; '.join(why)}"
        )
    by_sha: dict[str, list[str]] = {}
    for r in live:
        if r in models:
            by_sha.setdefault(models[r], []).append(r)
    if len(by_sha) <= 1 and not silent:
        return ""
    groups = [f"{', '.join(rs)} {'runs' if len(rs) == 1 else 'run'} {_short(s)}" for s, rs in by_sha.items()]
    groups += [f"{r} reported no model yet" for r in silent]
    return (
        f"the robots run different models ({'; '.join(groups)}) and the mission's model {expected.name} is "
        "not on this console to say which is right"
    )
