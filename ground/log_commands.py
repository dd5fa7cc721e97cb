"""`meca log <what>` (flight logs: record, recover, review, replay, export) and `meca bench recorder|review`:
parsers only, stdlib at the top; the work is imported in the handlers (see onboard/cli.py)."""

from __future__ import annotations

import argparse
import json
import sys


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is in [0, 65535], got {text}")
    return value


def register(sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]) -> None:
    from onboard.commands import (
        DEFAULT_FLEET,
    )  # stdlib-only itself; imported here to keep this module's top so

    log = sub.add_parser(
        "log",
        help="flight logs (MCAP): record, recover, review, replay, export",
        description=(
            "Work with flight logs: MCAP files holding every message of a fleet (with JSON Schemas, send and\n"
            "receive times), a foxglove.SceneUpdate channel (/scene) and a foxglove.Log channel (/log).\n"
            "Open them in Foxglove, or read them with the `mcap` Python package."
        ),
        epilog=(
            "Examples:\n"
            "  meca log record --fleet deploy/fleet.yaml -o flight.mcap\n"
            "  meca log recover broken.mcap -o fixed.mcap\n"
            "  meca log review flight.mcap --plot flight.png\n"
            "  meca log replay flight.mcap --rate 2\n"
            "  meca log export flight.mcap --csv flight-csv/"
        ),
        formatter_class=formatter_class,
    )
    log_sub = log.add_subparsers(dest="log_command", metavar="<what>", required=True)

    record = log_sub.add_parser(
        "record",
        help="record every message of a fleet into an MCAP file until Ctrl-C",
        description=(
            "Subscribe to meca/<fleet>/** (and the fleet's liveliness tokens) and write every message into\n"
            "an MCAP file, flushed at least every second, until SIGINT/SIGTERM or --duration, then finish\n"
            "the file (summary and index). A recorder killed harder than that leaves a file that\n"
            "`meca log recover` completes, losing at most the last second. Metadata records: the fleet file,\n"
            "the mission file and model sha256 when --mission is given, software versions."
        ),
        epilog=(
            "Examples:\n"
            "  meca log record --fleet deploy/fleet.yaml -o flights/$(date +%F-%H%M).mcap\n"
            "  meca log record --fleet deploy/fleet.yaml --mission deploy/mission.yaml -o f.mcap --duration 60\n"
            "  meca log record --fleet deploy/fleet-lab.yaml --zenoh deploy/zenoh/client-ground.json5 -o f.mcap"
        ),
        formatter_class=formatter_class,
    )
    record.add_argument(
        "--fleet", default=DEFAULT_FLEET, metavar="PATH", help="fleet file (default: %(default)s)"
    )
    record.add_argument(
        "--mission", metavar="PATH", help="mission file: recorded as metadata, its rho drawn in the scene"
    )
    record.add_argument("-o", "--output", required=True, metavar="FLIGHT.mcap", help="the MCAP file to write")
    record.add_argument(
        "--zenoh", metavar="CONFIG", help="zenoh session config (default: the fleet's zenoh.ground)"
    )
    record.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds")
    record.add_argument("--force", action="store_true", help="overwrite the output file if it exists")
    record.set_defaults(func=_record)

    recover = log_sub.add_parser(
        "recover",
        help="salvage an MCAP file whose recorder was killed into a complete one",
        description=(
            "Read an MCAP file record by record (no index needed), stop at the first record the file ends\n"
            "inside of, and write a complete MCAP file with every schema, channel, metadata record,\n"
            "attachment and message recovered. Prints what was recovered and what was lost. Works on a\n"
            "complete file too (it then copies it, adding a `recovery` metadata record)."
        ),
        epilog="Example:\n  meca log recover flights/crash.mcap -o flights/crash-fixed.mcap",
        formatter_class=formatter_class,
    )
    recover.add_argument("source", metavar="BROKEN.mcap", help="the file to salvage")
    recover.add_argument("-o", "--output", required=True, metavar="FIXED.mcap", help="the file to write")
    recover.add_argument("--force", action="store_true", help="overwrite the output file if it exists")
    recover.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    recover.set_defaults(func=_recover)

    review = log_sub.add_parser(
        "review",
        help="what happened in a flight: outcome, distances, contacts, mocap, latency, HOLD/ESTOP",
        description=(
            "Review a flight log without writing code. The mission outcome (paper and strict criteria) is\n"
            "recomputed from every recorded mocap frame with the task code the ground station judges with\n"
            "live (sim.task assignment and success) and compared with the live verdict in the mission-state\n"
            "messages; any disagreement is listed. Also: time to encircle each target, radius and spacing\n"
            "error per group, smallest robot-robot / robot-obstacle / robot-target gaps and every contact\n"
            "(surface gap < 0), mocap rate, dropouts and lost bodies, command latency per robot (capture of\n"
            "the newest frame -> command received, p50/p99), HOLD and ESTOP episodes. Times are seconds since\n"
            "the mission started. Truncated or recovered files are reviewed with a warning saying what is\n"
            "missing. --plot writes OUT.png (trajectories) and OUT_timeseries.png (errors, gaps, latency).\n"
            "Exit code 0, or 1 when the review disagrees with the live verdict."
        ),
        epilog=(
            "Examples:\n"
            "  meca log review runs/hil/flights/demo-20250101T120000.000Z.mcap\n"
            "  meca log review flight.mcap --plot review/flight.png\n"
            "  meca log review flight.mcap --json | jq .outcome,.latency_ms_p99"
        ),
        formatter_class=formatter_class,
    )
    review.add_argument("flight", metavar="FLIGHT.mcap", help="the flight log")
    review.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    review.add_argument(
        "--plot", metavar="OUT.png", help="write the trajectory figure OUT.png and OUT_timeseries.png"
    )
    review.set_defaults(func=_review)

    replay = log_sub.add_parser(
        "replay",
        help="republish a flight's mocap, status and mission state onto zenoh with the recorded timing",
        description=(
            "Publish the recorded messages of a flight log again, in the order and with the relative timing\n"
            "they were received (scaled by --rate), so the ground's live view or another tool can consume a\n"
            "past flight. Default topics: mocap, status, mission_state (add cmd, mocap_raw, truth with\n"
            "--topics). Time stamps are moved to the replay time unless --keep-times. Signed mission commands\n"
            "are never replayed. Refuses to publish onto a fleet whose robots or plant are alive (they would\n"
            "act on old data) unless --force: use --as-fleet to publish under another fleet id.\n"
            "\n"
            "--foxglove [PORT] serves the flight to Foxglove instead, over the live view's WebSocket server\n"
            "(`meca ground --foxglove`: the same channels and schemas, /scene and /tf rebuilt from the mocap\n"
            "frames) on ws://127.0.0.1:PORT (8765), at the recorded pace scaled by --rate, no zenoh. It starts\n"
            "when the first client subscribes (--no-wait: at once) and ends after the last message; open\n"
            "deploy/foxglove/layout.json. A port that is taken: one line naming it, exit code 2."
        ),
        epilog=(
            "Examples:\n"
            "  meca log replay flight.mcap --rate 2\n"
            "  meca log replay flight.mcap --as-fleet replay --zenoh deploy/zenoh/peer-loopback.json5\n"
            "  meca log replay flight.mcap --topics mocap,status,mission_state,cmd --start 10 --end 40\n"
            "  meca log replay flight.mcap --foxglove            # then open ws://127.0.0.1:8765 in Foxglove\n"
            "  meca log replay flight.mcap --foxglove 9000 --rate 0.5 --no-wait"
        ),
        formatter_class=formatter_class,
    )
    replay.add_argument("flight", metavar="FLIGHT.mcap", help="the flight log")
    replay.add_argument(
        "--rate", type=_positive_float, default=1.0, help="playback speed factor (default: %(default)s)"
    )
    replay.add_argument(
        "--zenoh", metavar="CONFIG", help="zenoh session config (default: the --fleet file's zenoh.ground)"
    )
    replay.add_argument(
        "--fleet",
        default=DEFAULT_FLEET,
        metavar="PATH",
        help="fleet file whose zenoh.ground config is used without --zenoh (default: %(default)s)",
    )
    replay.add_argument(
        "--as-fleet", metavar="ID", help="publish under this fleet id (default: the recorded)"
    )
    replay.add_argument(
        "--topics",
        default="mocap,status,mission_state",
        metavar="LIST",
        help="comma-separated topics: mocap, status, mission_state, cmd, mocap_raw, truth (default: %(default)s)",
    )
    replay.add_argument("--keep-times", action="store_true", help="send the recorded bytes (old t_ns)")
    replay.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    replay.add_argument("--end", type=float, metavar="S", help="stop S seconds into the log")
    replay.add_argument("--force", action="store_true", help="replay even onto a fleet with live robots")
    replay.add_argument(
        "--foxglove",
        nargs="?",
        const=8765,  # ground.foxglove_live.DEFAULT_PORT (this module imports only the standard library)
        type=_port,
        metavar="PORT",
        help="serve the flight to Foxglove on ws://HOST:PORT (default port 8765) instead of onto zenoh",
    )
    replay.add_argument(
        "--foxglove-host",
        default="127.0.0.1",
        metavar="HOST",
        help="address the --foxglove server binds (default: %(default)s; 0.0.0.0 for every interface)",
    )
    replay.add_argument(
        "--no-wait",
        action="store_true",
        help="with --foxglove: start at once instead of when the first client subscribes",
    )
    replay.set_defaults(func=_replay)

    export = log_sub.add_parser(
        "export",
        help="one CSV file per topic of a flight log",
        description=(
            "Write one CSV per topic (file name: the topic with / replaced by ., e.g. meca.demo.mocap.csv):\n"
            "log_time_ns, publish_time_ns, sequence, then the message's JSON fields flattened into columns\n"
            "(bodies.r1.position_m.0, velocity_mps.1, ...). Payloads rejected by strict decoding when they\n"
            "were recorded go to <name>.rejected.csv as hex. The /scene channel is left out unless\n"
            "--include-scene or --topic selects it. Truncated files are salvaged first."
        ),
        epilog=(
            "Examples:\n"
            "  meca log export flight.mcap --csv flight-csv/\n"
            "  meca log export flight.mcap --csv out/ --topic 'meca/*/mocap' --topic 'meca/*/robot/*/cmd'"
        ),
        formatter_class=formatter_class,
    )
    export.add_argument("flight", metavar="FLIGHT.mcap", help="the flight log")
    export.add_argument("--csv", required=True, metavar="DIR", help="folder for the CSV files (created)")
    export.add_argument(
        "--topic", action="append", metavar="PATTERN", help="only topics matching this glob (repeatable)"
    )
    export.add_argument("--include-scene", action="store_true", help="also export the /scene channel")
    export.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    export.set_defaults(func=_export)


def register_bench(
    bench_sub: argparse._SubParsersAction, formatter_class: type[argparse.HelpFormatter]
) -> None:
    b = bench_sub.add_parser(
        "recorder",
        help="messages per second the flight recorder writes",
        description=(
            "Time the flight recorder on a fleet's traffic mix (one 14-body mocap frame per 10 robot\n"
            "statuses): the writer thread alone, then end to end through a loopback zenoh session with\n"
            "reliable QoS; also close() time and file bytes per message."
        ),
        epilog="Example:\n  meca bench recorder --messages 50000 --json",
        formatter_class=formatter_class,
    )
    b.add_argument(
        "--messages", type=_positive_int, default=20_000, help="messages per run (default: %(default)s)"
    )
    b.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    b.set_defaults(func=_bench_recorder)

    br = bench_sub.add_parser(
        "review",
        help="seconds `meca log review` takes on a synthesized long flight",
        description=(
            "Synthesize a flight log with the recorder's channel layout and metadata (mocap frames with N\n"
            "robots, K targets and 2 obstacles, one status per robot at 5 Hz, commands at 10 Hz, mission\n"
            "state at 10 Hz with the live judge's flags, /scene at 10 Hz), then time the review: read +\n"
            "analysis in this process, and `meca log review FILE` as a fresh process (imports included).\n"
            "Reports the machine's load average beside the figures."
        ),
        epilog="Examples:\n  meca bench review\n  meca bench review --minutes 2 --robots 6 --json --plot",
        formatter_class=formatter_class,
    )
    br.add_argument(
        "--minutes", type=_positive_float, default=10.0, help="flight length (default: %(default)s)"
    )
    br.add_argument("--robots", type=_positive_int, default=10, help="robots (default: %(default)s)")
    br.add_argument("--targets", type=_positive_int, default=2, help="targets (default: %(default)s)")
    br.add_argument(
        "--rate", type=_positive_float, default=100.0, help="mocap rate [Hz] (default: %(default)s)"
    )
    br.add_argument("--plot", action="store_true", help="also time --plot")
    br.add_argument("--keep", metavar="PATH", help="keep the synthesized log at PATH")
    br.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    br.set_defaults(func=_bench_review)


def _check_output(path: str, force: bool) -> None:
    from pathlib import Path

    from onboard.errors import ConfigError

    if Path(path).exists() and not force:
        raise ConfigError(f"{path}: exists; give --force to overwrite it")


def _record(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ground.recorder import FlightRecorder, body_radii, config_metadata
    from onboard.clock import clock_from_env
    from onboard.config import load_fleet, load_mission
    from onboard.zsession import open_session

    _check_output(args.output, args.force)
    fleet = load_fleet(args.fleet)
    mission = load_mission(args.mission) if args.mission else None
    metadata = config_metadata(fleet, mission)  # before the session: it may run git
    clock = clock_from_env()
    with open_session(args.zenoh or fleet.zenoh.ground) as zs:
        radii = body_radii(fleet, mission)
        recorder = FlightRecorder(
            zs.session, fleet.fleet, Path(args.output), metadata, clock=clock, radii_m=radii
        )
        if mission is not None:
            recorder.set_annotation(None, mission.rho_m)
        recorder.start()
        print(f"recording meca/{fleet.fleet}/** to {args.output} (Ctrl-C to stop)", flush=True)
        t_end = None if args.duration is None else clock.now_ns() + int(args.duration * 1e9)
        try:
            while not clock.wait(zs.stop, 0.2):
                if t_end is not None and clock.now_ns() >= t_end:
                    break
        finally:
            recorder.close()
        counts = recorder.counts()
    total = sum(counts.values())
    print(f"wrote {total} messages on {len(counts)} topics to {args.output}")
    for topic, n in sorted(counts.items()):
        print(f"  {n:>9}  {topic}")
    return 0


def _recover(args: argparse.Namespace) -> int:
    from ground.flightlog.recover import recover

    _check_output(args.output, args.force)
    report = recover(args.source, args.output)
    if args.json:
        out = {k: (str(v) if k in ("source", "output") else v) for k, v in vars(report).items()}
        out["per_topic"] = dict(report.per_topic)
        print(json.dumps(out, indent=2))
    else:
        print(report.summary())
    return 0


def _bench_recorder(args: argparse.Namespace) -> int:
    from ground.bench_flightlog import bench_recorder

    result = bench_recorder(args.messages)
    if args.json:
        print(json.dumps(result))
        return 0
    rows = [
        ("writer thread (queue -> file)", f"{result['writer_msgs_per_s']:,.0f} msg/s"),
        ("zenoh end to end (publish -> file)", f"{result['zenoh_msgs_per_s']:,.0f} msg/s"),
        ("publisher put rate", f"{result['publish_msgs_per_s']:,.0f} msg/s"),
        ("messages lost", f"{result['zenoh_lost']:.0f} of {result['messages']:.0f}"),
        ("close()", f"{result['close_s'] * 1e3:.1f} ms"),
        ("file size", f"{result['bytes_per_msg']:.1f} bytes/msg"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")
    sys.stdout.flush()
    return 0


def _review(args: argparse.Namespace) -> int:
    from ground.flightlog.report import format_report
    from ground.flightlog.review import review

    result = review(args.flight)
    plots = None
    if args.plot:
        from ground.flightlog.plots import plot_review

        plots = [str(p) for p in plot_review(result, args.plot)]
    if args.json:
        out = result.to_json()
        out["plots"] = plots
        print(json.dumps(out, indent=1))
    else:
        print(format_report(result))
        if plots:
            print(f"plots     {plots[0]}, {plots[1]}")
    return 1 if result.mission is not None and result.mission.agree is False else 0


def _replay(args: argparse.Namespace) -> int:
    from ground.replay import ReplayOptions, replay
    from onboard.clock import clock_from_env
    from onboard.zsession import open_session

    if args.foxglove is not None:
        return _replay_foxglove(args)
    topics = tuple(t.strip() for t in args.topics.split(",") if t.strip())
    options = ReplayOptions(
        rate=args.rate,
        topics=topics,
        fleet=args.as_fleet,
        restamp=not args.keep_times,
        force=args.force,
        start_s=args.start,
        end_s=args.end,
    )
    config = args.zenoh
    if config is None:
        from onboard.config import load_fleet

        config = load_fleet(args.fleet).zenoh.ground
    with open_session(config) as zs:
        print(f"replaying {args.flight} at {args.rate:g}x ({', '.join(topics)}; Ctrl-C to stop)", flush=True)
        stats = replay(zs.session, args.flight, options, clock_from_env(), stop=zs.stop)
    _summary(stats, f"sent {stats.total} messages onto fleet {stats.fleet or '?'}")
    return 0


def _replay_foxglove(args: argparse.Namespace) -> int:
    import threading

    from ground.replay import ReplayOptions
    from ground.replay_foxglove import serve_replay, stop_on_signals
    from onboard.clock import clock_from_env
    from onboard.errors import ConfigError

    zenoh_only = [
        flag
        for flag, given in (
            ("--as-fleet", args.as_fleet is not None),
            ("--zenoh", args.zenoh is not None),
            ("--force", args.force),
            ("--topics", args.topics != "mocap,status,mission_state"),
        )
        if given
    ]
    if zenoh_only:
        raise ConfigError(
            f"{', '.join(zenoh_only)}: zenoh replay options; --foxglove serves the live view's channels"
        )
    options = ReplayOptions(rate=args.rate, restamp=not args.keep_times, start_s=args.start, end_s=args.end)
    stop = threading.Event()

    def listening(url: str) -> None:
        wait = "now" if args.no_wait else "when a client subscribes"
        print(
            f"foxglove: {url} (open it in Foxglove); replaying {args.flight} at {args.rate:g}x {wait}",
            flush=True,
        )

    with stop_on_signals(stop):
        stats = serve_replay(
            args.flight,
            options,
            port=args.foxglove,
            host=args.foxglove_host,
            clock=clock_from_env(),
            stop=stop,
            wait_for_client=not args.no_wait,
            on_listening=listening,
        )
    _summary(stats, f"served {stats.total} messages of fleet {stats.fleet}")
    return 0


def _summary(stats, what: str) -> None:
    """A replay's warnings (stderr) and its one-line summary, `what` first."""
    for w in stats.warnings:
        print(f"warning: {w}", file=sys.stderr)
    sent = ", ".join(f"{k} {n}" for k, n in sorted(stats.sent.items())) or "nothing"
    print(
        f"{what} in {stats.duration_s:.2f} s ({sent}); latest {stats.max_late_ms:.1f} ms behind schedule"
        + (f"; {stats.skipped} undecodable skipped" if stats.skipped else "")
    )


def _export(args: argparse.Namespace) -> int:
    from ground.export import export_csv

    warnings: list[str] = []
    written = export_csv(args.flight, args.csv, args.topic, args.include_scene, warnings)
    if args.json:
        print(
            json.dumps(
                {
                    "files": [
                        {"topic": w.topic, "path": str(w.path), "rows": w.rows, "columns": w.columns}
                        for w in written
                    ],
                    "warnings": warnings,
                },
                indent=1,
            )
        )
        return 0
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    for w in written:
        print(f"  {w.rows:>8} rows  {w.columns:>4} columns  {w.path}  ({w.topic})")
    print(f"wrote {len(written)} CSV files to {args.csv}")
    return 0


def _bench_review(args: argparse.Namespace) -> int:
    from ground.bench_flightlog import bench_review

    result = bench_review(
        minutes=args.minutes,
        robots=args.robots,
        targets=args.targets,
        rate_hz=args.rate,
        plot=args.plot,
        keep=args.keep,
    )
    if args.json:
        print(json.dumps(result))
        return 0
    rows = [
        (
            "flight",
            f"{result['minutes']:g} min, {result['robots']} robots, {result['targets']} targets, "
            f"{result['rate_hz']:g} Hz: {result['messages']:,} messages, {result['file_mb']:.1f} MB",
        ),
        ("synthesize (not timed below)", f"{result['synthesize_s']:.2f} s"),
        ("read (decode every message)", f"{result['read_s']:.2f} s ({result['read_cpu_s']:.2f} s CPU)"),
        ("analysis (numpy)", f"{result['analyse_s']:.2f} s ({result['analyse_cpu_s']:.2f} s CPU)"),
        ("report text + JSON", f"{result['report_s']:.2f} s"),
        (
            "`meca log review FILE` (new process)",
            f"{result['cli_s']:.2f} s ({result['cli_cpu_s']:.2f} s CPU)",
        ),
    ]
    if "cli_plot_s" in result:
        rows.append(("`meca log review FILE --plot`", f"{result['cli_plot_s']:.2f} s"))
    rows.append(("load average (1, 5, 15 min)", ", ".join(f"{x:.2f}" for x in result["loadavg"])))
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")
    sys.stdout.flush()
    return 0
