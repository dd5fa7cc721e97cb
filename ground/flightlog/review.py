"""Post-flight review of an MCAP flight log (`meca log review`): the mission outcome recomputed with sim.task and
checked against the live verdict (`ground.flightlog.verdicts`), distances and contacts, mocap health, command
latency, HOLD/ESTOP episodes (`ground.flightlog.metrics`); `review` gathers them into a `Review`.

Times: every `*_s` time in the review is seconds since the mission started RUNNING (negative before it; the
first mocap frame when no mission ran), on the recording's clock; `duration_s` is the span of the recording.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ground.flightlog import metrics
from ground.flightlog.analysis import FrameAnalysis, analyse_frames
from ground.flightlog.flight import Flight, ReviewError, read_flight
from ground.flightlog.setup import Setup, flight_setup
from ground.flightlog.verdicts import MissionWindow, Verdict, judge_mission, mission_windows
from onboard import protocol


@dataclass
class Review:
    """Everything `meca log review` reports (`to_json` for scripts, `format_report` for people).

    `frames` (FrameAnalysis) and `flight` stay in memory for the plots and are not part of the JSON.
    """

    file: str
    duration_s: float
    fleet: str | None
    model_sha256: str
    model_sha256_reported: list[str]
    robots: list[dict[str, Any]]
    targets: list[str]
    obstacles: list[str]
    criterion: str
    rho_m: float
    d_thred_m: float
    t0_ns: int
    mission: Verdict | None
    missions: list[Verdict]
    group_errors: dict[str, Any]
    min_separation_m: float | None
    min_separation_by_kind_m: dict[str, float | None]
    closest: dict[str, dict[str, Any] | None]
    contacts: dict[str, int]
    contact_events: list[dict[str, Any]]
    mocap: dict[str, Any]
    latency_ms_p50: float | None
    latency_ms_p99: float | None
    transport_ms_p99: float | None
    episodes: list[dict[str, Any]]
    topics: dict[str, int]
    rejected: dict[str, int]
    events: list[dict[str, Any]]
    warnings: list[str]
    recovery: dict[str, Any] | None
    complete: bool
    review_s: float = 0.0
    frames: FrameAnalysis | None = field(default=None, repr=False)
    flight: Flight | None = field(default=None, repr=False)
    setup: Setup | None = field(default=None, repr=False)

    @property
    def outcome(self) -> bool | None:
        return None if self.mission is None else self.mission.outcome

    @property
    def outcome_strict(self) -> bool | None:
        return None if self.mission is None else self.mission.outcome_strict

    def to_json(self) -> dict[str, Any]:
        """The review as plain JSON data (the `--json` output)."""
        m = self.mission
        out: dict[str, Any] = {
            "file": self.file,
            "duration_s": round(self.duration_s, 3),
            "fleet": self.fleet,
            "model_sha256": self.model_sha256,
            "model_sha256_reported": self.model_sha256_reported,
            "mission_id": None if m is None else m.mission_id,
            "criterion": self.criterion,
            "outcome": self.outcome,
            "outcome_strict": self.outcome_strict,
            "review_state": None if m is None else m.review_state,
            "live": None if m is None else m.live,
            "agree": None if m is None else m.agree,
            "disagreements": [] if m is None else m.disagreements,
            "notes": [] if m is None else m.notes,
            "mission_start_s": None if m is None else m.start_s,
            "mission_end_s": None if m is None else m.end_s,
            "first_success_s": None if m is None else m.first_success_s,
            "time_to_encircle_s": {} if m is None else m.time_to_encircle_s,
            "live_checks": {} if m is None else m.live_checks,
            "robots": self.robots,
            "targets": self.targets,
            "obstacles": self.obstacles,
            "rho_m": self.rho_m,
            "d_thred_m": self.d_thred_m,
            "group_errors": self.group_errors,
            "min_separation_m": self.min_separation_m,
            "min_separation_by_kind_m": self.min_separation_by_kind_m,
            "closest": self.closest,
            "contacts": self.contacts,
            "contact_events": self.contact_events,
            "mocap": self.mocap,
            "latency_ms_p50": self.latency_ms_p50,
            "latency_ms_p99": self.latency_ms_p99,
            "transport_ms_p99": self.transport_ms_p99,
            "episodes": self.episodes,
            "topics": self.topics,
            "rejected": self.rejected,
            "events": self.events,
            "warnings": self.warnings,
            "complete": self.complete,
            "recovery": self.recovery,
            "missions": [_verdict_json(v) for v in self.missions],
            "assignment_every_frame": None if self.frames is None else self.frames.groups_every_frame,
            "review_s": round(self.review_s, 3),
        }
        return _finite(out)


def _verdict_json(v: Verdict) -> dict[str, Any]:
    d = asdict(v)
    d.pop("success_frame")
    return d


def _finite(obj: Any) -> Any:
    """JSON-safe: numpy scalars to Python, NaN and inf to None, floats rounded to 6 digits."""
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return round(x, 6) if math.isfinite(x) else None
    return obj


def review(source: str | os.PathLike[str] | Flight) -> Review:
    """Review one flight log (path or a Flight from `read_flight`): its setup, the per-frame analysis, the
    verdict of each mission and the measurements, gathered into a Review."""
    t_start = time.perf_counter()
    flight = source if isinstance(source, Flight) else read_flight(source)
    warnings = list(flight.warnings)
    if flight.mocap is None or flight.mocap.t_ns.size == 0:
        raise ReviewError(
            f"{flight.path}: no mocap frames in the file (topics: {', '.join(sorted(flight.counts)) or 'none'})"
        )
    setup = flight_setup(flight, warnings)
    windows = mission_windows(flight, setup)
    mocap = flight.mocap
    t0_ns = next((w.start_ns for w in windows if w.start_ns is not None), int(mocap.t_ns[0]))
    if not windows:
        warnings.append(
            "no mission state or start command in the file: outcome judged over the whole recording"
        )
        windows = [MissionWindow("", int(mocap.t_ns[0]), None, setup.criterion, setup.time_limit_s, None, [])]
    fa = analyse_frames(mocap, setup, t0_ns)
    verdicts = [judge_mission(w, fa, setup, t0_ns) for w in windows]
    main = next((v for v in reversed(verdicts) if v.start_s is not None), verdicts[-1])
    window = (
        None if main.start_s is None else (main.start_s, main.end_s if main.end_s is not None else math.inf)
    )

    events = metrics.contact_events(fa, setup, window)
    contacts = {
        k: sum(e["kind"] == k for e in events) for k in ("robot_robot", "robot_obstacle", "robot_target")
    }
    by_kind = {
        "robot_robot": metrics.nanmin(fa.gap_rr),
        "robot_obstacle": metrics.nanmin(fa.gap_ro),
        "robot_target": metrics.nanmin(fa.gap_rt),
    }
    rid, tid, oid = setup.robot_ids, setup.target_ids, setup.obstacle_ids
    closest = {
        "robot_robot": metrics.closest(fa.gap_rr, fa, [(rid[i], rid[j]) for i, j in fa.pairs]),
        "robot_target": metrics.closest(
            fa.gap_rt.reshape(fa.gap_rt.shape[0], -1), fa, [(r, t) for r in rid for t in tid]
        ),
        "robot_obstacle": metrics.closest(
            fa.gap_ro.reshape(fa.gap_ro.shape[0], -1), fa, [(r, o) for r in rid for o in oid]
        ),
    }
    sep = [v for v in (by_kind["robot_robot"], by_kind["robot_obstacle"]) if v is not None]

    t_end_ns = flight.last_log_ns if flight.last_log_ns is not None else int(mocap.t_ns[-1])
    episodes = metrics.episodes(flight, setup.robot_ids, t0_ns, t_end_ns)
    robots = []
    reported: set[str] = set()
    final_groups = fa.groups[main.success_frame] if main.success_frame is not None else None
    if final_groups is None:
        tracked = np.flatnonzero(fa.tracked)
        final_groups = fa.groups[tracked[-1]] if tracked.size else None
    received = metrics.received_frames(mocap)
    # Per robot, for all robots at once: path length (each robot's steps in a row, summed as one array) and the
    # smallest gap of each kind (minima over frames, then over the robot's pairs).
    xs, ys = (np.ascontiguousarray(fa.robots[..., c].T) for c in (0, 1))  # (N, F)
    path = np.nansum(np.hypot(np.diff(xs, axis=1), np.diff(ys, axis=1)), axis=1)
    gap_min = {
        name: metrics.column_min(g) for name, g in (("rr", fa.gap_rr), ("rt", fa.gap_rt), ("ro", fa.gap_ro))
    }
    for i, r in enumerate(rid):
        lat = metrics.robot_latencies(flight, r, received)
        st = flight.status.get(r)
        if st is not None:
            reported |= st.model_sha256
        pair_cols = [p_ for p_, (a, b) in enumerate(fa.pairs) if i in (a, b)]
        robots.append(
            {
                "id": r,
                "radius_m": setup.radii_m.get(r),
                "group": None if final_groups is None or final_groups[i] < 0 else tid[int(final_groups[i])],
                "path_length_m": float(path[i]),
                "min_gap_m": {
                    "robot": metrics.nanmin(gap_min["rr"][pair_cols]) if pair_cols else None,
                    "target": metrics.nanmin(gap_min["rt"][i]),
                    "obstacle": metrics.nanmin(gap_min["ro"][i]),
                },
                **lat,
                "statuses": 0 if st is None else int(st.t_ns.size),
                # the states it reported, in the state machine's order (IDLE, ARMED, RUNNING, ...)
                "states": []
                if st is None
                else [s for s in protocol.ROBOT_STATES if s in set(st.state.tolist())],
                "hold_s": sum(e["duration_s"] for e in episodes if e["robot"] == r and e["state"] == "HOLD"),
                "estop_s": sum(
                    e["duration_s"] for e in episodes if e["robot"] == r and e["state"] == "ESTOP"
                ),
                "inference_us_p99_max": None if st is None else metrics.nanmax(st.latency_p99_us),
                "mocap_age_ms_max": None if st is None else metrics.nanmax(st.mocap_age_ms),
                "dropped": None if st is None else st.dropped,
                "malformed": None if st is None else st.malformed,
                "auth_rejected": None if st is None else st.auth_rejected,
            }
        )
        if st is None:
            warnings.append(f"no status messages from {r} (its agent did not run, or they were not recorded)")
        if lat["commands"] == 0:
            warnings.append(f"no commands from {r}")
    if setup.model_sha256 and reported and reported != {setup.model_sha256}:
        warnings.append(
            f"the robots report model sha256 {', '.join(sorted(reported))}, the flight's metadata says "
            f"{setup.model_sha256}"
        )
    lats = [r["latency_ms"] for r in robots if r.get("latency_ms")]
    trans = [r["transport_ms"] for r in robots if r.get("transport_ms")]
    group_errors = metrics.group_error_summary(fa, setup, main)
    first_log = flight.first_log_ns if flight.first_log_ns is not None else int(mocap.t_ns[0])
    out = Review(
        file=str(flight.path),
        duration_s=(t_end_ns - first_log) * 1e-9,
        fleet=flight.fleet,
        model_sha256=setup.model_sha256,
        model_sha256_reported=sorted(reported),
        robots=robots,
        targets=list(tid),
        obstacles=list(oid),
        criterion=main.criterion,
        rho_m=setup.rho_m,
        d_thred_m=setup.d_thred_m,
        t0_ns=t0_ns,
        mission=main,
        missions=verdicts,
        group_errors=group_errors,
        min_separation_m=min(sep) if sep else None,
        min_separation_by_kind_m=by_kind,
        closest=closest,
        contacts=contacts,
        contact_events=events,
        mocap=metrics.mocap_health(mocap, setup, t0_ns),
        latency_ms_p50=max((x["p50"] for x in lats if x["p50"] is not None), default=None),
        latency_ms_p99=max((x["p99"] for x in lats if x["p99"] is not None), default=None),
        transport_ms_p99=max((x["p99"] for x in trans if x["p99"] is not None), default=None),
        episodes=episodes,
        topics=dict(sorted(flight.counts.items())),
        rejected=dict(sorted(flight.rejected.items())),
        events=[
            {"t_s": (lg - t0_ns) * 1e-9, "level": lv, "message": msg}
            for lg, lv, msg in flight.events
            if lv in ("warning", "error", "fatal")
        ],
        warnings=warnings,
        recovery=flight.recovery,
        complete=flight.complete,
        frames=fa,
        flight=flight,
        setup=setup,
    )
    out.review_s = time.perf_counter() - t_start
    return out
