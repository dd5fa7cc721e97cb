"""`meca models switch`: one signed switch order to the fleet, then the robots' statuses until they report it.

The order goes out once (reliable), when the switch topic has a subscriber and every robot it is for has
been heard, or after GATHER_S. An entry that is not signed with the fleet key is refused here, before
anything is sent: every agent would refuse it. Only statuses with a valid MAC under their robot's key count
(ground.station.status_verifier), so a forged status cannot report a switch that did not happen.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from ground.arm_check import ModelRoster
from ground.roster import FleetWatch
from ground.station import status_verifier
from onboard.clock import clock_from_env
from onboard.errors import ConfigError
from onboard.messages import AuthError, ModelEntry, WireError
from onboard.model import load_manifest
from onboard.model_auth import SwitchSigner, check_entry, entry_of, model_switch

if TYPE_CHECKING:
    from onboard.config import FleetConfig
    from onboard.zsession import ZenohSession

GATHER_S = 1.0  # listen this long for the fleet before sending to whoever is there [s]


def find_entry(manifest: Path, model: str, key: bytes) -> ModelEntry:
    """The signed entry of `manifest` named `model` (or with that sha256); ConfigError naming why not."""
    entries = load_manifest(manifest)
    for raw in entries:
        if raw["name"] == model or raw["sha256"].lower() == model.lower():
            try:
                entry = entry_of(raw)
                check_entry(entry, key)
            except AuthError as exc:
                raise ConfigError(f"{manifest}: {exc}; agents refuse it") from None
            except WireError as exc:
                raise ConfigError(f"{manifest}: model {model!r}: {exc}") from None
            return entry
    names = ", ".join(e["name"] for e in entries) or "none"
    raise ConfigError(f"{manifest}: no model named {model!r} (entries: {names})")


def switch_fleet(
    zs: ZenohSession,
    fleet: FleetConfig,
    key: bytes,
    manifest: Path,
    model: str,
    robots: tuple[str, ...] = (),
    timeout_s: float = 20.0,
) -> tuple[int, list[str]]:
    """Switch `robots` (empty: every enabled robot) to `model` of `manifest`; (exit code, report lines)."""
    import zenoh

    entry = find_entry(manifest, model, key)
    what = f"{entry.name} (sha256 {entry.sha256[:12]}...)"
    clock = clock_from_env()
    ids = tuple(r.id for r in fleet.enabled_robots)
    targets = robots or ids
    roster = ModelRoster(ids, clock)
    session = zs.session
    watch = FleetWatch(session, fleet.fleet, roster, clock, verifier=status_verifier(fleet, key, clock))
    pub = session.declare_publisher(
        model_switch(fleet.fleet),
        reliability=zenoh.Reliability.RELIABLE,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    signer = SwitchSigner(key, fleet.fleet, sender=f"cli-{os.getpid()}", clock=clock.now_ns)
    t0 = clock.now_ns()
    sent = False
    wake = threading.Event()
    try:
        while not zs.stop.is_set():
            elapsed_s = (clock.now_ns() - t0) * 1e-9
            watch.pump()
            snap = roster.snapshot()
            heard = all(snap[r].health != "lost" for r in targets)
            if not sent and pub.matching_status.matching and (heard or elapsed_s >= GATHER_S):
                pub.put(signer.sign(entry.name, entry.sha256, tuple(robots)))
                sent = True
            live = [r for r in targets if snap[r].health != "lost"]
            if (
                sent
                and (heard or elapsed_s >= GATHER_S)
                and all(roster.models.get(r) == entry.sha256 for r in live)
            ):
                break
            if elapsed_s >= timeout_s or (not sent and elapsed_s >= GATHER_S):
                break
            clock.wait(wake, 0.02)
        snap = roster.snapshot()
    finally:
        watch.close()
        pub.undeclare()
    if not sent:
        return 1, [f"switch: not sent (nothing subscribes to {model_switch(fleet.fleet)})"]
    lines, failed = [], False
    for r in targets:
        h, got = snap[r], roster.models.get(r)
        if h.health == "lost":
            failed = True
            lines.append(f"switch: robot {r} is LOST ({h.reason}): not switched")
        elif got != entry.sha256:
            failed = True
            now = "no status" if got is None else f"model {got[:12]}..."
            lines.append(f"switch: robot {r} reports {now}, not {what} (its log says why)")
    if roster.counters.unauthenticated:
        lines.append(f"switch: ignored {roster.counters.unauthenticated} statuses that failed authentication")
    if not failed:
        lines.append(f"switch: {', '.join(targets)} run {what}")
    return (1 if failed else 0), lines
