"""`meca eval`, `meca sim render|plant`, `meca bench env|plant`: parsers only; the work is imported in the handlers.

The bench commands register from their own modules: env and plant from sim.bench_commands, pettingzoo from
sim.bench_pettingzoo."""

from __future__ import annotations

import argparse
import json
import sys


def _speeds(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated speeds like 0,0.4,0.8, got {text!r}"
        ) from None
    if not vals or any(v < 0 or v > 5 for v in vals):
        raise argparse.ArgumentTypeError("speeds must be in [0, 5] m/s")
    return vals


def _speed(text: str) -> float:
    vals = _speeds(text)
    if len(vals) != 1:
        raise argparse.ArgumentTypeError(f"expected one speed in [0, 5] m/s, got {text!r}")
    return vals[0]


def _time_scale_help(process: bool = False) -> str:
    from onboard.commands import TIME_SCALE_HELP, TIME_SCALE_PROCESS_HELP  # stdlib only, like this module

    return TIME_SCALE_PROCESS_HELP if process else TIME_SCALE_HELP


def _positive(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError("must be a positive integer")
    return v


def register(sub, fmt) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a policy on the simulated MECA task (Table I style)",
        formatter_class=fmt,
        description=(
            "Run a policy on the vectorized MECA environment and report, per target max speed, the success rate\n"
            "by the paper's criterion (IV-A) and by the strict one, MER (mean episode reward, paper reward),\n"
            "MEL (mean length of successful episodes) and the collision rate. Each seed runs EPISODES episodes."
        ),
        epilog="example:\n  meca eval --policy nodrl --speeds 0,0.4,0.8,1.2 --episodes 500 --seeds 5\n"
        "  meca eval --policy deploy/models/meca_rg.onnx --speeds 0.4 --json",
    )
    p.add_argument(
        "--policy",
        required=True,
        help="nodrl (MECA-NODRL as printed), expert (the trainer's tuned NODRL), random, or PATH.onnx",
    )
    p.add_argument("--n-robots", type=_positive, default=6)
    p.add_argument("--n-targets", type=_positive, default=2)
    p.add_argument("--n-obstacles", type=int, default=2)
    p.add_argument("--speeds", type=_speeds, default=[0.0, 0.4, 0.8, 1.2], help="target max speeds [m/s]")
    p.add_argument("--episodes", type=_positive, default=500, help="episodes per seed and speed")
    p.add_argument("--seeds", type=_positive, default=5)
    p.add_argument(
        "--sample",
        action="store_true",
        help="ONNX actors sample actions from the policy instead of the argmax",
    )
    p.add_argument(
        "--robot-lag-s",
        type=_nonneg_float,
        default=0.0,
        help="robots follow the MPE velocity through a first-order lag of this time constant [s], like the\n"
        "sim plant's bases (0: the paper's MPE dynamics)",
    )
    p.add_argument(
        "--expert-robot-horizon-s",
        type=_nonneg_float,
        default=0.0,
        help="--policy expert only: its ORCA horizon between robots [s] (0: the default 0.2; a DAgger\n"
        "stage's expert_robot_horizon_s)",
    )
    p.add_argument(
        "--expert-slot-radius",
        type=_pos_float,
        default=0.15,
        help="--policy expert only: its ring radius [m] (default 0.15; rho = 0.2 makes strict rings)",
    )
    p.add_argument(
        "--targets",
        default="calibrated",
        metavar="PRESET",
        help="the targets' escape preset (onboard/targets.py): calibrated (default), mpe-f5, or a name\n"
        "<rule>-f<force>-<norm|axis>[-s<radius>] such as vertex-f2-axis",
    )
    p.add_argument(
        "--paper-pairs",
        choices=("neighbour", "all"),
        default="neighbour",
        help="member pairs of the paper criterion: cyclic neighbours around the target (default) or every\n"
        "pair (the literal reading, which fails even rings of four)",
    )
    p.add_argument(
        "--criterion",
        choices=("paper", "strict"),
        default="paper",
        help="the success test that ends an episode (default paper, as the paper's evaluation; strict for\n"
        "the ring model a strict mission flies); both rates are reported at the episode's end",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=_eval)

    sim = sub.add_parser(
        "sim",
        help="simulator tools (render an episode to PNG, run the sim plant)",
        formatter_class=fmt,
        description="Simulator tools.",
    )
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="<what>", required=True)
    r = sim_sub.add_parser(
        "render",
        help="draw one episode's trajectories to a PNG",
        formatter_class=fmt,
        description="Run one episode of the vectorized env with a policy and draw the robot and target paths,\n"
        "obstacles and the rho circles at the end, robots coloured by assigned group (the colours of\n"
        "`meca log review --plot`), with a legend. Prints the path it wrote and the episode's outcome.",
        epilog="example:\n  meca sim render --policy nodrl --speed 0.4 --seed 3 -o episode.png\n"
        "  meca sim render --policy deploy/models/meca_rg.onnx --speed 0.8 -o runs/render/rg-0.8.png",
    )
    r.add_argument(
        "--policy", default="nodrl", help="nodrl, expert, random or PATH.onnx (default: %(default)s)"
    )
    r.add_argument("--n-robots", type=_positive, default=6, help="robots (default: %(default)s)")
    r.add_argument("--n-targets", type=_positive, default=2, help="targets (default: %(default)s)")
    r.add_argument("--n-obstacles", type=int, default=2, help="obstacles (default: %(default)s)")
    r.add_argument("--speed", type=_speed, default=0.0, help="target max speed [m/s] (default: %(default)s)")
    r.add_argument("--seed", type=int, default=0, help="episode seed (default: %(default)s)")
    r.add_argument(
        "-o",
        "--output",
        default="episode.png",
        metavar="PNG",
        help="the PNG to write, relative to the current folder (default: %(default)s)",
    )
    r.set_defaults(func=_render)
    _register_plant(sim_sub, fmt)
    _register_lockstep(sim_sub, fmt)

    h = sub.add_parser(
        "hil",
        help="simulated hardware-in-the-loop missions: plant, ground and agents as processes over zenoh",
        formatter_class=fmt,
        description=(
            "Start a zenoh router, the pymunk plant, one onboard agent per enabled robot and, per mission, a\n"
            "ground station that records an MCAP flight log; all are separate processes talking zenoh on\n"
            "127.0.0.1. Reports the success rate (paper and strict criteria), mission length, and from the\n"
            "plant's truth: contacts by kind, minimum separations and the command age on arrival at the\n"
            "plant, with a hint when the plant fell behind real time. Faults come from a YAML file (see\n"
            "sim/faults.py). Exit code 0; 1 when a mission erred (a process crashed or hung, no verdict) or\n"
            "the success rate is below --min-success; 2 for a bad argument or config."
        ),
        epilog="examples:\n  meca hil --missions 5 --seed 1\n"
        "  meca hil --missions 1 --faults deploy/faults/estop.yaml --json",
    )
    add_hil_args(h)
    h.add_argument("--missions", type=_positive, default=3, help="missions to fly (default 3)")
    h.add_argument("--json", action="store_true", help="print one JSON object at the end")
    h.add_argument(
        "--min-success",
        type=_fraction,
        default=0.0,
        metavar="F",
        help="exit 1 when the paper-criterion success rate is below F, in [0, 1] (default 0: only errors fail)",
    )
    h.set_defaults(func=_hil)

    d = sub.add_parser(
        "demo",
        help="one simulated HIL mission with the shipped model (what `make demo` runs)",
        formatter_class=fmt,
        description=(
            "One hardware-in-the-loop mission of the default fleet (6 robots, 2 targets, 2 obstacles) with the\n"
            "shipped model: plant, ground station (live view on this terminal) and agents as processes over\n"
            "zenoh; the MCAP flight log lands in OUT/flights."
        ),
        epilog="example:\n  meca demo --out runs/demo",
    )
    add_hil_args(d, out_default="runs/demo")
    d.add_argument("--no-view", action="store_true", help="no live view (one line per change instead)")
    d.set_defaults(func=_demo)


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= v < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def _pos_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0.0 < v < float("inf"):  # also refuses nan
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _occlusion(text: str) -> tuple[str, float, float]:
    body, sep, rest = text.rpartition("@")
    start, sep2, duration = rest.partition("+")
    try:
        if not (sep and sep2 and body):
            raise ValueError
        start_s, duration_s = float(start), float(duration)
        if not (0.0 <= start_s < 1e6 and 0.0 < duration_s < 1e6):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected BODY@START+DURATION in seconds, e.g. r2@3+0.5, got {text!r}"
        ) from None
    return (body, start_s, duration_s)


def _fleet_and_mission(p) -> None:
    p.add_argument(
        "--fleet", default="deploy/fleet.yaml", metavar="PATH", help="fleet file (default: %(default)s)"
    )
    p.add_argument(
        "--mission", default="deploy/mission.yaml", metavar="PATH", help="mission file (default: %(default)s)"
    )


def _register_lockstep(sim_sub, fmt) -> None:
    p = sim_sub.add_parser(
        "lockstep",
        help="the onboard pipeline on the pymunk plant in one process: S%% without zenoh, in seconds",
        formatter_class=fmt,
        description=(
            "Fly HIL's missions without transport: every 0.1 s of plant time, the true plant state goes\n"
            "through the agent's own frame reader, observation, ONNX actor, velocity setpoint and safety\n"
            "layer, and the plant advances (sim/lockstep.py). Episode i starts where `meca hil --seed SEED`'s\n"
            "mission i starts. Splits the gap between `meca eval` and `meca hil` into the plant's part (this)\n"
            "and the part of transport, timing and state estimation (the rest)."
        ),
        epilog="examples:\n  meca sim lockstep --episodes 300 --seed 2\n"
        "  meca sim lockstep --motor-tau-s 0.001 --shield off --json",
    )
    _fleet_and_mission(p)
    p.add_argument("--model", metavar="PATH", help="ONNX actor (default: the mission's model)")
    p.add_argument("--episodes", type=_positive, default=100, help="episodes (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2, help="start positions of `meca hil --seed` (default: 2)")
    p.add_argument("--motor-tau-s", type=_pos_float, default=0.05, help="the plant's motor lag [s]")
    p.add_argument(
        "--shield",
        choices=("mission", "on", "off"),
        default="mission",
        help="collision shield (default: the mission's)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_lockstep)


def _lockstep(args) -> int:
    import json
    from pathlib import Path

    from onboard.config import load_fleet, load_mission
    from sim.lockstep import lockstep_eval, result_json
    from sim.scene import PlantParams

    fleet, mission = load_fleet(args.fleet), load_mission(args.mission)
    model = Path(args.model) if args.model else mission.model
    shield = None if args.shield == "mission" else args.shield == "on"
    res = lockstep_eval(
        fleet, mission, model, args.episodes, args.seed, PlantParams(motor_tau_s=args.motor_tau_s), shield
    )
    out = result_json(res, model=str(model), motor_tau_s=args.motor_tau_s, shield=args.shield)
    if args.json:
        print(json.dumps(out))
        return 0
    mel = "-" if res.mel_s is None else f"{res.mel_s:.2f} s"
    print(f"lockstep: {model.name}, {res.episodes} episodes from meca hil --seed {args.seed}")
    print(f"  S% ({mission.success}) {100 * res.success_rate:.1f}   MEL {mel}   contacts {res.contacts}")
    print(f"  failed seeds: {out['failed_seeds']}")
    return 0


def _register_plant(sim_sub, fmt) -> None:
    p = sim_sub.add_parser(
        "plant",
        help="run the simulated plant: pymunk robots and targets, simulated mocap, over zenoh",
        formatter_class=fmt,
        description=(
            "Stand in for the robots and the mocap system until SIGINT/SIGTERM. Robots are pymunk discs that\n"
            "track their command topics' velocity setpoints through a first-order motor lag with a force\n"
            "limit, and brake when commands stop; targets flee by the mission's escape preset (while the\n"
            "mission is RUNNING by default); obstacles and arena walls are static; physics at 400 Hz.\n"
            "Publishes raw mocap (positions only, by body name) at the mission's mocap rate with optional\n"
            "noise, latency, dropout and occlusion, and ground truth (contacts, minimum separations) at 10 Hz.\n"
            "Faults at run time: JSON on meca/<fleet>/plant/control (see sim/plant.py).\n"
            "Every process of a run must get the same --time-scale and --epoch-ns."
        ),
        epilog="examples:\n  meca sim plant --fleet deploy/fleet.yaml --mission deploy/mission.yaml --seed 3\n"
        "  meca sim plant --noise-mm 1 --latency-ms 20 --dropout 2 --occlude r2@4+0.5 --time-scale 2",
    )
    _fleet_and_mission(p)
    p.add_argument("--seed", type=int, default=0, help="start positions and mocap noise (default: 0)")
    p.add_argument(
        "--time-scale",
        type=_pos_float,
        metavar="S",
        help=_time_scale_help(process=True),
    )
    p.add_argument(
        "--epoch-ns", type=int, metavar="NS", help="epoch of a scaled clock (default: $MECA_EPOCH_NS or now)"
    )
    p.add_argument("--noise-mm", type=_nonneg_float, default=0.0, help="mocap noise sigma per axis [mm]")
    p.add_argument("--latency-ms", type=_nonneg_float, default=0.0, help="mocap publication delay [ms]")
    p.add_argument(
        "--dropout", type=_nonneg_float, default=0.0, metavar="PCT", help="percent of frames dropped"
    )
    p.add_argument(
        "--occlude",
        type=_occlusion,
        action="append",
        default=[],
        metavar="BODY@START+DUR",
        help="hide a body (id or mocap name) from START for DUR seconds after the plant starts (repeatable)",
    )
    p.add_argument(
        "--targets",
        choices=("mission", "always", "static"),
        default="mission",
        help="mission: targets flee while the mission is RUNNING (default); always; static: never",
    )
    p.add_argument(
        "--positions",
        metavar="FILE",
        help="YAML/JSON {id: [x, y] or [x, y, yaw]} start positions [m] and headings [rad, about world z; "
        "default 0]; the others spawn at random from --seed",
    )
    p.add_argument("--motor-tau-s", type=_pos_float, default=0.05, help="motor lag time constant [s]")
    p.add_argument(
        "--cmd-timeout-s", type=_pos_float, default=0.3, help="brake when the newest command is older [s]"
    )
    p.add_argument("--substep-hz", type=_pos_float, default=400.0, help="physics substeps per second")
    p.add_argument(
        "--target-escape",
        metavar="PRESET",
        help="the targets' escape preset (onboard/targets.py: calibrated, mpe-f5 or a name such as "
        "vertex-f2-axis; default: the mission's target_escape)",
    )
    p.add_argument("--truth-rate-hz", type=_pos_float, default=10.0, help="ground truth publication rate")
    p.add_argument("--duration", type=_pos_float, metavar="S", help="stop after S seconds of clock time")
    p.add_argument("--node-id", default="sim", help="liveliness id meca/<fleet>/alive/plant/<id>")
    p.add_argument(
        "--zenoh", metavar="CONFIG", help="zenoh session config (default: the fleet's zenoh.plant)"
    )
    p.set_defaults(func=_plant)


def _plant(args) -> int:
    from pathlib import Path

    from sim.plant_node import NodeOptions, Occlusion, run_plant_node
    from sim.scene import PlantParams

    return run_plant_node(
        NodeOptions(
            fleet_path=Path(args.fleet),
            mission_path=Path(args.mission),
            zenoh_path=Path(args.zenoh) if args.zenoh else None,
            seed=args.seed,
            time_scale=args.time_scale,
            epoch_ns=args.epoch_ns,
            noise_mm=args.noise_mm,
            latency_ms=args.latency_ms,
            dropout_pct=args.dropout,
            occlusions=tuple(Occlusion(*o) for o in args.occlude),
            targets=args.targets,
            truth_rate_hz=args.truth_rate_hz,
            duration_s=args.duration,
            positions_path=Path(args.positions) if args.positions else None,
            node_id=args.node_id,
            plant=PlantParams(
                substep_hz=args.substep_hz,
                motor_tau_s=args.motor_tau_s,
                cmd_timeout_s=args.cmd_timeout_s,
            ),
            target_escape=args.target_escape,
        )
    )


def register_bench(bench_sub, fmt) -> None:
    # stdlib at their tops, like this one
    from sim.bench_commands import register_bench as register_env_and_plant
    from sim.bench_pettingzoo import register_bench as register_pettingzoo

    register_env_and_plant(bench_sub, fmt)
    register_pettingzoo(bench_sub, fmt)


def _eval(args) -> int:
    from onboard.errors import MecaError
    from onboard.targets import parse_targets
    from sim.evaluate import evaluate, format_table, model_preset_warning, results_json

    try:
        targets = parse_targets(args.targets)
    except ValueError as exc:
        raise MecaError(f"--targets: {exc}") from None
    warning = model_preset_warning(args.policy, targets)
    if warning:
        print(f"meca: warning: {warning}", file=sys.stderr)
    total = len(args.speeds) * args.seeds * args.episodes
    done = [0]
    results = []
    progress = _progress_bar(total)
    task = progress.task_ids[0] if progress is not None else None
    for speed in args.speeds:

        def tick(n, speed=speed):
            done[0] += n
            if progress is not None:
                progress.update(task, completed=done[0], description=f"speed {speed:.2f}")

        try:
            results.append(
                evaluate(
                    args.policy,
                    args.n_robots,
                    args.n_targets,
                    args.n_obstacles,
                    speed,
                    args.episodes,
                    args.seeds,
                    on_progress=tick,
                    robot_lag_s=args.robot_lag_s,
                    expert_robot_horizon_s=args.expert_robot_horizon_s,
                    expert_slot_radius=args.expert_slot_radius,
                    sample=args.sample,
                    targets=targets,
                    paper_pairs=args.paper_pairs,
                    criterion=args.criterion,
                )
            )
        except ValueError as exc:
            raise MecaError(str(exc)) from None
        if progress is None:
            print(f"speed {speed:.2f}: {done[0]}/{total} episodes", file=sys.stderr)
    if progress is not None:
        progress.stop()
    if args.json:
        print(json.dumps(results_json(results)))
    else:
        print(
            f"policy {args.policy}, N={args.n_robots} K={args.n_targets} L={args.n_obstacles}, "
            f"{args.episodes} episodes x {args.seeds} seeds per speed, targets {targets.name}, "
            f"paper pairs: {args.paper_pairs}, episodes end on {args.criterion}"
        )
        print(format_table(results))
    return 0


def _progress_bar(total: int):
    """A started rich progress bar at a terminal; None (plain progress lines) when stderr is not a TTY or
    rich (the ground extra) is not installed."""
    if not sys.stderr.isatty():
        return None
    try:
        from rich.progress import Progress
    except ImportError:
        return None
    progress = Progress(transient=True)
    progress.add_task("episodes", total=total)
    progress.start()
    return progress


def _render(args) -> int:
    from pathlib import Path

    from sim.render import render_episode

    output = Path(args.output)
    if output.parent != Path() and not output.parent.is_dir():
        output.parent.mkdir(parents=True)
    out = render_episode(
        args.policy, args.n_robots, args.n_targets, args.n_obstacles, args.speed, args.seed, output
    )
    verdict = "success" if out.get("success") else "no success"
    print(f"wrote {output.resolve()} ({args.policy}, speed {args.speed:g} m/s, seed {args.seed}: {verdict})")
    print(f"  outcome {out}")
    return 0


def add_hil_args(p, out_default: str = "runs/hil") -> None:
    p.add_argument("--fleet", default="deploy/fleet.yaml", help="fleet file (default deploy/fleet.yaml)")
    p.add_argument(
        "--mission", default="deploy/mission.yaml", help="mission file (default deploy/mission.yaml)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the plant's start positions")
    p.add_argument("--faults", help="fault-injection YAML")
    p.add_argument("--model", help="ONNX model for the agents (default: the mission's)")
    p.add_argument("--manifest", help="model manifest (default: next to the model)")
    p.add_argument(
        "--time-scale",
        type=_pos_float,
        default=1.0,
        metavar="S",
        help=f"{_time_scale_help()}, given to every process of the run; below 1 where a loaded machine\n"
        "falls behind real time (default: %(default)s)",
    )
    p.add_argument("--out", default=out_default, help=f"folder for logs and flights (default {out_default})")
    p.add_argument(
        "--foxglove",
        type=int,
        metavar="PORT",
        help="serve each mission's live view to Foxglove on ws://127.0.0.1:PORT (`meca ground --foxglove`;\n"
        "each mission's ground station opens it anew, so Foxglove reconnects between missions)",
    )


def _hil_options(args, missions: int, view: bool, log):
    from pathlib import Path

    from sim.faults import FaultPlan, load_faults
    from sim.hil import HilOptions

    return HilOptions(
        fleet=Path(args.fleet),
        mission=Path(args.mission),
        missions=missions,
        seed=args.seed,
        faults=load_faults(Path(args.faults)) if args.faults else FaultPlan(),
        out_dir=Path(args.out),
        model=Path(args.model) if args.model else None,
        manifest=Path(args.manifest) if args.manifest else None,
        time_scale=args.time_scale,
        view=view,
        foxglove_port=args.foxglove,
        log=log,
    )


def _hil(args) -> int:
    from sim.hil import run_hil

    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    summary = run_hil(_hil_options(args, args.missions, view=False, log=log))
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return _hil_exit_code(summary, args.min_success)


def _hil_exit_code(summary: dict, min_success: float) -> int:
    """0, or 1 with a line saying why: a mission erred (a process crashed or hung, no verdict) or the success
    rate is below min_success. So a CI job running `meca hil` can fail."""
    erred = [m for m in summary["per_mission"] if m.get("error")]
    why = []
    if erred:
        first = erred[0]
        n, total = len(erred), summary["missions"]
        why.append(f"{n} of {total} missions erred (mission {first['index'] + 1}: {first['error']})")
    if summary["success_rate"] < min_success:
        why.append(
            f"success {100 * summary['success_rate']:.1f}% is below --min-success {100 * min_success:g}%"
        )
    for line in why:
        print(f"meca hil: {line}", file=sys.stderr)
    return 1 if why else 0


def _fraction(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= x <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return x


def _print_summary(s: dict, prog: str = "meca hil") -> None:
    """The run's summary: each figure says what measured it (the plant's truth, the ground's verdict)."""
    from sim.hil import format_contacts

    def fmt(x, nd=2, unit=""):
        return "n/a" if x is None else f"{round(x, nd)}{unit}"

    print(
        f"missions {s['missions']}: success {100 * s['success_rate']:.1f}% (paper),"
        f" {100 * s['success_rate_strict']:.1f}% (strict); mean time to success {fmt(s['mel_s'], 2, ' s')}"
    )
    print(f"plant: contacts {format_contacts(s['contacts'])}")
    print(
        f"plant: collisions (robot-robot, robot-obstacle) {s['collisions']}"
        f" in {s['missions_with_collision']} missions;"
        f" min separation robot-robot/obstacle {fmt(s['min_separation_m'], 3, ' m')}"
    )
    print(
        "plant: command age on arrival (agent stamp -> plant received) p99"
        f" {fmt(s['latency_ms_p99'], 1, ' ms')}" + (" (worst mission)" if s["missions"] > 1 else "")
    )
    behind = s.get("plant_mocap") or {}
    if behind.get("fell_behind"):
        print(
            f"note: the plant fell behind real time: it skipped {behind['skipped']} of"
            f" {behind['captured'] + behind['skipped']} mocap captures"
            f" ({100 * behind['skipped_fraction']:.1f}%),\n"
            "      a sign of a loaded machine, which makes the figures above worse than the stack's own.\n"
            f"      Try `{prog} --time-scale 0.5` (every process's clock at half speed) or close other work."
        )


def _demo(args) -> int:
    from sim.hil import run_hil

    print("meca demo: one simulated HIL mission (router, pymunk plant, ground station, 6 onboard agents as")
    print(f"separate processes over zenoh on 127.0.0.1); logs and the flight log go to {args.out}\n")
    summary = run_hil(_hil_options(args, 1, view=not args.no_view and sys.stdout.isatty(), log=print))
    print()
    _print_summary(summary, prog="meca demo")
    mcap = summary["per_mission"][0]["mcap"] if summary["per_mission"] else None
    print(f"flight log: {mcap}" if mcap else "no flight log was written")
    if mcap:  # the review report, by the same command a user runs on any flight log
        import subprocess

        print(f"\n$ meca log review {mcap}")
        sys.stdout.flush()
        subprocess.run([sys.executable, "-m", "onboard", "log", "review", mcap], check=False)
    return 0
