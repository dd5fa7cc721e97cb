"""Small zenoh programs that tests/sim/test_multihost_netns.py runs inside its network namespaces.

python -m tests.sim.netns_probe watch  --zenoh CFG --fleet FLEET.yaml
    A ground-side observer (the ground certificate): every 0.1 s one JSON line with the monotonic time,
    the roster's view of every robot (ground.roster: health, token, state, statuses), the station's mission
    state, each robot's command age at the plant (from the plant's truth) and what arrived of the probes
    below (mission commands signed by the sender "forger", puts on meca/<fleet>/robot/<id>/probe).
python -m tests.sim.netns_probe forge  --zenoh CFG --fleet FLEET.yaml --robot ID --seconds S
    A robot's certificate publishing authentic (fleet-key signed) e-stops on the mission topic, which its
    access rules deny, and, as the control on the same link, puts on its own robot/ID/probe key; then
    one JSON line of what it sent.
python -m tests.sim.netns_probe nocert --zenoh CFG --fleet FLEET.yaml
    A TLS client without a certificate: one JSON line saying whether the router let its session open, and
    if it did, what it sent (e-stops, as forge does).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

FORGER = "forger"  # the sender name of the forged mission commands


def _session(cfg: str):
    from onboard.zsession import ZenohSession, load_config

    return ZenohSession(load_config(cfg), handle_signals=False)


def _send_estops(session, fleet, key: bytes, seconds: float, probe_key: str | None) -> int:
    from onboard import keys
    from onboard.auth import MissionSigner

    signer = MissionSigner(key, fleet.fleet, sender=FORGER)
    sent = 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        session.put(keys.mission(fleet.fleet), signer.sign("estop", "forged"))
        if probe_key is not None:
            session.put(probe_key, b"probe")
        sent += 1
        time.sleep(0.05)
    return sent


def watch(args: argparse.Namespace, fleet) -> int:
    from ground.roster import FleetWatch, Roster
    from onboard import keys
    from onboard.clock import RealClock

    zs = _session(args.zenoh)
    ids = tuple(r.id for r in fleet.enabled_robots)
    roster = Roster(ids, RealClock())
    fw = FleetWatch(zs.session, fleet.fleet, roster, RealClock(), mission_state=True)
    lock = threading.Lock()
    seen = {"forged": 0, "probe": 0, "cmd_age_s": {}}

    def on_mission(sample) -> None:
        if FORGER.encode() in sample.payload.to_bytes():
            with lock:
                seen["forged"] += 1

    def on_probe(sample) -> None:
        with lock:
            seen["probe"] += 1

    def on_truth(sample) -> None:
        truth = json.loads(sample.payload.to_bytes())
        with lock:
            seen["cmd_age_s"] = {r: v.get("cmd_age_s") for r, v in truth.get("robots", {}).items()}

    subs = [
        zs.session.declare_subscriber(keys.mission(fleet.fleet), on_mission),
        zs.session.declare_subscriber(f"{keys.ROOT}/{fleet.fleet}/robot/*/probe", on_probe),
        zs.session.declare_subscriber(keys.plant_truth(fleet.fleet), on_truth),
    ]
    try:
        while not zs.stop.wait(0.1):
            fw.pump()
            snap = roster.snapshot()
            ms = fw.mission_state
            with lock:
                line = {
                    "t": time.monotonic(),
                    "robots": {
                        r: {"health": h.health, "token": h.token, "state": h.state, "statuses": h.statuses}
                        for r, h in snap.items()
                    },
                    "mission": None if ms is None else ms.state,
                    "mission_id": None if ms is None else ms.mission_id,
                    "cmd_age_s": dict(seen["cmd_age_s"]),
                    "forged": seen["forged"],
                    "probe": seen["probe"],
                }
            print(json.dumps(line), flush=True)
    finally:
        for s in subs:
            s.undeclare()
        fw.close()
        zs.close()
    return 0


def forge(args: argparse.Namespace, fleet) -> int:
    from onboard import keys
    from onboard.config import fleet_key

    zs = _session(args.zenoh)
    try:
        probe = f"{keys.ROOT}/{fleet.fleet}/robot/{args.robot}/probe"
        sent = _send_estops(zs.session, fleet, fleet_key(fleet, allow_dev=True), args.seconds, probe)
    finally:
        zs.close()
    print(json.dumps({"sent": sent}), flush=True)
    return 0


def nocert(args: argparse.Namespace, fleet) -> int:
    import zenoh

    from onboard.config import fleet_key
    from onboard.errors import ConfigError

    try:
        zs = _session(args.zenoh)
    except (zenoh.ZError, ConfigError) as exc:  # ZenohSession says why the session did not open
        print(json.dumps({"opened": False, "error": str(exc)[:300]}), flush=True)
        return 0
    try:
        routers = [str(z) for z in zs.session.info.routers_zid()]
        sent = _send_estops(zs.session, fleet, fleet_key(fleet, allow_dev=True), 1.0, None)
    finally:
        zs.close()
    print(json.dumps({"opened": True, "routers": routers, "sent": sent}), flush=True)
    return 0


def main(argv: list[str]) -> int:
    from onboard.config import load_fleet

    p = argparse.ArgumentParser(prog="python -m tests.sim.netns_probe")
    p.add_argument("mode", choices=("watch", "forge", "nocert"))
    p.add_argument("--zenoh", required=True)
    p.add_argument("--fleet", required=True)
    p.add_argument("--robot", default="r1")
    p.add_argument("--seconds", type=float, default=2.0)
    args = p.parse_args(argv)
    fleet = load_fleet(args.fleet)
    return {"watch": watch, "forge": forge, "nocert": nocert}[args.mode](args, fleet)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
