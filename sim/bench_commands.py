"""`meca bench env|plant`: their parsers and handlers; the work is imported in the handlers (sim.bench,
sim.bench_plant). sim.commands.register_bench registers them beside `meca bench pettingzoo`."""

from __future__ import annotations

import json

from sim.commands import _pos_float

__all__ = ["register_bench"]


def register_bench(bench_sub, fmt) -> None:
    b = bench_sub.add_parser(
        "env",
        help="agent-steps per second of the full vectorized env step",
        formatter_class=fmt,
        description="Time the full env step (physics, targets, reward with assignment, success, observations)\n"
        "with random actions for N=6, K=2, L=2 at several batch sizes.",
        epilog="example:\n  meca bench env --json",
    )
    b.add_argument("--batches", default="1,64,256,1024", help="comma-separated batch sizes")
    b.add_argument("--seconds", type=float, default=2.0, help="time per batch size")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_bench_env)
    pb = bench_sub.add_parser(
        "plant",
        help="how many robots the sim plant and its mocap sustain at 100 Hz in real time on one core",
        formatter_class=fmt,
        description="Time one 10 ms mocap period of the sim plant (400 Hz physics substeps with contacts,\n"
        "separations, 2 fleeing targets, 2 obstacles, mocap frame with noise, JSON encoding; no network) for\n"
        "several robot counts, robots on a grid given random 0.3 m/s setpoints at 10 Hz. One process, one\n"
        "core. A frame holds at most 256 bodies (onboard.protocol.MAX_BODIES), hence at most 254 robots.",
        epilog="example:\n  meca bench plant --json\n  meca bench plant --robots 50,100 --seconds 2",
    )
    pb.add_argument("--robots", default="10,25,50,100,200,250", help="comma-separated robot counts")
    pb.add_argument("--seconds", type=_pos_float, default=1.0, help="simulated seconds timed per count")
    pb.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    pb.set_defaults(func=_bench_plant)


def _bench_env(args) -> int:
    from sim.bench import run_env_bench

    batches = tuple(int(x) for x in args.batches.split(","))
    rows = run_env_bench(batches=batches, seconds=args.seconds)
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        print(f"{'batch':>6} {'agent-steps/s':>14}")
        for r in rows:
            print(f"{r['batch']:6d} {r['agent_steps_per_s']:14,.0f}")
    return 0


def _bench_plant(args) -> int:
    from onboard.errors import MecaError
    from sim.bench_plant import run_plant_bench

    try:
        counts = tuple(int(x) for x in args.robots.split(",") if x.strip())
    except ValueError:
        raise MecaError(f"--robots: expected comma-separated integers, got {args.robots!r}") from None
    if not counts or any(n < 1 or n > 254 for n in counts):
        raise MecaError("--robots: counts must be in 1..254 (a mocap frame holds at most 256 bodies)")
    result = run_plant_bench(counts, sim_seconds=args.seconds)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{'robots':>6} {'period [ms]':>12} {'p99 [ms]':>9} {'x real time':>12}")
        for r in result["rows"]:
            print(
                f"{r['robots']:6d} {r['period_ms']:12.3f} {r['period_p99_ms']:9.3f} {r['realtime_factor']:12.1f}"
            )
        print(
            f"largest robot count at {result['rate_hz']:g} Hz in real time: {result['max_robots_at_100hz']} "
            f"(physics {result['substep_hz']:g} Hz)"
        )
    return 0
