"""`meca bench onboard`: frame-published -> command-received latency and inference time of one real agent.

This process plays mocap bridge and mission control: it listens on a free port of 127.0.0.1 (zenoh peer,
scouting off), starts one agent process (`meca onboard --tick-on-frame`, connected to it), signs a start and
sends heartbeats, and publishes frames of every enabled robot of the fleet and the mission's targets and
obstacles at `rate_hz`. Each frame's `t_ns` is its publication time; the agent stamps each command with its
own publication time (same host, same clock). A command belongs to the newest frame published before it:
that is exact as long as the agent answers a frame before the next one is published (1 / rate_hz), and a
frame answered later shows up as unanswered, not as a short latency, since the later frame takes its command.
Inference time is the agent's own measurement of the onnxruntime call, read from its last status (a window of
its last 1024 ticks, which covers a default run).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from onboard import keys, protocol, robot_auth
from onboard.agent import ALIVE_ROLE, LATENCY_WINDOW
from onboard.clock import RealClock
from onboard.config import check_compatible, fleet_key, load_fleet, load_mission
from onboard.errors import MecaError
from onboard.protocol import MissionSigner, MocapBody, MocapFrame
from onboard.zsession import ZenohSession, loopback_config

AGENT_START_TIMEOUT_S = 60.0  # importing onnxruntime and loading the model on a loaded machine


class _Inbox:
    """A zenoh callback that stamps each sample's arrival [ns] and appends it; nothing else."""

    def __init__(self, clock: RealClock) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self.items: list[tuple[int, bytes]] = []

    def __call__(self, sample: Any) -> None:
        now = self._clock.now_ns()
        payload = sample.payload.to_bytes()
        with self._lock:
            self.items.append((now, payload))

    def snapshot(self) -> list[tuple[int, bytes]]:
        with self._lock:
            return list(self.items)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def agent_zenoh_config(port: int) -> str:
    """json5 text of a peer session that only connects to tcp/127.0.0.1:port, scouting off."""
    return json.dumps(
        {
            "mode": "peer",
            "listen": {"endpoints": []},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        }
    )


def synthetic_frame(
    seq: int,
    t_ns: int,
    t_s: float,
    robot_ids: tuple[str, ...],
    target_ids: tuple[str, ...],
    obstacles: tuple[tuple[str, tuple[float, float]], ...],
) -> MocapFrame:
    """Robots on a circle of 0.6 m turning at 0.3 rad/s, targets on circles of 0.1 m, static obstacles."""
    bodies = []
    n = len(robot_ids)
    for i, rid in enumerate(robot_ids):
        a = 2.0 * math.pi * i / n + 0.3 * t_s
        bodies.append(
            MocapBody(
                rid,
                "robot",
                (0.6 * math.cos(a), 0.6 * math.sin(a)),
                (-0.18 * math.sin(a), 0.18 * math.cos(a)),
                True,
            )
        )
    for k, tid in enumerate(target_ids):
        a = 0.5 * t_s + k
        cx = 0.3 * (2 * k - len(target_ids) + 1)
        bodies.append(
            MocapBody(
                tid,
                "target",
                (cx + 0.1 * math.cos(a), 0.1 * math.sin(a)),
                (-0.05 * math.sin(a), 0.05 * math.cos(a)),
                True,
            )
        )
    for oid, position in obstacles:
        bodies.append(MocapBody(oid, "obstacle", position, None, True))
    return MocapFrame(seq, t_ns, tuple(bodies), source="bench")


def _percentiles(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"p50": None, "p99": None}
    p50, p99 = np.percentile(values, [50.0, 99.0])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1)}


def match_commands(
    frame_t_ns: np.ndarray, commands: list[tuple[int, protocol.RobotCommand]], first_measured: int
) -> tuple[np.ndarray, int, np.ndarray]:
    """Latencies [us] of the measured frames (index >= first_measured) that got a command, how many
    measured frames got none, and of each latency the part up to the command's own stamp t_ns [us] (frame
    published -> the agent stamps its command after inference; the rest is the command's way back).
    frame_t_ns: publication times, increasing; commands: (receive ns, command). Both processes read the
    same system clock (time.time_ns)."""
    answered: dict[int, tuple[float, float]] = {}
    for recv_ns, cmd in commands:
        if cmd.mode != "run":
            continue
        idx = int(np.searchsorted(frame_t_ns, cmd.t_ns, side="right")) - 1
        if idx < first_measured or idx in answered:
            continue
        answered[idx] = ((recv_ns - int(frame_t_ns[idx])) * 1e-3, (cmd.t_ns - int(frame_t_ns[idx])) * 1e-3)
    order = sorted(answered)
    latencies = np.array([answered[i][0] for i in order], dtype=np.float64)
    stamped = np.array([answered[i][1] for i in order], dtype=np.float64)
    return latencies, (len(frame_t_ns) - first_measured) - len(answered), stamped


def run_bench(
    fleet_path: Path,
    mission_path: Path,
    model_path: Path | None = None,
    manifest_path: Path | None = None,
    robot_id: str = "r1",
    rate_hz: float = 100.0,
    duration_s: float = 5.0,
    warmup_s: float = 1.0,
    agent_cpus: tuple[int, ...] | None = None,
    decoder_baseline: str | None = None,
) -> dict[str, Any]:
    """Run the benchmark; returns {"latency_us": {"p50", "p99"}, "inference_us": {"p50", "p99"}, "frames": n,
    ...} (n: measured frames that got their command). Raises MecaError when the agent does not come up.

    agent_cpus: the agent runs with `--cpus` these, and this process moves to the other CPUs (if any) for
    the run; the in-process measurements that follow (isolated inference, tick stages) use the agent's.
    decoder_baseline: a git revision whose mocap frame decoder is timed beside this one in the tick stages
    (`decode_baseline`; see decoder_at_revision)."""
    baseline = None if decoder_baseline is None else decoder_at_revision(decoder_baseline)
    own_cpus = os.sched_getaffinity(0)
    try:
        return _run_bench(
            fleet_path,
            mission_path,
            model_path,
            manifest_path,
            robot_id,
            rate_hz,
            duration_s,
            warmup_s,
            agent_cpus,
            own_cpus,
            baseline,
            decoder_baseline,
        )
    finally:
        os.sched_setaffinity(0, own_cpus)  # this process's own mask back (also after an error)


def _run_bench(
    fleet_path: Path,
    mission_path: Path,
    model_path: Path | None,
    manifest_path: Path | None,
    robot_id: str,
    rate_hz: float,
    duration_s: float,
    warmup_s: float,
    agent_cpus: tuple[int, ...] | None,
    own_cpus: set[int],
    baseline: Callable[[bytes], Any] | None,
    baseline_rev: str | None,
) -> dict[str, Any]:
    clock = RealClock()
    fleet, mission = load_fleet(fleet_path), load_mission(mission_path)
    check_compatible(fleet, mission)
    fleet.robot(robot_id)
    key = fleet_key(fleet)
    robot_ids = tuple(r.id for r in fleet.enabled_robots)
    obstacles = tuple((o.id, o.position_m) for o in mission.obstacles)
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="meca-bench-onboard-") as tmp:
        zenoh_file = Path(tmp) / "agent.json5"
        zenoh_file.write_text(agent_zenoh_config(port))
        log_file = Path(tmp) / "agent.log"
        cmd = [sys.executable, "-m", "onboard", "onboard", "--robot", robot_id, "--fleet", str(fleet_path)]
        cmd += ["--mission", str(mission_path), "--zenoh", str(zenoh_file), "--tick-on-frame"]
        if model_path is not None:
            cmd += ["--model", str(model_path)]
        if manifest_path is not None:
            cmd += ["--manifest", str(manifest_path)]
        others = own_cpus
        if agent_cpus is not None:
            cmd += ["--cpus", ",".join(map(str, agent_cpus))]
            others = own_cpus - set(agent_cpus) or own_cpus
            os.sched_setaffinity(0, others)  # zenoh's threads, started next, inherit it
        env = dict(os.environ)
        package_root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
        with (
            ZenohSession(loopback_config(listen_port=port), handle_signals=False) as zs,
            open(log_file, "w") as log,
        ):
            session = zs.session
            commands, statuses, alive = _Inbox(clock), _Inbox(clock), threading.Event()
            session.declare_subscriber(keys.robot_cmd(fleet.fleet, robot_id), commands)
            session.declare_subscriber(keys.robot_status(fleet.fleet, robot_id), statuses)
            session.liveliness().declare_subscriber(
                keys.alive(fleet.fleet, ALIVE_ROLE, robot_id), lambda _s: alive.set(), history=True
            )
            os.sched_setaffinity(0, own_cpus)  # the child starts with this thread's mask: all, then --cpus
            agent = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            os.sched_setaffinity(0, others)
            try:
                waited = 0.0
                while not alive.wait(0.1):
                    waited += 0.1
                    if agent.poll() is not None or waited > AGENT_START_TIMEOUT_S:
                        log.flush()
                        tail = log_file.read_text()[-600:].strip().splitlines()
                        why = tail[-1].removeprefix("meca: error: ") if tail else "no output"
                        raise MecaError(f"bench onboard: the agent did not come up: {why}")
                result: dict[str, Any] = _measure(
                    session,
                    fleet.fleet,
                    key,
                    robot_ids,
                    mission,
                    obstacles,
                    rate_hz,
                    duration_s,
                    warmup_s,
                    clock,
                    commands,
                    statuses,
                )
            finally:
                if agent.poll() is None:
                    agent.send_signal(signal.SIGTERM)
                    try:
                        agent.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        agent.kill()
                        agent.wait()
    if agent_cpus is not None:
        os.sched_setaffinity(0, set(agent_cpus) & own_cpus or own_cpus)
    result["agent_cpus"] = None if agent_cpus is None else list(agent_cpus)
    result["inference_isolated_us"] = isolated_inference(
        mission.model if model_path is None else model_path, 1.0 / rate_hz
    )
    result["tick_stages_us"] = stages = tick_stages(
        fleet,
        mission,
        robot_id,
        mission.model if model_path is None else model_path,
        manifest_path,
        baseline_decode=baseline,
    )
    if baseline is not None:
        result["decoder_baseline"] = {
            "rev": baseline_rev,
            "speedup_p50": stages["decode_baseline"]["p50"] / stages["decode"]["p50"],
        }
    return result


def decoder_at_revision(rev: str) -> Callable[[bytes], Any]:
    """`decode_mocap_frame` of onboard/protocol.py as it is at git revision `rev` of this checkout, loaded into
    a module of its own, so that a benchmark can time an earlier decoder beside today's on the same frames
    (MecaError without git or with an unknown revision)."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(
            ["git", "-C", str(root), "show", f"{rev}:onboard/protocol.py"],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout
    except (OSError, subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
        raise MecaError(
            f"--decoder-baseline {rev}: cannot read onboard/protocol.py at that revision ({exc})"
        ) from None
    name = f"_meca_protocol_at_{abs(hash(rev))}"
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader=None))
    sys.modules[name] = module  # dataclasses look their module up there
    exec(compile(src, f"{rev}:onboard/protocol.py", "exec"), module.__dict__)  # noqa: S102 - our own file
    decode = getattr(module, "decode_mocap_frame", None)
    if decode is None:
        raise MecaError(f"--decoder-baseline {rev}: onboard/protocol.py there has no decode_mocap_frame")
    return decode


# controller: the control step (`Controller.step`) less its actor call; inference: that call
TICK_STAGES = ("decode", "velocities", "read", "controller", "inference", "encode")


def tick_stages(
    fleet,
    mission,
    robot_id: str,
    model_path: Path,
    manifest_path: Path | None,
    calls: int = 300,
    baseline_decode: Callable[[bytes], Any] | None = None,
) -> dict[str, dict]:
    """Where one agent tick's compute goes, in this process, back to back: the agent's own steps on frames
    of every fleet body (random positions and velocities, 10 ms apart), each timed: decode the frame,
    estimate velocities, split it into the robot's view, the agent's control step (`controller`: observation,
    velocity setpoint and safety layer; `inference`: its actor call, as the step measures it), encode and
    sign the command (`onboard.robot_auth`, as the agent does). The step runs as the bench's agent runs it
    (tick on frame), on frames 2 ms old. `total` is the
    sum per tick. baseline_decode: another decoder, timed on the same payloads just before (`decode_baseline`,
    outside the total)."""
    import time

    from onboard.controller import Controller
    from onboard.frame_reader import FrameReader, VelocityEstimator
    from onboard.model import PolicyModel
    from onboard.protocol import RobotCommand

    robot = fleet.robot(robot_id)
    cmd_key = robot_auth.derive_robot_key(bytes(32), robot_id)  # any key: the cost is the same
    model = PolicyModel(model_path, manifest_path)
    reader, velocities = FrameReader(robot, fleet, mission), VelocityEstimator()
    now_ns = [0]  # the clock the step reads: each frame's capture time + 2 ms
    controller = Controller.from_config(model, mission, robot, clock=lambda: now_ns[0], tick_on_frame=True)
    rng = np.random.default_rng(0)
    movers = [(r.id, "robot") for r in fleet.enabled_robots] + [(t.id, "target") for t in mission.targets]
    payloads = []
    for seq in range(calls + 50):
        bodies = [
            MocapBody(i, kind, tuple(rng.uniform(-1.0, 1.0, 2)), tuple(rng.uniform(-0.5, 0.5, 2)), True)
            for i, kind in movers
        ]
        bodies += [
            MocapBody(o.id, "obstacle", tuple(o.position_m), (0.0, 0.0), True) for o in mission.obstacles
        ]
        # no source: the decoder of an older revision (the baseline) reads these frames too
        payloads.append(protocol.encode(MocapFrame(seq, 1_000_000 + seq * 10_000_000, tuple(bodies))))
    times = np.zeros((len(payloads), len(TICK_STAGES)))
    baseline_us = np.zeros(len(payloads))
    clock = time.perf_counter_ns
    for n, payload in enumerate(payloads):
        if baseline_decode is not None:
            t0 = clock()
            baseline_decode(payload)
            baseline_us[n] = (clock() - t0) * 1e-3
        t = [clock()]
        frame = protocol.decode_mocap_frame(payload)
        t.append(clock())
        vel = velocities.update(frame)
        t.append(clock())
        view, _ = reader.read(frame, vel)
        t.append(clock())
        now_ns[0] = frame.t_ns + 2_000_000
        step = controller.step(view, frame.t_ns)
        t.append(clock())
        robot_auth.sign(RobotCommand(n, step.t_ns, robot.id, step.action, step.velocity_mps, "run"), cmd_key)
        t.append(clock())
        stages = np.diff(t) * 1e-3
        times[n] = (*stages[:3], stages[3] - step.inference_us, step.inference_us, stages[4])
    times = times[50:]  # warm-up
    out = {name: _percentiles(times[:, i]) for i, name in enumerate(TICK_STAGES)}
    out["total"] = _percentiles(times.sum(axis=1))
    if baseline_decode is not None:
        out["decode_baseline"] = _percentiles(baseline_us[50:])
    return out


def isolated_inference(model_path: Path, period_s: float, calls: int = 300) -> dict[str, dict]:
    """The agent's onnxruntime call alone, in this process (same session options, one robot's observation at
    the model's pads): `back_to_back` calls, and calls `every_period` period_s [s] apart as an agent makes
    them. The difference is what a cold cache costs on this machine (the weights leave it between ticks)."""
    import time

    from onboard.model import PolicyModel
    from onboard.observation import build_observation

    model = PolicyModel(model_path)
    pads = model.pads
    rng = np.random.default_rng(0)
    obs = build_observation(
        np.zeros(2),
        np.zeros(2),
        rng.uniform(-1, 1, (pads["robots"], 2)),
        np.zeros((pads["robots"], 2)),
        None,
        rng.uniform(-1, 1, (pads["targets"], 2)),
        np.zeros((pads["targets"], 2)),
        None,
        rng.uniform(-1, 1, (pads["obstacles"], 2)),
        None,
        (pads["robots"], pads["targets"], pads["obstacles"]),
    )
    for _ in range(20):
        model.act(obs)
    out = {}
    for name, gap_s in (("back_to_back", 0.0), ("every_period", period_s)):
        times = np.empty(calls)
        for i in range(calls):
            if gap_s:
                time.sleep(gap_s)
            t0 = time.perf_counter_ns()  # compute time: a monotonic wall clock, as the agent measures it
            model.act(obs)
            times[i] = (time.perf_counter_ns() - t0) * 1e-3
        out[name] = _percentiles(times)
    out["period_ms"] = round(period_s * 1e3, 3)
    return out


def _measure(
    session,
    fleet,
    key,
    robot_ids,
    mission,
    obstacles,
    rate_hz,
    duration_s,
    warmup_s,
    clock,
    commands: _Inbox,
    statuses: _Inbox,
) -> dict[str, Any]:
    import zenoh

    signer = MissionSigner(key, fleet, sender="bench", clock=clock.now_ns)
    mission_key = keys.mission(fleet)
    session.put(mission_key, signer.sign("start", f"bench-{os.getpid()}"))
    mocap = session.declare_publisher(
        keys.mocap(fleet),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )
    period_s = 1.0 / rate_hz
    n_warmup = round(warmup_s * rate_hz)
    n_total = n_warmup + round(duration_s * rate_hz)
    hb_every = max(1, round(mission.heartbeat.period_s * rate_hz))
    frame_t = np.zeros(n_total, dtype=np.int64)
    target_ids = mission.target_ids
    t0 = clock.now_ns()
    for seq in range(n_total):
        deadline_ns = t0 + round(seq * period_s * 1e9)
        remaining_s = (deadline_ns - clock.now_ns()) * 1e-9
        if remaining_s > 0:
            clock.sleep(remaining_s)
        if seq % hb_every == 0:
            session.put(mission_key, signer.sign("heartbeat", f"bench-{os.getpid()}"))
        now = clock.now_ns()
        frame = synthetic_frame(seq, now, (now - t0) * 1e-9, robot_ids, target_ids, obstacles)
        payload = protocol.encode(frame)
        frame_t[seq] = clock.now_ns()
        # The frame's t_ns is taken just before encoding; publication time (frame_t) just before put.
        mocap.put(payload)
    last_ns = int(frame_t[-1])
    # Let the last commands arrive and wait for a status published after the last frame.
    deadline = clock.now_ns() + 2_000_000_000
    final_status = None
    while clock.now_ns() < deadline:
        later = [protocol.decode_robot_status(p) for r, p in statuses.snapshot() if r > last_ns + 50_000_000]
        if later:
            final_status = later[-1]
            break
        clock.sleep(0.02)
    decoded = [(r, protocol.decode_robot_command(p)) for r, p in commands.snapshot()]
    latencies, unanswered, stamped = match_commands(frame_t, decoded, n_warmup)
    inference = {"p50": None, "p99": None}
    if final_status is not None and final_status.latency_p99_us is not None:
        inference = {
            "p50": round(final_status.latency_p50_us, 1),
            "p99": round(final_status.latency_p99_us, 1),
        }
    return {
        "latency_us": {
            **_percentiles(latencies),
            "max": round(float(latencies.max()), 1) if len(latencies) else None,
        },
        # The latency in two legs: frame published -> the agent's command stamp (transport in, wake-up,
        # decode, observation, inference), and that stamp -> received here (safety, encode, transport out).
        "latency_split_us": {
            "to_command_stamp": _percentiles(stamped),
            "stamp_to_received": _percentiles(latencies - stamped),
        },
        "inference_us": inference,
        "frames": int(len(latencies)),
        "frames_published": n_total - n_warmup,
        "unanswered": int(unanswered),
        "rate_hz": rate_hz,
        "bodies": len(robot_ids) + len(target_ids) + len(obstacles),
        "agent_state": None if final_status is None else final_status.state,
        "agent_dropped": None if final_status is None else final_status.dropped,
        "inference_window_ticks": LATENCY_WINDOW,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }


def format_table(result: dict[str, Any]) -> str:
    lat, inf = result["latency_us"], result["inference_us"]
    rows = [
        ("frame -> command latency", lat["p50"], lat["p99"]),
    ]
    split = result.get("latency_split_us")
    if split:
        rows.append(("  -> agent's command stamp", *split["to_command_stamp"].values()))
        rows.append(("  stamp -> received", *split["stamp_to_received"].values()))
    rows += [
        ("inference (onnxruntime)", inf["p50"], inf["p99"]),
    ]
    iso = result.get("inference_isolated_us")
    if iso:
        rows.append(("  alone, back to back", iso["back_to_back"]["p50"], iso["back_to_back"]["p99"]))
        rows.append(
            (
                f"  alone, every {iso['period_ms']:g} ms",
                iso["every_period"]["p50"],
                iso["every_period"]["p99"],
            )
        )
    stages = result.get("tick_stages_us")
    if stages:
        rows.append(("one tick's compute, alone", stages["total"]["p50"], stages["total"]["p99"]))
        rows += [(f"  {name}", stages[name]["p50"], stages[name]["p99"]) for name in TICK_STAGES]
        if "decode_baseline" in stages:
            base = result["decoder_baseline"]
            rows.append(
                (
                    f"  decode at {base['rev']} ({base['speedup_p50']:.1f}x)",
                    *stages["decode_baseline"].values(),
                )
            )
    lines = [f"  {'':26}{'p50 [us]':>10}{'p99 [us]':>10}"]
    for name, p50, p99 in rows:
        lines.append(f"  {name:26}{_fmt(p50):>10}{_fmt(p99):>10}")
    lines.append(
        f"  frames answered {result['frames']} of {result['frames_published']} at {result['rate_hz']:g} Hz "
        f"({result['bodies']} bodies), unanswered {result['unanswered']}, "
        f"load average {result['load_avg_1min']}"
    )
    return "\n".join(lines)


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"
