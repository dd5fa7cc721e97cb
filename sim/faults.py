"""The fault plan of a HIL run (`meca hil --faults FILE`): `Fault` (one fault, timed from the start of the
mission), `FaultPlan` (the faults and the missions that get them) and `load_faults`, which reads and checks
the YAML file. It holds plain data and its validation only; the orchestrator that applies the faults during a
run is `sim.hil`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from onboard.errors import ConfigError

__all__ = ["FAULT_KINDS", "Fault", "FaultPlan", "load_faults"]

FAULT_KINDS = ("dropout", "latency", "noise", "occlude", "kill_agent", "estop", "stray_command")


@dataclass(frozen=True)
class Fault:
    """One fault: `at_s` seconds after the mission starts RUNNING (clock time)."""

    at_s: float
    kind: str
    duration_s: float = 0.0
    value: float | None = None  # dropout [%], latency [ms], noise [mm]
    body: str = ""  # occlude: the mocap body name
    robot: str = ""  # kill_agent: the robot id
    command: str = "estop"  # stray_command: the kind of the unsigned command


@dataclass(frozen=True)
class FaultPlan:
    faults: tuple[Fault, ...] = ()
    missions: tuple[int, ...] | None = None  # mission indices that get the faults (None: every mission)

    def for_mission(self, index: int) -> tuple[Fault, ...]:
        return self.faults if self.missions is None or index in self.missions else ()


def load_faults(path: Path) -> FaultPlan:
    """Fault YAML: `faults: [{at_s, kind, duration_s?, value?, body?, robot?, command?}, ...]`, `missions: [i]`.

    kinds: dropout (mocap dropout burst, value = % of frames, default 100), latency (added mocap latency, value
    ms), noise (mocap noise, value mm), occlude (one body), kill_agent (kill -9 of one agent process), estop
    (an e-stop signed with the fleet key by another sender than the ground station, `hil`, re-sent freshly
    signed every 50 ms for 0.5 s as `meca mission estop` does; sent from this process so that it lands at
    at_s, not after a new process has started), stray_command (an unsigned mission command from another
    process: the agents must ignore it).
    """
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: YAML syntax error: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict) or set(data) - {"faults", "missions"}:
        raise ConfigError(f"{path}: expected the keys faults and missions only")
    faults = []
    known = {f for f in Fault.__dataclass_fields__}
    for i, raw in enumerate(data.get("faults") or []):
        where = f"{path}: faults[{i}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: expected a mapping")
        unknown = set(raw) - known
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}: unknown key")
        if raw.get("kind") not in FAULT_KINDS:
            raise ConfigError(
                f"{where}.kind: expected one of {', '.join(FAULT_KINDS)}, got {raw.get('kind')!r}"
            )
        at = raw.get("at_s")
        if not isinstance(at, (int, float)) or isinstance(at, bool) or at < 0:
            raise ConfigError(f"{where}.at_s: expected a number >= 0, got {at!r}")
        try:
            faults.append(Fault(**{**raw, "at_s": float(at)}))
        except TypeError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    missions = data.get("missions")
    if missions is not None and not (
        isinstance(missions, list) and all(isinstance(m, int) for m in missions)
    ):
        raise ConfigError(f"{path}: missions: expected a list of mission indices")
    return FaultPlan(
        tuple(sorted(faults, key=lambda f: f.at_s)), None if missions is None else tuple(missions)
    )
