"""The review's figures (`meca log review --plot OUT.png`): the trajectory figure OUT.png and the time series
OUT_timeseries.png, drawn with matplotlib's Agg backend (no display needed).

OUT.png: the arena box, the obstacles, each target's path, each robot's path in its group's colour (the
group of the frame the mission succeeded on, else of the last tracked frame; faint outside the mission), and
at the moment of success (else the mission's end) every robot as a disc labelled with its id and a dashed rho
circle around every target; red crosses mark contacts, orange squares HOLD starts and magenta diamonds ESTOP
starts; a legend names each. Colours: `onboard.colours`, the table `meca sim render` draws with too.

OUT_timeseries.png, against seconds since the mission started: per group the mean radius error |dist - rho|
(shaded up to the worst member), the mean spacing error |gap - d| between cyclic neighbours, the smallest
surface gaps robot-robot / robot-obstacle / robot-target, and every robot's command latency (mocap capture to
command received); D_thred, 0 and D are drawn as reference lines, the mission's start and end and the success
moment as vertical lines and HOLD / ESTOP episodes as shaded spans; a key below the last panel explains the
vertical lines and the shading.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ground.flightlog.metrics import command_latencies
from ground.flightlog.review import Review
from onboard import colours, spec

MAX_POINTS = 4000  # per line: a 10-minute 100 Hz log has 60 000 frames, more than the figure's pixels


def timeseries_path(out: str | os.PathLike[str]) -> Path:
    """The time-series figure's path beside the trajectory figure: OUT.png -> OUT_timeseries.png."""
    out = Path(out)
    return out.with_name(f"{out.stem}_timeseries{out.suffix or '.png'}")


def _stride(n: int) -> int:
    return max(1, -(-n // MAX_POINTS))


def _colour(k: int) -> str:
    return colours.group_colour(k)


def plot_review(r: Review, out: str | os.PathLike[str], dpi: int = 110) -> tuple[Path, Path]:
    """Write the two figures of a Review (module docstring); returns (trajectory path, time-series path)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if r.frames is None or r.setup is None or r.flight is None:
        raise ValueError("plot_review needs a Review from review() (with its frames)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ts_out = timeseries_path(out)
    fig = _trajectory_figure(plt, r)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    fig = _timeseries_figure(plt, r)
    fig.savefig(ts_out, dpi=dpi)
    plt.close(fig)
    return out, ts_out


def _moment(r: Review) -> int | None:
    """The frame drawn with discs and rho circles: the success frame, else the mission's last frame."""
    fa, v = r.frames, r.mission
    if v is not None and v.success_frame is not None:
        return v.success_frame
    end = None if v is None else v.end_s
    idx = np.flatnonzero(fa.tracked & (fa.t_s <= (np.inf if end is None else end)))
    return int(idx[-1]) if idx.size else (fa.t_s.size - 1 if fa.t_s.size else None)


def _groups(r: Review, frame: int | None) -> np.ndarray:
    fa = r.frames
    n = fa.robots.shape[1]
    if frame is not None and (fa.groups[frame] >= 0).all():
        return fa.groups[frame]
    tracked = np.flatnonzero(fa.tracked)
    return fa.groups[tracked[-1]] if tracked.size else np.full(n, -1)


def _trajectory_figure(plt, r: Review):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Rectangle

    fa, setup, v = r.frames, r.setup, r.mission
    fig, ax = plt.subplots(figsize=(8.0, 7.4))
    frame = _moment(r)
    groups = _groups(r, frame)
    start = 0.0 if v is None or v.start_s is None else v.start_s
    end = np.inf if v is None or v.end_s is None else v.end_s
    inside = (fa.t_s >= start) & (fa.t_s <= end)
    step = _stride(fa.t_s.size)
    if setup.arena_m is not None:
        (x0, x1), (y0, y1) = setup.arena_m
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", lw=1.0, ec=colours.ARENA))
    for j, oid in enumerate(setup.obstacle_ids):
        p = fa.obstacles[:, j]
        ok = np.flatnonzero(np.isfinite(p[:, 0]))
        if ok.size:
            c = p[ok[0]]
            rad = setup.radii_m.get(oid, spec.OBSTACLE_RADIUS_M)
            ax.add_patch(Circle(c, rad, fc=colours.OBSTACLE_FACE, ec=colours.OBSTACLE_EDGE, lw=1.0, zorder=2))
            ax.annotate(oid, c, ha="center", va="center", fontsize=7, zorder=3)
    for k, tid in enumerate(setup.target_ids):
        p = fa.targets[::step, k]
        ax.plot(p[:, 0], p[:, 1], color=colours.TARGET, lw=1.4, ls=":", zorder=3)
        first = np.flatnonzero(np.isfinite(fa.targets[:, k, 0]))
        if first.size:
            ax.plot(*fa.targets[first[0], k], marker="s", ms=6, mfc="white", mec=colours.TARGET, zorder=4)
            ax.annotate(tid, fa.targets[first[0], k], xytext=(5, 5), textcoords="offset points", fontsize=8)
    for i in range(fa.robots.shape[1]):
        colour = _colour(int(groups[i]))
        p = fa.robots[:, i]
        faint = np.where(inside[:, None], np.nan, p)[::step]
        bold = np.where(inside[:, None], p, np.nan)[::step]
        ax.plot(faint[:, 0], faint[:, 1], color=colour, lw=0.8, alpha=0.3, zorder=3)
        ax.plot(bold[:, 0], bold[:, 1], color=colour, lw=1.2, zorder=3)
        first = np.flatnonzero(np.isfinite(p[:, 0]))
        if first.size:
            ax.plot(*p[first[0]], marker="o", ms=5, mfc="white", mec=colour, zorder=4)
            ax.annotate(
                setup.robot_ids[i], p[first[0]], xytext=(4, -9), textcoords="offset points", fontsize=7
            )
    if frame is not None:
        for k in range(fa.targets.shape[1]):
            c = fa.targets[frame, k]
            if np.isfinite(c).all():
                ax.add_patch(Circle(c, r.rho_m, fill=False, ls="--", lw=1.2, ec=_colour(k), zorder=5))
                rad = setup.radii_m.get(setup.target_ids[k], spec.TARGET_RADIUS_M)
                ax.add_patch(Circle(c, rad, fc=colours.TARGET, ec=colours.TARGET, zorder=6))
        for i in range(fa.robots.shape[1]):
            c = fa.robots[frame, i]
            if np.isfinite(c).all():
                rad = setup.radii_m.get(setup.robot_ids[i], spec.ROBOT_RADIUS_M)
                ax.add_patch(Circle(c, rad, fc=_colour(int(groups[i])), ec="k", lw=0.6, alpha=0.85, zorder=6))
                ax.annotate(
                    setup.robot_ids[i],
                    c,
                    xytext=(6, 5),
                    textcoords="offset points",
                    fontsize=7,
                    fontweight="bold",
                    color=_colour(int(groups[i])),
                    zorder=7,
                )
    for e in r.contact_events:
        ax.plot(*e["position_m"], marker="x", ms=9, mew=2.0, color=colours.CONTACT, zorder=8)
    marks = {"HOLD": ("s", colours.HOLD), "ESTOP": ("D", colours.ESTOP)}
    for e in r.episodes:
        i = setup.robot_ids.index(e["robot"]) if e["robot"] in setup.robot_ids else None
        if i is None:
            continue
        f = min(int(np.searchsorted(fa.t_s, e["start_s"])), fa.t_s.size - 1)
        p = fa.robots[f, i]
        if np.isfinite(p).all():
            m, col = marks[e["state"]]
            ax.plot(*p, marker=m, ms=8, mfc="none", mec=col, mew=1.8, zorder=9)
    handles = [
        Line2D([], [], color=_colour(k), lw=1.5, label=f"group of {t}")
        for k, t in enumerate(setup.target_ids)
    ]
    at = "success" if v is not None and v.success_frame is not None else "the end"
    handles += [
        Line2D([], [], color=colours.TARGET, ls=":", lw=1.4, label="target paths (square: start)"),
        Line2D([], [], color="0.4", ls="--", lw=1.0, label=f"rho = {r.rho_m:g} m at {at}"),
        Line2D([], [], marker="o", ls="", ms=5, mfc="white", mec="0.3", label="robot start"),
        Line2D([], [], marker="o", ls="", ms=8, mfc="0.6", mec="k", label=f"robot at {at} (id beside)"),
    ]
    if r.contact_events:
        handles.append(Line2D([], [], color=colours.CONTACT, marker="x", ls="", mew=2, label="contact"))
    for state, (m, col) in marks.items():
        if any(e["state"] == state for e in r.episodes):
            handles.append(Line2D([], [], color=col, marker=m, ls="", mfc="none", mew=1.8, label=state))
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.85)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title(f"{Path(r.file).name}\n{_headline(r)}", fontsize=9)
    fig.tight_layout()
    return fig


def _headline(r: Review) -> str:
    v = r.mission
    if v is None:
        return "no mission"
    live = "no live verdict" if v.live is None else f"live {v.live['state']}"
    yn = {True: "yes", False: "no", None: "?"}
    agree = {True: "agree", False: "DISAGREE", None: ""}[v.agree]
    return (
        f"review {v.review_state} (paper {yn[v.outcome]}, strict {yn[v.outcome_strict]}), {live} {agree}; "
        f"{len(r.contact_events)} contacts, min separation "
        + ("-" if r.min_separation_m is None else f"{r.min_separation_m * 1e3:.1f} mm")
    )


def _timeseries_figure(plt, r: Review):
    fa, setup, v = r.frames, r.setup, r.mission
    fig, axes = plt.subplots(4, 1, figsize=(10.0, 9.5), sharex=True)
    step = _stride(fa.t_s.size)
    t = fa.t_s[::step]
    ax_r, ax_s, ax_g, ax_l = axes
    for k, tid in enumerate(setup.target_ids):
        c = _colour(k)
        ax_r.plot(t, fa.radius_err_m[::step, k], color=c, lw=1.0, label=f"group of {tid}")
        ax_r.fill_between(
            t, fa.radius_err_m[::step, k], fa.radius_err_max_m[::step, k], color=c, alpha=0.15, lw=0
        )
        ax_s.plot(t, fa.spacing_err_m[::step, k], color=c, lw=1.0, label=f"group of {tid}")
        ax_s.fill_between(
            t, fa.spacing_err_m[::step, k], fa.spacing_err_max_m[::step, k], color=c, alpha=0.15, lw=0
        )
    for ax, name in ((ax_r, "radius error [m]"), (ax_s, "spacing error [m]")):
        ax.axhline(r.d_thred_m, color="k", lw=0.8, ls="--", label=f"D_thred = {r.d_thred_m:g} m")
        ax.set_ylabel(name)
        ax.set_ylim(bottom=0.0)
        ax.legend(loc="upper right", fontsize=7, ncol=3)

    def min_over(a: np.ndarray) -> np.ndarray:
        a = a.reshape(a.shape[0], -1)
        if a.shape[1] == 0:
            return np.full(a.shape[0], np.nan)
        with np.errstate(invalid="ignore"):
            return np.where(
                np.isfinite(a).any(axis=1), np.nanmin(np.where(np.isfinite(a), a, np.inf), axis=1), np.nan
            )

    for gap, name, colour in (
        (fa.gap_rr, "robot-robot", "tab:red"),
        (fa.gap_ro, "robot-obstacle", "tab:gray"),
        (fa.gap_rt, "robot-target", "tab:green"),
    ):
        ax_g.plot(t, min_over(gap)[::step], color=colour, lw=1.0, label=name)
    ax_g.axhline(0.0, color=colours.CONTACT, lw=0.9, label="0 (contact)")
    ax_g.axhline(spec.D_UNCOMFORTABLE_M, color="k", lw=0.8, ls=":", label=f"D = {spec.D_UNCOMFORTABLE_M:g} m")
    for e in r.contact_events:
        ax_g.plot(e["t_s"], e["min_gap_m"], marker="x", color=colours.CONTACT, ms=7, mew=1.8)
    ax_g.set_ylabel("smallest gap [m]")
    ax_g.legend(loc="upper right", fontsize=7, ncol=4)
    for i, rid in enumerate(setup.robot_ids):
        tl, lat, _, _ = command_latencies(r.flight, rid)
        if lat.size:
            ax_l.plot((tl - r.t0_ns) * 1e-9, lat, lw=0.7, marker=".", ms=2, color=f"C{i % 10}", label=rid)
    ax_l.set_ylabel("command latency [ms]")
    ax_l.set_ylim(bottom=0.0)
    if setup.robot_ids:
        ax_l.legend(loc="upper right", fontsize=7, ncol=min(len(setup.robot_ids), 10))
    ax_l.set_xlabel("t [s] since the mission started")
    spans = {"HOLD": colours.HOLD, "ESTOP": colours.ESTOP}
    t_last = float(fa.t_s[-1]) if fa.t_s.size else 0.0
    for ax in axes:
        ax.grid(True, lw=0.3, alpha=0.5)
        if v is not None and v.start_s is not None:
            ax.axvline(v.start_s, color="k", lw=0.8)
        if v is not None and v.end_s is not None:
            ax.axvline(v.end_s, color="k", lw=0.8, ls="--")
        if v is not None and v.success_frame is not None:
            ax.axvline(fa.t_s[v.success_frame], color=colours.SUCCESS, lw=1.2)
        for e in r.episodes:
            ax.axvspan(
                e["start_s"],
                e["end_s"] if e["end_s"] is not None else t_last,
                color=spans[e["state"]],
                alpha=0.12,
                lw=0,
            )
    axes[0].set_title(f"{Path(r.file).name}: {_headline(r)}", fontsize=9)
    fig.legend(
        handles=_timeseries_key(r, spans),
        loc="lower center",
        ncol=4,
        fontsize=7,
        frameon=False,
        title="lines and bands in every panel",
        title_fontsize=7,
    )
    fig.tight_layout(rect=(0.0, 0.055, 1.0, 1.0))  # room for the key below the last panel
    return fig


def _timeseries_key(r: Review, spans: dict[str, str]) -> list:
    """The key of the time-series figure: the mission's start, end and success lines, the shaded band
    around each group's mean error and the HOLD / ESTOP spans (those that occur)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    v = r.mission
    key = [
        Line2D([], [], color="k", lw=0.8, label="mission start"),
        Line2D([], [], color="k", lw=0.8, ls="--", label="mission end"),
    ]
    if v is not None and v.success_frame is not None:
        key.append(
            Line2D(
                [], [], color=colours.SUCCESS, lw=1.2, label=f"success: the frame it held on ({v.criterion})"
            )
        )
    key.append(Patch(fc=_colour(0), alpha=0.15, label="shaded: group mean to its worst member"))
    for state, colour in spans.items():
        if any(e["state"] == state for e in r.episodes):
            key.append(Patch(fc=colour, alpha=0.12, label=f"{state} episode of a robot"))
    return key
