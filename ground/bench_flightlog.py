"""The flight-log benchmarks (`meca bench review`, `meca bench recorder`) and the synthetic flight they review.

`synthesize_flight` writes a long flight log the way the recorder lays one out; `bench_review` times the review
of it (in this process and as a fresh `meca log review` process), `bench_recorder` the recorder's writer thread
and its zenoh path on a fleet's traffic mix.
"""

from __future__ import annotations

import itertools
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.flightlog.flight import read_flight
from ground.flightlog.report import format_report
from ground.flightlog.review import review
from ground.recorder import SCENE_TOPIC, FlightRecorder, RecorderError, software_metadata
from onboard import keys, protocol, spec

# --- Review: a synthesized long flight ---------------------------------------------------------------------


@dataclass(frozen=True)
class _BenchMission:
    """The three fields of a MissionConfig that ground.mission.SuccessJudge reads."""

    target_ids: tuple[str, ...]
    rho_m: float
    d_thred_m: float


def synthesize_flight(
    path: str | os.PathLike[str],
    minutes: float = 10.0,
    robots: int = 10,
    targets: int = 2,
    rate_hz: float = 100.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Write a flight log with the recorder's channel layout and metadata (`ground.recorder`): mocap frames at
    rate_hz (robots, targets, 2 obstacles), a status per robot at 5 Hz, commands at 10 Hz, signed mission
    start and heartbeats, MissionState at 10 Hz whose flags come from the live judge (`SuccessJudge` on the
    newest frame once per policy period), /scene at 10 Hz and /log events. The robots circle their targets,
    moving in from 1 m, with one robot of the first group kept outside rho + D_thred until the last tenth of
    the flight; it also holds one contact, one HOLD episode of one robot, dropped frames and a lost body.
    Returns {"messages", "frames", "live_state", ...}."""
    from mcap.writer import CompressionType, Writer

    from ground import foxglove
    from ground.mission import SuccessJudge

    rng = np.random.default_rng(seed)
    fleet = "bench"
    rho, d_thred = spec.RHO_M, spec.D_THRED_M
    n, k = int(robots), int(targets)
    rid = [f"r{i + 1}" for i in range(n)]
    tid = [f"t{j + 1}" for j in range(k)]
    oid, o_pos = ["o1", "o2"], np.array([[0.0, 1.1], [0.0, -1.1]])
    duration = minutes * 60.0
    f = int(duration * rate_hz)
    t = np.arange(f) / rate_hz  # [s]
    t0 = 1_700_000_000_000_000_000
    t_ns = t0 + np.round(t * 1e9).astype(np.int64)
    ang0 = 2.0 * np.pi * np.arange(k) / k
    centre = 0.8 * np.stack([np.cos(ang0), np.sin(ang0)], axis=1)
    phase = rng.uniform(0, 2 * np.pi, (k, 2))
    tp = centre[None] + 0.15 * np.stack(
        [np.sin(0.05 * t[:, None] + phase[:, 0]), np.sin(0.037 * t[:, None] + phase[:, 1])], axis=2
    )  # (F, K, 2)
    grp = np.arange(n) % k
    slot = np.arange(n) // k
    size = np.bincount(grp, minlength=k)
    wobble = 0.03 * (1 + np.sin(2 * np.pi * t[:, None] / 37.0 + np.arange(n)))
    radius = rho + 0.3 * np.exp(-t[:, None] / 8.0) + wobble
    radius[: int(0.9 * f), 0] = rho + d_thred + 0.07  # robot r1 stays out: no success until the end
    theta = 2 * np.pi * slot / size[grp] + 0.25 * t[:, None] + 0.05 * np.sin(0.3 * t[:, None] + np.arange(n))
    rp = tp[:, grp] + radius[..., None] * np.stack([np.cos(theta), np.sin(theta)], axis=2)
    rp += rng.normal(0.0, 0.001, rp.shape)
    if n >= 2:  # a contact: r2 touches r1 for 0.3 s at 40% of the flight
        a = int(0.4 * f)
        rp[a : a + int(0.3 * rate_hz), 1] = rp[a : a + int(0.3 * rate_hz), 0] + [0.095, 0.0]
    valid = np.ones((f, n), dtype=bool)
    lost = min(3, n - 1)
    for start in np.arange(min(30.0, duration / 3), duration, 60.0):  # a robot lost for 0.3 s every minute
        s = int(start * rate_hz)
        valid[s : s + int(0.3 * rate_hz), lost] = False
        rp[s : s + int(0.3 * rate_hz), lost] = rp[s - 1, lost]
    keep = rng.random(f) > 0.002  # 0.2% of the frames lost on the way
    vel = np.gradient(rp, 1.0 / rate_hz, axis=0)
    tvel = np.gradient(tp, 1.0 / rate_hz, axis=0)

    def body(i: str, kind: str, p: np.ndarray, v: np.ndarray | None, ok: bool = True) -> dict[str, Any]:
        return {
            "id": i,
            "kind": kind,
            "position_m": [float(p[0]), float(p[1])],
            "valid": ok,
            "velocity_mps": None if v is None else [float(v[0]), float(v[1])],
        }

    def dumps(obj: Any) -> bytes:
        return json.dumps(obj, separators=(",", ":"), sort_keys=True).encode()

    out: list[tuple[int, str, bytes, int]] = []  # (log_ns, topic, payload, publish_ns)
    frames: dict[int, protocol.MocapFrame] = {}
    mocap_key = keys.mocap(fleet)
    for i in np.flatnonzero(keep):
        bodies = [body(rid[j], "robot", rp[i, j], vel[i, j], bool(valid[i, j])) for j in range(n)]
        bodies += [body(tid[j], "target", tp[i, j], tvel[i, j]) for j in range(k)]
        bodies += [body(oid[j], "obstacle", o_pos[j], (0.0, 0.0)) for j in range(2)]
        obj = {
            "bodies": bodies,
            "seq": int(i),
            "source": "bench",
            "t_ns": int(t_ns[i]),
            "v": protocol.PROTOCOL_VERSION,
        }
        out.append((int(t_ns[i]) + 1_500_000, mocap_key, dumps(obj), int(t_ns[i])))
    radii = {**dict.fromkeys(rid, spec.ROBOT_RADIUS_M), **dict.fromkeys(tid, spec.TARGET_RADIUS_M)}
    radii.update(dict.fromkeys(oid, spec.OBSTACLE_RADIUS_M))

    def frame_at(i: int) -> protocol.MocapFrame:
        if i not in frames:
            bodies = [
                protocol.MocapBody(rid[j], "robot", rp[i, j], vel[i, j], bool(valid[i, j])) for j in range(n)
            ]
            bodies += [protocol.MocapBody(tid[j], "target", tp[i, j], tvel[i, j], True) for j in range(k)]
            bodies += [protocol.MocapBody(oid[j], "obstacle", o_pos[j], (0.0, 0.0), True) for j in range(2)]
            frames[i] = protocol.MocapFrame(i, int(t_ns[i]), tuple(bodies), source="bench")
        return frames[i]

    # Mission control as the ground runs it: ARMED for 1 s, then RUNNING, judged once per policy period on the
    # newest frame with the live judge, until success or the time limit.
    period = spec.DT_S
    judge = SuccessJudge(_BenchMission(tuple(tid), rho, d_thred), rid)  # type: ignore[arg-type]
    signer = protocol.MissionSigner(b"b" * 32, fleet, "ground", clock=lambda: t0)
    mission_id = "bench-mission"
    start_ns = t0 + 1_000_000_000
    limit_s = round(duration - 2.0, 1)
    state, elapsed, end_ns, reason = "ARMED", None, None, "armed"
    ok_paper = ok_strict = False
    groups: dict[str, str] = {}
    state_key, mission_key = keys.mission_state(fleet), keys.mission(fleet)
    hold_robot = rid[min(4, n - 1)]
    hold = (t0 + int(0.3 * duration * 1e9), t0 + int((0.3 * duration + 2.0) * 1e9))
    keep_idx = np.flatnonzero(keep)
    for tick in range(int(duration / period)):
        now = t0 + round(tick * period * 1e9) + 3_000_000
        j = int(np.searchsorted(t_ns[keep_idx], now, "right")) - 1
        newest = int(keep_idx[j]) if j >= 0 else None
        if state == "ARMED" and now >= start_ns:
            state, reason = "RUNNING", f"mission {mission_id} started"
            start_ns = now
            out.append(
                (now + 200_000, mission_key, signer.sign("start", mission_id, {"time_limit_s": limit_s}), now)
            )
        if state == "RUNNING" and newest is not None:
            judged = judge(frame_at(newest))
            ok_paper, ok_strict, groups = judged.success_paper, judged.success_strict, dict(judged.groups)
            elapsed = (now - start_ns) * 1e-9
            if ok_paper:
                state, end_ns, reason = "SUCCEEDED", now, f"paper success after {elapsed:.2f} s"
            elif elapsed >= limit_s:
                state, end_ns, reason = "TIMED_OUT", now, f"time limit {limit_s:g} s"
        if state in ("ARMED", "RUNNING") and tick % 2 == 0:
            out.append((now + 200_000, mission_key, signer.sign("heartbeat", mission_id), now))
        ms = protocol.MissionState(
            tick + 1,
            now,
            mission_id,
            state,
            "paper",
            limit_s,
            None if end_ns is None and state == "ARMED" else (end_ns or now) * 1e-9 - start_ns * 1e-9,
            ok_paper if state != "ARMED" else False,
            ok_strict if state != "ARMED" else False,
            groups,
            dict.fromkeys(rid, "alive"),
            rate_hz,
            reason,
        )
        out.append((now + 300_000, state_key, protocol.encode(ms), now))
        if newest is not None:
            fr = frame_at(newest)
            scene = foxglove.scene_update(fr, groups or None, rho, fr.t_ns, radii)
            out.append((now + 400_000, SCENE_TOPIC, dumps(scene), fr.t_ns))
        for ri, r in enumerate(rid):
            sent = now + 1_000_000 + 97_000 * ri  # agents tick with their own phase
            held = r == hold_robot and hold[0] <= sent < hold[1]
            running = start_ns <= sent and end_ns is None
            mode = ("hold" if held else "run") if running else ("hold" if end_ns is None else "stop")
            fi = newest if newest is not None else 0
            v = [float(x) for x in np.clip(vel[fi, ri], -1, 1)] if mode == "run" else [0.0, 0.0]
            cmd = {
                "action": 0,
                "mode": mode,
                "robot_id": r,
                "seq": tick,
                "t_ns": sent,
                "v": 1,
                "velocity_mps": v,
            }
            out.append((sent + 900_000, keys.robot_cmd(fleet, r), dumps(cmd), sent))
            if tick % 2 == 0:
                st = (
                    "HOLD" if held else ("RUNNING" if running else ("ARMED" if end_ns is None else "STOPPED"))
                )
                status = protocol.RobotStatus(tick // 2, sent, r, st, 6.0, 900.0, 2100.0, 0, 0, 0, "0" * 64)
                out.append((sent + 800_000, keys.robot_status(fleet, r), protocol.encode(status), sent))
    out.sort(key=lambda m: m[0])

    fleet_md = {
        "source": "synthesized",
        "fleet": fleet,
        "backend": "sim",
        "robots": json.dumps(
            [
                {"id": r, "body": r, "type": "omni_base", "radius_m": spec.ROBOT_RADIUS_M, "enabled": True}
                for r in rid
            ]
        ),
    }
    mission_md = {
        "source": "synthesized",
        "targets": json.dumps([{"id": x, "body": x, "radius_m": spec.TARGET_RADIUS_M} for x in tid]),
        "obstacles": json.dumps(
            [
                {"id": o, "position_m": p.tolist(), "radius_m": spec.OBSTACLE_RADIUS_M}
                for o, p in zip(oid, o_pos, strict=True)
            ]
        ),
        "arena": json.dumps({"x_m": [-1.5, 1.5], "y_m": [-1.5, 1.5]}),
        "rho_m": str(rho),
        "d_thred_m": str(d_thred),
        "time_limit_s": str(limit_s),
        "success": "paper",
        "mocap_rate_hz": str(rate_hz),
        "policy_rate_hz": str(1.0 / period),
    }
    schema_of = {
        keys.MOCAP: protocol.MocapFrame.SCHEMA_NAME,
        keys.CMD: protocol.RobotCommand.SCHEMA_NAME,
        keys.STATUS: protocol.RobotStatus.SCHEMA_NAME,
        keys.MISSION: protocol.SignedMission.SCHEMA_NAME,
        keys.MISSION_STATE: protocol.MissionState.SCHEMA_NAME,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile="", library="meca-hil bench")
        for name, data in (
            ("fleet", fleet_md),
            ("mission", mission_md),
            ("model", {"path": "-", "sha256": "0" * 64}),
            ("software", software_metadata()),
            ("recorder", {"start_time_ns": str(t0), "fleet": fleet, "clock_scale": "1"}),
        ):
            writer.add_metadata(name, data)
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        seqs: dict[str, int] = {}
        for log_ns, topic, payload, pub in out:
            ch = channels.get(topic)
            if ch is None:
                if topic == SCENE_TOPIC:
                    name, text = foxglove.SCENE_UPDATE, foxglove.schema_text(foxglove.SCENE_UPDATE)
                else:
                    name = schema_of[keys.parse(topic).topic]
                    text = json.dumps(protocol.SCHEMAS[name], indent=1).encode()
                if name not in schemas:
                    schemas[name] = writer.register_schema(name, "jsonschema", text)
                ch = channels[topic] = writer.register_channel(topic, "json", schemas[name])
            seqs[topic] = seqs.get(topic, 0) + 1
            writer.add_message(ch, log_ns, payload, pub, seqs[topic])
        last = out[-1][0]
        writer.add_metadata(
            "recorder_end",
            {
                "stop_time_ns": str(last),
                "duration_s": f"{(last - t0) / 1e9:.3f}",
                "messages": str(len(out)),
                "dropped": "0",
                "rejected": "0",
            },
        )
        writer.finish()
    return {
        "messages": len(out),
        "frames": int(keep.sum()),
        "live_state": state,
        "file_bytes": path.stat().st_size,
    }


def _children_cpu_s() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def bench_review(
    minutes: float = 10.0,
    robots: int = 10,
    targets: int = 2,
    rate_hz: float = 100.0,
    plot: bool = False,
    keep: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Time the review of a synthesized flight (`synthesize_flight`): read, analysis and report in this process,
    and `meca log review FILE` (and with --plot) as a fresh process, which is what a user waits for."""
    import subprocess
    import sys

    result: dict[str, Any] = {"minutes": minutes, "robots": robots, "targets": targets, "rate_hz": rate_hz}
    with tempfile.TemporaryDirectory(prefix="meca-bench-review-") as tmp:
        path = Path(keep) if keep else Path(tmp) / "bench.mcap"
        t = time.perf_counter()
        info = synthesize_flight(path, minutes, robots, targets, rate_hz)
        result["synthesize_s"] = time.perf_counter() - t
        result["messages"] = info["messages"]
        result["frames"] = info["frames"]
        result["file_mb"] = info["file_bytes"] / 1e6
        t, c = time.perf_counter(), time.process_time()
        flight = read_flight(path)
        result["read_s"], result["read_cpu_s"] = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        r = review(flight)
        result["analyse_s"], result["analyse_cpu_s"] = time.perf_counter() - t, time.process_time() - c
        t = time.perf_counter()
        format_report(r)
        json.dumps(r.to_json())
        result["report_s"] = time.perf_counter() - t
        result["in_process_s"] = result["read_s"] + result["analyse_s"] + result["report_s"]
        result["live_state"] = info["live_state"]
        result["review_state"] = r.mission.review_state if r.mission else None
        result["agree"] = r.mission.agree if r.mission else None
        result["contacts"] = len(r.contact_events)
        cmd = [sys.executable, "-m", "onboard", "log", "review", str(path)]
        cpu0 = _children_cpu_s()
        t = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        result["cli_s"] = time.perf_counter() - t
        result["cli_cpu_s"] = _children_cpu_s() - cpu0  # user + system CPU of that process: less load-bound
        result["cli_rc"] = done.returncode
        if plot:
            t = time.perf_counter()
            done = subprocess.run(
                [*cmd, "--plot", str(Path(tmp) / "bench.png")], capture_output=True, text=True
            )
            result["cli_plot_s"] = time.perf_counter() - t
    result["loadavg"] = list(os.getloadavg())
    result["cpus"] = os.cpu_count()
    return result


# --- Recorder throughput ---------------------------------------------------------------------------------


def _bench_traffic(fleet: str, n_messages: int, n_robots: int = 10) -> list[tuple[str, bytes]]:
    """A fleet's traffic mix: per mocap frame (n_robots robots, 2 targets, 2 obstacles) one status per robot."""
    robots = [f"r{i + 1}" for i in range(n_robots)]
    out: list[tuple[str, bytes]] = []
    t0 = 1_700_000_000_000_000_000
    for tick in itertools.count():
        t = t0 + tick * 10_000_000
        bodies = [
            protocol.MocapBody(r, "robot", (0.1 * i, 0.001 * tick), (0.1, 0.0), True)
            for i, r in enumerate(robots)
        ]
        bodies += [protocol.MocapBody(f"t{k}", "target", (0.5 * k, 0.0), (0.0, 0.2), True) for k in (1, 2)]
        bodies += [protocol.MocapBody(f"o{k}", "obstacle", (-0.5, 0.4 * k), None, True) for k in (1, 2)]
        out.append(
            (keys.mocap(fleet), protocol.encode(protocol.MocapFrame(tick, t, tuple(bodies), source="bench")))
        )
        for r in robots:
            status = protocol.RobotStatus(tick, t, r, "RUNNING", 3.0, 800.0, 1500.0, 0, 0, 0, "")
            out.append((keys.robot_status(fleet, r), protocol.encode(status)))
        if len(out) >= n_messages:
            return out[:n_messages]
    raise AssertionError("unreachable")


def _written(rec: FlightRecorder, fleet: str) -> int:
    prefix = f"{keys.ROOT}/{fleet}/"
    return sum(n for topic, n in rec.counts().items() if topic.startswith(prefix))


def bench_recorder(
    n_messages: int = 20_000, directory: str | os.PathLike[str] | None = None
) -> dict[str, float]:
    """Recorder throughput on this machine [messages/s] with a fleet's traffic mix (`_bench_traffic`):

    writer_msgs_per_s: queue -> file, the writer thread alone (fed as the zenoh callback would feed it);
    zenoh_msgs_per_s: publish -> zenoh (loopback, reliable, congestion control BLOCK) -> queue -> file;
    close_s: time close() takes; bytes_per_msg: file size per message (zstd chunks).
    """
    import socket

    import zenoh

    from onboard.clock import RealClock
    from onboard.zsession import ZenohSession, loopback_config

    fleet = "bench"
    traffic = _bench_traffic(fleet, n_messages)
    clock = RealClock()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    result: dict[str, float] = {"messages": float(n_messages)}
    with (
        tempfile.TemporaryDirectory(dir=directory) as tmp,
        ZenohSession(loopback_config(port), handle_signals=False) as rx,
        ZenohSession(loopback_config(None, (port,)), handle_signals=False) as tx,
    ):
        rec = FlightRecorder(rx.session, fleet, Path(tmp) / "writer.mcap", {}, clock=clock)
        rec.start()
        t0 = time.perf_counter()
        for key, payload in traffic:
            rec.enqueue(key, payload, clock.now_ns())
        while _written(rec, fleet) < n_messages:
            time.sleep(0.001)
        result["writer_msgs_per_s"] = n_messages / (time.perf_counter() - t0)
        rec.close()

        path = Path(tmp) / "zenoh.mcap"
        rec = FlightRecorder(rx.session, fleet, path, {}, clock=clock)
        rec.start()
        pubs = {
            key: tx.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
            for key in dict(traffic)
        }
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status.matching for p in pubs.values()):
            if time.monotonic() > deadline:
                raise RecorderError("bench: the publisher never saw the recorder's subscriber")
            time.sleep(0.01)
        t0 = time.perf_counter()
        for key, payload in traffic:
            pubs[key].put(payload)
        t_pub = time.perf_counter() - t0
        deadline = time.monotonic() + 60.0
        while _written(rec, fleet) < n_messages and time.monotonic() < deadline:
            time.sleep(0.001)
        received = _written(rec, fleet)
        result["zenoh_msgs_per_s"] = received / (time.perf_counter() - t0)
        result["publish_msgs_per_s"] = n_messages / t_pub
        result["zenoh_lost"] = float(n_messages - received)
        t0 = time.perf_counter()
        rec.close()
        result["close_s"] = time.perf_counter() - t0
        result["bytes_per_msg"] = path.stat().st_size / n_messages
        for p in pubs.values():
            p.undeclare()
    return result
