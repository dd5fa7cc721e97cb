"""Measurements of a flight beside its verdict: contacts, closest approaches, mocap health, command latency,
HOLD/ESTOP episodes and the group errors over a mission.

Command latency (`command_latencies`): recorder receive time of a `run` command minus the capture time of the
newest mocap frame the recorder had received when the agent sent the command (the command's t_ns): sensing to
command on the network, including the agent's wait for its 10 Hz tick. Transport: the command's receive time
minus its own t_ns (the network alone). Contacts: surface gap (centre distance minus both radii from the
recorded fleet and mission metadata) below 0 in a mocap frame, valid bodies only; one event per run of frames.
HOLD and ESTOP episodes come from the robots' RobotStatus state changes (5 Hz), refined by their commands'
modes (10 Hz, and sent at once on an e-stop): times are known to about 0.1 s.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from ground.flightlog.analysis import FrameAnalysis, true_runs
from ground.flightlog.columns import MocapSeries
from ground.flightlog.flight import Flight
from ground.flightlog.setup import Setup
from ground.flightlog.verdicts import Verdict
from onboard.messages import ROBOT_STATES

STOPPED_STATES = ("HOLD", "ESTOP")  # robot states reported as episodes


def pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def nanmin(x: np.ndarray) -> float | None:
    return float(np.nanmin(x)) if x.size and np.isfinite(x).any() else None


def column_min(gap: np.ndarray) -> np.ndarray:
    """`nanmin` of each column of an (F, ...) array (NaN where it is None): the smallest value but NaN, where
    the column has a finite one. Minima are exact in any order, so a `nanmin` over these equals one over the
    columns' values."""
    if gap.shape[0] == 0:
        return np.full(gap.shape[1:], np.nan)
    low = np.where(np.isnan(gap), np.inf, gap).min(axis=0)
    return np.where(np.isfinite(gap).any(axis=0), low, np.nan)


def nanmax(x: np.ndarray) -> float | None:
    return float(np.nanmax(x)) if x.size and np.isfinite(x).any() else None


def contact_events(
    fa: FrameAnalysis, setup: Setup, window: tuple[float, float] | None
) -> list[dict[str, Any]]:
    """One event per run of frames in which a pair of bodies overlaps (gap < 0)."""
    events = []
    rid, tid, oid = setup.robot_ids, setup.target_ids, setup.obstacle_ids
    columns: list[tuple[str, str, str, np.ndarray, int]] = []
    for p, (i, j) in enumerate(fa.pairs):
        columns.append(("robot_robot", rid[i], rid[j], fa.gap_rr[:, p], i))
    for i in range(len(rid)):
        columns += [("robot_target", rid[i], tid[k], fa.gap_rt[:, i, k], i) for k in range(len(tid))]
        columns += [("robot_obstacle", rid[i], oid[k], fa.gap_ro[:, i, k], i) for k in range(len(oid))]
    for kind, a, b, gap, i in columns:
        hit = gap < 0.0
        if not hit.any():
            continue
        for s, e in true_runs(hit):
            worst = s + int(np.argmin(gap[s:e]))
            t = float(fa.t_s[s])
            events.append(
                {
                    "kind": kind,
                    "a": a,
                    "b": b,
                    "t_s": t,
                    "duration_s": float(fa.t_s[e - 1] - fa.t_s[s]),
                    "frames": e - s,
                    "min_gap_m": float(gap[worst]),
                    "position_m": [float(v) for v in fa.robots[worst, i]],
                    "in_mission": bool(window is not None and window[0] <= t <= window[1]),
                }
            )
    events.sort(key=lambda ev: ev["t_s"])
    return events


def closest(gap: np.ndarray, fa: FrameAnalysis, names: Iterable[tuple[str, str]]) -> dict[str, Any] | None:
    """Where a (F, M) gap array reaches its minimum: the two bodies, time and gap."""
    if gap.size == 0 or not np.isfinite(gap).any():
        return None
    flat = int(np.nanargmin(gap))
    f, m = divmod(flat, gap.shape[1])
    a, b = list(names)[m]
    return {"a": a, "b": b, "t_s": float(fa.t_s[f]), "gap_m": float(gap[f, m])}


def mocap_health(mocap: MocapSeries, setup: Setup, t0_ns: int) -> dict[str, Any]:
    t = mocap.t_ns
    n = t.size
    span = (t[-1] - t[0]) * 1e-9 if n > 1 else 0.0
    dseq = np.diff(mocap.seq)
    dt = np.diff(t) * 1e-9
    nominal = float(np.median(dt)) if dt.size else None
    gaps = np.flatnonzero(dseq > 1)
    bodies = {}
    for j, b in enumerate(mocap.ids):
        present = ~np.isnan(mocap.pos[:, j, 0])
        lost = ~mocap.valid[:, j]
        runs = true_runs(lost)
        longest = max(((t[min(e, n - 1)] - t[s]) * 1e-9 for s, e in runs), default=0.0)
        if lost.any():
            bodies[b] = {
                "absent_frames": int((~present).sum()),
                "invalid_frames": int((present & lost).sum()),
                "episodes": len(runs),
                "longest_s": float(longest),
                "first_s": float((t[runs[0][0]] - t0_ns) * 1e-9),
            }
    stalls = np.flatnonzero(dt > 2.5 * nominal) if nominal else np.array([], dtype=int)
    missing_bodies = [b for b in (*setup.robot_ids, *setup.target_ids) if b not in mocap.ids]
    return {
        "frames": int(n),
        "span_s": float(span),
        "rate_hz": (n - 1) / span if span > 0 else None,
        "nominal_period_ms": None if nominal is None else nominal * 1e3,
        "seq_gaps": int(gaps.size),
        "frames_missing": int((dseq[gaps] - 1).sum()) if gaps.size else 0,
        "seq_out_of_order": int((dseq <= 0).sum()),
        "longest_gap_s": float(dt.max()) if dt.size else None,
        "longest_gap_at_s": float((t[int(np.argmax(dt))] - t0_ns) * 1e-9) if dt.size else None,
        "stalls": int(stalls.size),  # intervals over 2.5 nominal periods
        "recv_delay_ms_p50": pct((mocap.log_ns - mocap.t_ns) * 1e-6, 50),
        "recv_delay_ms_p99": pct((mocap.log_ns - mocap.t_ns) * 1e-6, 99),
        "bodies_lost": bodies,
        "bodies_never_seen": missing_bodies,
    }


def received_frames(mocap: MocapSeries) -> tuple[np.ndarray, np.ndarray]:
    """Receive times of the frames [ns], sorted, and the newest capture time received by each [ns]."""
    order = np.argsort(mocap.log_ns, kind="stable")
    return mocap.log_ns[order], np.maximum.accumulate(mocap.t_ns[order])


def command_latencies(
    flight: Flight, rid: str, received: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One robot's command latencies (module docstring): (t_ns of the run commands, mocap-to-command [ms]),
    (t_ns of every command, transport [ms]). received: `received_frames(flight.mocap)`, when already computed."""
    cmd = flight.commands.get(rid)
    mocap = flight.mocap
    if cmd is None or mocap is None or cmd.t_ns.size == 0:
        empty = np.zeros(0)
        return empty.astype(np.int64), empty, empty.astype(np.int64), empty
    run = cmd.mode == "run"
    recv, newest = received if received is not None else received_frames(mocap)
    j = np.searchsorted(recv, cmd.t_ns[run], "right") - 1
    has = j >= 0
    lat = (cmd.log_ns[run][has] - newest[j[has]]) * 1e-6
    return cmd.t_ns[run][has], lat, cmd.t_ns, (cmd.log_ns - cmd.t_ns) * 1e-6


def robot_latencies(flight: Flight, rid: str, received: tuple[np.ndarray, np.ndarray]) -> dict[str, Any]:
    """Command latency of one robot: mocap-to-command and transport percentiles [ms]."""
    cmd = flight.commands.get(rid)
    out: dict[str, Any] = {"commands": 0 if cmd is None else int(cmd.t_ns.size)}
    _, lat, _, trans = command_latencies(flight, rid, received)
    if cmd is None or trans.size == 0:
        return out | {"latency_ms": None, "transport_ms": None}
    return out | {
        "latency_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99), "max": nanmax(lat), "n": int(lat.size)},
        "transport_ms": {"p50": pct(trans, 50), "p99": pct(trans, 99)},
        "modes": {m: int((cmd.mode == m).sum()) for m in sorted(set(cmd.mode.tolist()))},
    }


_CODE = {st: i for i, st in enumerate(ROBOT_STATES)}
_HOLD_MODE = -1  # command mode "hold" before it is resolved


def state_timeline(flight: Flight, rid: str) -> list[tuple[int, str]]:
    """A robot's state over time [ns]: its status reports, refined by its commands (10 Hz, and sent at once
    on a stop or e-stop, so an e-stop shows before the next status). Mode "hold" is sent in IDLE, ARMED and
    HOLD: it counts as HOLD only after a RUNNING or HOLD status. ESTOP is latched (onboard.state): nothing
    after the first ESTOP counts."""
    t_parts, code_parts, src_parts = [], [], []
    st = flight.status.get(rid)
    if st is not None and st.t_ns.size:
        t_parts.append(st.t_ns)
        code_parts.append(np.array([_CODE.get(x, -2) for x in st.state.tolist()], dtype=np.int64))
        src_parts.append(np.zeros(st.t_ns.size, dtype=np.int8))
    cmd = flight.commands.get(rid)
    if cmd is not None and cmd.t_ns.size:
        modes = {
            "run": _CODE["RUNNING"],
            "stop": _CODE["STOPPED"],
            "estop": _CODE["ESTOP"],
            "hold": _HOLD_MODE,
        }
        uniq, inv = np.unique(cmd.mode, return_inverse=True)
        t_parts.append(cmd.t_ns)
        code_parts.append(
            np.array([modes.get(m, -2) for m in uniq.tolist()], dtype=np.int64)[inv.reshape(-1)]
        )
        src_parts.append(np.ones(cmd.t_ns.size, dtype=np.int8))
    if not t_parts:
        return []
    t = np.concatenate(t_parts)
    code = np.concatenate(code_parts)
    src = np.concatenate(src_parts)
    order = np.lexsort((src, t))  # by time, a status before a command sent at the same instant
    t, code, src = t[order], code[order], src[order]
    is_status = src == 0
    last_status = np.maximum.accumulate(np.where(is_status, np.arange(t.size), -1))
    prior = np.where(last_status >= 0, code[np.maximum(last_status, 0)], -2)
    hold = code == _HOLD_MODE
    code = np.where(
        hold, np.where((prior == _CODE["RUNNING"]) | (prior == _CODE["HOLD"]), _CODE["HOLD"], -2), code
    )
    keep = code >= 0
    t, code = t[keep], code[keep]
    estop = np.flatnonzero(code == _CODE["ESTOP"])
    if estop.size:
        t, code = t[: estop[0] + 1], code[: estop[0] + 1]
    change = np.concatenate([[True], code[1:] != code[:-1]])
    return [(int(a), ROBOT_STATES[c]) for a, c in zip(t[change].tolist(), code[change].tolist(), strict=True)]


def episodes(flight: Flight, robot_ids: Iterable[str], t0_ns: int, t_end_ns: int) -> list[dict[str, Any]]:
    """HOLD and ESTOP episodes of every robot from its state timeline."""
    out = []
    for rid in robot_ids:
        timeline = state_timeline(flight, rid)
        for j, (a, s) in enumerate(timeline):
            if s not in STOPPED_STATES:
                continue
            b = timeline[j + 1][0] if j + 1 < len(timeline) else None
            stop = b if b is not None else t_end_ns
            out.append(
                {
                    "robot": rid,
                    "state": s,
                    "start_s": (a - t0_ns) * 1e-9,
                    "end_s": None if b is None else (b - t0_ns) * 1e-9,
                    "duration_s": max(0.0, (stop - a) * 1e-9),
                    "open": b is None,  # still in that state when the file ends
                }
            )
    out.sort(key=lambda e: (e["start_s"], e["robot"]))
    return out


def group_error_summary(fa: FrameAnalysis, setup: Setup, v: Verdict) -> dict[str, Any]:
    """Per target: radius and spacing error [m], mean over the mission window and at its end."""
    lo = 0 if v.start_s is None else int(np.searchsorted(fa.t_s, v.start_s, "left"))
    hi = fa.t_s.size if v.end_s is None else int(np.searchsorted(fa.t_s, v.end_s, "right"))
    last = v.success_frame if v.success_frame is not None else (hi - 1 if hi > lo else None)
    out = {}
    for k, tid in enumerate(setup.target_ids):
        r = fa.radius_err_m[lo:hi, k]
        s = fa.spacing_err_m[lo:hi, k]
        out[tid] = {
            "radius_err_m_mean": float(np.nanmean(r)) if np.isfinite(r).any() else None,
            "radius_err_m_end": None if last is None else float(fa.radius_err_m[last, k]),
            "spacing_err_m_mean": float(np.nanmean(s)) if np.isfinite(s).any() else None,
            "spacing_err_m_end": None if last is None else float(fa.spacing_err_m[last, k]),
        }
    return out
