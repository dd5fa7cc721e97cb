"""The missions of a flight and their verdicts: the outcome recomputed from the recorded frames and compared
with the live verdict.

Outcome (`Verdict.outcome`, `outcome_strict`): within the mission's window (RUNNING until the live terminal
state, or the end of the file) the mission's criterion, on the frames of `ground.flightlog.analysis`, either
never holds (failure), holds longer than the longest interval between two live checks plus SAMPLING_SLACK_S
(success: the live judge checks the newest frame once per policy period, later when the ground station's loop
runs late, which the spacing of the recorded mission states shows; any check sees such a success), or holds
only for shorter moments ("transient"): whether a check sees those depends on its phase, so the review takes
the live verdict there and says so. The other criterion is read, as live, on the frame the mission succeeded
on. The live verdict is the first terminal MissionState on `keys.mission_state`; every disagreement is listed.
Each RUNNING MissionState's flags are also checked against the frames the live judge may have judged for it
(`live_checks`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ground.flightlog.analysis import FrameAnalysis, true_runs
from ground.flightlog.flight import Flight
from ground.flightlog.setup import Setup
from onboard import protocol
from onboard.messages import MISSION_TERMINAL_STATES
from onboard.spec import STALE_FRAME_PERIODS

SAMPLING_SLACK_S = 0.03  # a live check comes every policy period plus up to one 10 ms loop and one frame late


@dataclass
class MissionWindow:
    """One mission of the file: its id, when it ran [ns, recording clock] and its live verdict."""

    mission_id: str
    start_ns: int | None
    end_ns: int | None  # the live terminal transition; None when the file ends first
    criterion: str
    time_limit_s: float | None
    live: protocol.MissionState | None  # the first terminal MissionState
    states: list[protocol.MissionState]


def mission_windows(flight: Flight, setup: Setup) -> list[MissionWindow]:
    """The missions of the file from the MissionState messages (or, without them, from the signed start/stop
    commands), in order."""
    by_id: dict[str, list[protocol.MissionState]] = {}
    for _log, st in flight.mission_states:
        if st.mission_id:
            by_id.setdefault(st.mission_id, []).append(st)
    out = []
    for mid, states in by_id.items():
        start = end = None
        live = None
        for st in states:
            if start is None and st.state == "RUNNING":
                start = st.t_ns - round((st.elapsed_s or 0.0) * 1e9)
            if st.state in MISSION_TERMINAL_STATES:
                live = st
                if start is not None and st.elapsed_s is not None:
                    end = start + round(st.elapsed_s * 1e9)
                else:
                    end = st.t_ns
                break
        out.append(MissionWindow(mid, start, end, states[0].criterion, states[0].time_limit_s, live, states))
    if out:
        return out
    # No mission state (e.g. `meca log record` beside a `meca mission start`): the signed commands.
    start = end = None
    mid = ""
    for _log, cmd in sorted(
        ((lg, c) for lg, c in flight.mission_commands if c is not None), key=lambda x: x[1].t_ns
    ):
        if cmd.kind == "start" and start is None:
            start, mid = cmd.t_ns, cmd.mission_id
        elif cmd.kind in ("stop", "estop") and start is not None and end is None and cmd.mission_id == mid:
            end = cmd.t_ns
    if start is not None:
        return [MissionWindow(mid, start, end, setup.criterion, setup.time_limit_s, None, [])]
    return []


@dataclass
class Verdict:
    """The review's outcome of one mission and how it compares with the live one (module docstring)."""

    mission_id: str
    criterion: str
    start_s: float | None
    end_s: float | None
    review_state: str  # SUCCEEDED, TIMED_OUT, ABORTED, INCOMPLETE (the file ends first), NOT_RUN
    outcome: bool | None  # paper success, as the live verdict defines it
    outcome_strict: bool | None
    support: str  # for the mission's criterion: sustained, transient or none
    first_success_s: float | None  # first frame meeting the mission's criterion
    success_frame: int | None  # the frame the mission succeeded on (review's choice)
    longest_success_s: float
    time_to_encircle_s: dict[str, dict[str, float | None]]
    live: dict[str, Any] | None
    agree: bool | None
    disagreements: list[str]
    notes: list[str]
    live_checks: dict[str, int]


def judge_mission(w: MissionWindow, fa: FrameAnalysis, setup: Setup, t0_ns: int) -> Verdict:
    """Recompute the mission's outcome from the frames inside its window and compare it with the live one."""
    crit = w.criterion if w.criterion in protocol.SUCCESS_CRITERIA else "paper"
    other = "strict" if crit == "paper" else "paper"
    flags = {
        "paper": fa.success_paper.all(axis=1) & fa.tracked,
        "strict": fa.success_strict.all(axis=1) & fa.tracked,
    }
    per_target = {"paper": fa.success_paper, "strict": fa.success_strict}
    t_ns = np.round(fa.t_s * 1e9).astype(np.int64) + t0_ns
    live = w.live
    notes: list[str] = []
    dis: list[str] = []

    def rel(ns: int | None) -> float | None:
        return None if ns is None else (ns - t0_ns) * 1e-9

    if w.start_ns is None:
        return Verdict(
            w.mission_id,
            crit,
            None,
            rel(w.end_ns),
            "NOT_RUN",
            False,
            False,
            "none",
            None,
            None,
            0.0,
            {},
            _live_dict(live),
            None if live is None else (live.state != "SUCCEEDED"),
            [],
            ["the mission never ran (no RUNNING state)"],
            {},
        )
    lo = int(np.searchsorted(t_ns, w.start_ns, "left"))
    end = w.end_ns if w.end_ns is not None else (int(t_ns[-1]) if t_ns.size else w.start_ns)
    hi = int(np.searchsorted(t_ns, end, "right"))
    period = setup.policy_period_s
    ok = flags[crit][lo:hi]
    runs = true_runs(ok)
    stop_t = np.append(fa.t_s[lo:hi], fa.t_s[hi - 1] if hi > lo else 0.0)  # a run lasts until the next frame
    durations = [
        float(stop_t[b] - stop_t[a]) if b < hi - lo else float(stop_t[b - 1] - stop_t[a]) for a, b in runs
    ]
    longest = max(durations, default=0.0)
    # A success that outlasts the longest interval between two live checks cannot have been missed. The checks
    # run once per policy period, later when the ground station's loop is starved (a loaded machine): the
    # mission states are published from the same loop, so their spacing shows the intervals that occurred.
    running = np.array([st.t_ns for st in w.states if st.state == "RUNNING"], dtype=np.int64)
    gaps = np.diff(running) * 1e-9 if running.size > 1 else np.zeros(0)
    need = max(period, float(gaps.max()) if gaps.size else 0.0) + SAMPLING_SLACK_S
    support = "none" if not runs else ("sustained" if longest >= need else "transient")
    first = lo + runs[0][0] if runs else None
    live_success = None if live is None else live.state == "SUCCEEDED"
    if support == "sustained":
        review_ok = True
    elif support == "none":
        review_ok = False
    else:
        review_ok = live_success if live_success is not None else True
        notes.append(
            f"the {crit} criterion held only for moments shorter than the live judge's check interval (longest "
            f"{longest * 1e3:.0f} ms, checks up to {(need - SAMPLING_SLACK_S) * 1e3:.0f} ms apart): a check "
            f"may or may not see them, so the review follows the live judge here"
            + ("" if live_success is not None else " (no live verdict: counted as success)")
        )
    # The frame the mission succeeded on: the live judge's (the newest frame at its success, for which a
    # frame meeting the criterion within SAMPLING_SLACK_S before it stands in), else the first success frame.
    frame = None
    ambiguous = False
    if review_ok and runs:
        if live_success and w.end_ns is not None:
            cand = np.flatnonzero(ok & (t_ns[lo:hi] >= w.end_ns - round((SAMPLING_SLACK_S + period) * 1e9)))
            if cand.size:
                frame = lo + int(cand[-1])
                vals = set(flags[other][lo + cand].tolist())
                ambiguous = len(vals) > 1
        if frame is None:
            frame = first
    other_ok = bool(flags[other][frame]) if frame is not None else False
    if ambiguous and live is not None:
        live_other = live.success_paper if other == "paper" else live.success_strict
        notes.append(
            f"the {other} criterion changes between the frames the live judge may have used at its success: "
            f"the review follows the live flag ({live_other})"
        )
        other_ok = bool(live_other)
    outcome = {crit: bool(review_ok), other: bool(review_ok and other_ok)}
    # Review state
    if review_ok:
        state = "SUCCEEDED"
    elif live is not None and live.state in ("ABORTED", "TIMED_OUT"):
        state = live.state
    elif w.end_ns is None:
        state = "INCOMPLETE"
        notes.append("the file ends before the mission did (no terminal mission state)")
    else:
        state = "ABORTED"
    # Agreement
    agree = None
    if live is not None:
        if support == "sustained" and not live_success:
            dis.append(
                f"the {crit} criterion held for {longest:.2f} s from t={fa.t_s[first]:.2f} s in the recorded "
                f"frames, but the live verdict is {live.state} ({live.reason})"
            )
        if support == "none" and live_success:
            dis.append(
                f"live {live.state} at t={rel(w.end_ns):.2f} s, but no recorded frame of the mission meets the "
                f"{crit} criterion"
            )
        live_other = bool(live_success and (live.success_paper if other == "paper" else live.success_strict))
        if review_ok == live_success and outcome[other] != live_other:
            dis.append(
                f"on the frame the mission succeeded on, the {other} criterion is {outcome[other]} in the "
                f"review but {live_other} live"
            )
        agree = not dis
        if live_success and first is not None and w.end_ns is not None:
            lead = (w.end_ns - t_ns[first]) * 1e-9
            if lead > period + SAMPLING_SLACK_S:
                notes.append(
                    f"the recorded frames first meet the {crit} criterion {lead:.2f} s before the live judge "
                    f"saw it (it checks the newest frame once per {period:g} s)"
                )
    elif w.mission_id or w.start_ns is not None:
        notes.append("no terminal mission state in the file: there is no live verdict to compare with")
    # Time to encircle each target: the first frame of the window where its group meets each criterion.
    tte: dict[str, dict[str, float | None]] = {}
    for c in ("paper", "strict"):
        tte[c] = {}
        for kk, tid in enumerate(setup.target_ids):
            hit = np.flatnonzero(per_target[c][lo:hi, kk] & fa.tracked[lo:hi])
            tte[c][tid] = None if not hit.size else round(float(fa.t_s[lo + hit[0]] - rel(w.start_ns)), 3)
    return Verdict(
        mission_id=w.mission_id,
        criterion=crit,
        start_s=rel(w.start_ns),
        end_s=rel(w.end_ns),
        review_state=state,
        outcome=outcome["paper"],
        outcome_strict=outcome["strict"],
        support=support,
        first_success_s=None if first is None else float(fa.t_s[first]),
        success_frame=frame,
        longest_success_s=longest,
        time_to_encircle_s=tte,
        live=_live_dict(live),
        agree=agree,
        disagreements=dis,
        notes=notes,
        live_checks=_live_checks(w, fa, t_ns, period),
    )


def _live_dict(st: protocol.MissionState | None) -> dict[str, Any] | None:
    if st is None:
        return None
    ok = st.state == "SUCCEEDED"
    return {
        "state": st.state,
        "success_paper": bool(ok and st.success_paper),
        "success_strict": bool(ok and st.success_strict),
        "elapsed_s": st.elapsed_s,
        "criterion": st.criterion,
        "reason": st.reason,
    }


def _live_checks(w: MissionWindow, fa: FrameAnalysis, t_ns: np.ndarray, period: float) -> dict[str, int]:
    """Each RUNNING (or first terminal) MissionState's (paper, strict) flags against the review's flags on the
    frames the live judge may have judged for it (captured within STALE_FRAME_PERIODS policy periods before it,
    ground.mission): `reproduced` when one of them has both flags (or, with none, both false: the live judge
    then had no fresh frame)."""
    states = [st for st in w.states if st.state == "RUNNING" or st is w.live]
    if not states:
        return {"states": 0, "reproduced": 0}
    paper = fa.success_paper.all(axis=1) & fa.tracked
    strict = fa.success_strict.all(axis=1) & fa.tracked
    code = paper.astype(np.int64) * 2 + strict  # 0..3
    cum = np.zeros((4, code.size + 1), dtype=np.int64)
    for c in range(4):
        cum[c, 1:] = np.cumsum(code == c)
    st_t = np.array([st.t_ns for st in states], dtype=np.int64)
    want = np.array([int(st.success_paper) * 2 + int(st.success_strict) for st in states], dtype=np.int64)
    span = round((STALE_FRAME_PERIODS * period + SAMPLING_SLACK_S) * 1e9)
    a = np.searchsorted(t_ns, st_t - span, "left")
    b = np.searchsorted(t_ns, st_t, "right")
    hits = cum[want, b] - cum[want, a]
    ok = np.where(a == b, want == 0, hits > 0)
    return {"states": len(states), "reproduced": int(ok.sum())}
