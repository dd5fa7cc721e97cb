"""The readable report `meca log review` prints (`format_report`): plain text that fits 110 columns."""

from __future__ import annotations

from ground.flightlog.review import Review


def _yn(x: bool | None) -> str:
    return "?" if x is None else ("yes" if x else "no")


def _f(x: float | None, fmt: str = ".3f", none: str = "-") -> str:
    return none if x is None else format(x, fmt)


def _s(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} s"


def format_report(r: Review) -> str:
    """The readable report `meca log review` prints (plain text, fits 110 columns)."""
    lines: list[str] = []
    add = lines.append
    state = "complete" if r.complete else ("recovered" if r.recovery else "INCOMPLETE (truncated)")
    add(f"flight    {r.file}  ({state})")
    add(
        f"          {r.duration_s:.2f} s recorded, fleet {r.fleet or '?'}, {len(r.robots)} robots, "
        f"targets {' '.join(r.targets) or '-'}, obstacles {' '.join(r.obstacles) or '-'}"
    )
    sha = r.model_sha256 or "(not recorded)"
    if r.model_sha256_reported and r.model_sha256_reported != [r.model_sha256]:
        rep = f"robots report {', '.join(s[:12] for s in r.model_sha256_reported)}"
    elif r.model_sha256_reported:
        rep = "the robots report the same"
    else:
        rep = "no robot reported one"
    add(f"model     sha256 {sha} ({rep})")
    add("          times below: seconds since the mission started (negative: before)")
    for v in r.missions:
        add("")
        add(
            f"mission   {v.mission_id or '(unnamed)'}  criterion {v.criterion}, rho {r.rho_m:g} m, "
            f"D_thred {r.d_thred_m:g} m"
        )
        if v.live is not None:
            lv = v.live
            add(
                f"  live    {lv['state']} after {_f(lv['elapsed_s'], '.2f', '?')} s "
                f"(paper {_yn(lv['success_paper'])}, strict {_yn(lv['success_strict'])}): {lv['reason']}"
            )
        else:
            add("  live    no verdict in the file")
        agree = {True: "agrees with the live verdict", False: "DISAGREES with the live verdict", None: ""}[
            v.agree
        ]
        add(f"  review  {v.review_state} (paper {_yn(v.outcome)}, strict {_yn(v.outcome_strict)})  {agree}")
        if v.first_success_s is not None and v.start_s is not None:
            add(
                f"          {v.criterion} first held at {v.first_success_s - v.start_s:.2f} s into the mission "
                f"(longest {v.longest_success_s:.2f} s, {v.support})"
            )
        if v.live_checks:
            add(
                f"          live flags reproduced on {v.live_checks['reproduced']}/{v.live_checks['states']} "
                "mission states"
            )
        if v.time_to_encircle_s:
            parts = [
                f"{t}: paper {_s(v.time_to_encircle_s['paper'].get(t))}, "
                f"strict {_s(v.time_to_encircle_s['strict'].get(t))}"
                for t in r.targets
            ]
            add(f"  encircle {'   '.join(parts)}")
        for d in v.disagreements:
            add(f"  DISAGREE {d}")
        for n in v.notes:
            add(f"  note    {n}")
    if r.group_errors:
        add("")
        add("groups    target  robots            radius err mean/end [m]   spacing err mean/end [m]")
        if r.frames is not None and not r.frames.groups_every_frame:
            add(
                "          (assignment on the frames success is possible on and once per policy period, held between)"
            )
        members: dict[str, list[str]] = {}
        for rb in r.robots:
            if rb["group"]:
                members.setdefault(rb["group"], []).append(rb["id"])
        for t, e in r.group_errors.items():
            add(
                f"          {t:<7} {' '.join(members.get(t, [])):<17} "
                f"{_f(e['radius_err_m_mean'])} / {_f(e['radius_err_m_end']):<15} "
                f"{_f(e['spacing_err_m_mean'])} / {_f(e['spacing_err_m_end'])}"
            )
    add("")
    kinds = ("robot_robot", "robot_obstacle", "robot_target")
    parts = []
    for k in kinds:
        c = r.closest.get(k)
        where = "" if c is None else f" ({c['a']}-{c['b']} at {c['t_s']:.2f} s)"
        parts.append(f"{k.replace('_', '-')} {_f(r.min_separation_by_kind_m.get(k), '.4f')} m{where}")
    add(f"min gap   {parts[0]}")
    for p in parts[1:]:
        add(f"          {p}")
    n_contacts = len(r.contact_events)
    by_kind = ", ".join(f"{k.replace('_', '-')} {r.contacts.get(k, 0)}" for k in kinds)
    add(
        f"contacts  {n_contacts} in the mocap frames ({by_kind})"
        + ("" if n_contacts else ": no surface gap below 0 in any frame")
    )
    for e in r.contact_events[:12]:
        add(
            f"          {e['kind']:<14} {e['a']}-{e['b']} at {e['t_s']:.2f} s for {e['duration_s']:.2f} s, "
            f"min gap {e['min_gap_m'] * 1e3:.1f} mm" + ("" if e["in_mission"] else " (outside the mission)")
        )
    if n_contacts > 12:
        add(f"          ... {n_contacts - 12} more (--json lists them all)")
    m = r.mocap
    add(
        f"mocap     {m['frames']} frames, {_f(m['rate_hz'], '.1f')} Hz, {m['frames_missing']} missing in "
        f"{m['seq_gaps']} seq gaps, longest interval {_f(m['longest_gap_s'] and m['longest_gap_s'] * 1e3, '.0f')} ms, "
        f"bridge->recorder p99 {_f(m['recv_delay_ms_p99'], '.1f')} ms"
    )
    for b, info in m["bodies_lost"].items():
        add(
            f"          {b}: {info['absent_frames'] + info['invalid_frames']} frames lost in {info['episodes']} "
            f"episodes (longest {info['longest_s']:.2f} s, first at {info['first_s']:.2f} s)"
        )
    if m["bodies_never_seen"]:
        add(f"          never seen: {', '.join(m['bodies_never_seen'])}")
    add("")
    add(
        "robots    id    group  path [m]  min gap robot/target/obstacle [m]  frame->cmd p50/p99  "
        "transport p99  states"
    )
    for rb in r.robots:
        g = rb["min_gap_m"]
        lat = rb.get("latency_ms") or {}
        tr = rb.get("transport_ms") or {}
        gaps = f"{_f(g['robot'])}/{_f(g['target'])}/{_f(g['obstacle'])}"
        lats = f"{_f(lat.get('p50'), '.1f')}/{_f(lat.get('p99'), '.1f')}"
        add(
            f"          {rb['id']:<5} {rb['group'] or '-':<6} {rb['path_length_m']:>8.2f}  {gaps:<34} "
            f"{lats:<19} {_f(tr.get('p99'), '.1f'):<14} {' '.join(rb['states'])}"
        )
    add(
        "          frame->cmd [ms]: capture of the newest mocap frame -> its command received by the recorder"
    )
    add("          transport [ms]: the command's stamp at the agent -> received by the recorder")
    if r.episodes:
        add("episodes  " + (f"{len(r.episodes)} HOLD/ESTOP episodes"))
        for e in r.episodes[:12]:
            until = "the end of the file" if e["open"] else f"{e['end_s']:.2f} s"
            add(
                f"          {e['robot']:<5} {e['state']:<5} from {e['start_s']:.2f} s until {until} "
                f"({e['duration_s']:.2f} s)"
            )
        if len(r.episodes) > 12:
            add(f"          ... {len(r.episodes) - 12} more")
    else:
        add("episodes  no HOLD or ESTOP")
    for ev in r.events[:8]:
        add(f"event     {ev['t_s']:.2f} s {ev['level']}: {ev['message']}")
    if r.rejected:
        add(
            "rejected  "
            + ", ".join(f"{t}: {n}" for t, n in r.rejected.items())
            + " (kept raw: failed strict decoding)"
        )
    for w in r.warnings:
        add(f"WARNING   {w}")
    return "\n".join(lines)
