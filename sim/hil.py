"""`meca hil`: the whole stack as separate OS processes over zenoh on loopback, against the pymunk plant.

One run starts a zenoh router, the plant (`meca sim plant`), one agent per enabled robot (`meca onboard`) and,
for every mission, a ground station (`meca ground --start --once --record`), all as real processes that only
talk zenoh (clients of the router on 127.0.0.1). Between missions the plant is reset to a new seed; agents are
restarted only when a mission killed or e-stopped them (e-stop is latched for the life of an agent). Faults come
from a YAML file (see `sim.faults.load_faults`); each applied fault is reported with its clock time (`t_ns`,
the clock every process of the run shares, so it compares with the MCAP's log times).

Clean-up: every child runs in its own process group and is ended, SIGTERM to the group then SIGKILL, whatever
happens: a mission that fails, a child that dies (the router, the plant or an agent exiting on its own is an
error that names the process, its exit code and the last line of its log, `HilError`), an exception, or a
SIGTERM / SIGHUP / SIGINT to `meca hil` itself (turned into KeyboardInterrupt so the clean-up runs). The
processes and signals are handled by `sim.children`.

Outcome of a mission: the ground station's last MissionState (paper and strict success, elapsed time) and the
plant's ground truth (contacts by kind, minimum separations, command latency).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from onboard import keys
from onboard.clock import Clock, clock_from_env
from onboard.config import fleet_key, load_fleet, load_mission
from onboard.errors import ConfigError, MecaError
from onboard.model import file_sha256
from onboard.protocol import MissionCommand, MissionSigner, WireError, decode_mission_state, encode
from sim.children import Children, ignore_stop_signals, signals_interrupt
from sim.faults import Fault, FaultPlan

ESTOP_RESEND_S = 0.5  # a fault e-stop is re-sent, freshly signed, for this long [s] (as `meca mission estop`)
ESTOP_RESEND_PERIOD_S = 0.05
LOOP_S = 0.01  # the orchestrator's loop period [s, clock time]


class HilError(MecaError):
    """A process of the HIL run could not start or died: the message names it, its exit code and its log."""


@dataclass(frozen=True)
class HilOptions:
    fleet: Path = Path("deploy/fleet.yaml")
    mission: Path = Path("deploy/mission.yaml")
    missions: int = 1
    seed: int = 0
    faults: FaultPlan = FaultPlan()
    out_dir: Path = Path("runs/hil")
    model: Path | None = None  # default: the mission's model
    manifest: Path | None = None
    time_scale: float = 1.0
    view: bool = False  # the ground station's live view on this terminal (demo)
    foxglove_port: int | None = None  # each mission's ground station serves Foxglove there (127.0.0.1)
    ready_timeout_s: float = 20.0
    log: Callable[[str], None] = print


@dataclass
class MissionResult:
    """One mission: verdict (state NONE when no verdict was heard), truth, the flight log, applied faults
    ({"kind", "at_s", "t_ns": clock time it was applied, "robot", "body"}), and `error` when something broke
    (the ground station crashed or hung, an agent died on its own: {"agent-r2": exit code})."""

    index: int
    seed: int
    state: str = "NONE"
    reason: str = ""
    success_paper: bool = False
    success_strict: bool = False
    elapsed_s: float | None = None
    contacts: dict = field(default_factory=dict)
    min_separation_m: dict = field(default_factory=dict)
    latency_ms_p99: float | None = None
    plant_mocap: dict = field(default_factory=dict)  # the plant's mocap counts since it started
    ground_rc: int | None = None
    mcap: str | None = None
    faults: list = field(default_factory=list)
    applied: list = field(default_factory=list)
    agents_exited: dict = field(default_factory=dict)
    error: str = ""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_zenoh_configs(folder: Path, port: int) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    router = folder / "router.json5"
    client = folder / "client.json5"
    router.write_text(
        json.dumps(
            {
                "mode": "router",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            },
            indent=2,
        )
    )
    client.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            },
            indent=2,
        )
    )
    return router, client


class Observer:
    """The run's own zenoh client: mission states, plant truth, liveliness; sends plant controls, fault
    e-stops (signed with the fleet key as sender `hil`) and stray unsigned commands."""

    def __init__(self, client_config: Path, fleet: str, key: bytes, clock: Clock) -> None:
        import zenoh

        from onboard.zsession import ZenohSession, load_config

        self.fleet = fleet
        self.clock = clock
        self._zs = ZenohSession(load_config(client_config), handle_signals=False)
        s = self._zs.session
        self.lock = threading.Lock()
        self.state = None
        self.running_t_ns: int | None = None  # t_ns of the first RUNNING state of the current mission
        self.terminal = None
        self.truth: dict | None = None
        self.alive: set[str] = set()
        self._subs = [
            s.declare_subscriber(keys.mission_state(fleet), self._on_state),
            s.declare_subscriber(keys.plant_truth(fleet), self._on_truth),
            s.liveliness().declare_subscriber(keys.alive_all(fleet), self._on_alive, history=True),
        ]
        self._control = s.declare_publisher(keys.plant_control(fleet))
        # as the ground station's own mission publisher (ground.station.mission_publisher): reliable, top
        # priority, not batched, dropped rather than blocking on a congested link; the e-stop is re-sent
        self._mission = s.declare_publisher(
            keys.mission(fleet),
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._signer = MissionSigner(key, fleet, sender="hil", clock=clock.now_ns)
        self._seq = clock.now_ns()
        self._estop: tuple[str, int] | None = None  # (mission id, re-send until [clock ns])
        self._next_estop_ns = 0

    def new_mission(self) -> None:
        with self.lock:
            self.state = self.terminal = self.running_t_ns = None

    def _on_state(self, sample) -> None:
        try:
            st = decode_mission_state(bytes(sample.payload.to_bytes()))
        except WireError:
            return
        with self.lock:
            self.state = st
            if self.running_t_ns is None and st.state == "RUNNING":
                self.running_t_ns = st.t_ns
            if self.terminal is None and st.state in ("SUCCEEDED", "ABORTED", "TIMED_OUT"):
                self.terminal = st  # the verdict as of the transition (robots drift after they stop)

    def _on_truth(self, sample) -> None:
        try:
            truth = json.loads(bytes(sample.payload.to_bytes()))
        except ValueError:
            return
        with self.lock:
            self.truth = truth

    def _on_alive(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
            else:
                self.alive.discard(key)

    def control(
        self, action: str, body: str = "", duration_s: float = 0.0, value: float | None = None
    ) -> None:
        from sim.plant import PlantControl, encode_control

        self._seq += 1
        msg = PlantControl(
            seq=self._seq,
            t_ns=self.clock.now_ns(),
            action=action,
            body=body,
            duration_s=float(duration_s),
            value=value,
        )
        self._control.put(encode_control(msg))

    def estop(self) -> None:
        """Send a signed e-stop now and keep re-sending it, freshly signed, for ESTOP_RESEND_S (`pump`)."""
        with self.lock:
            mission_id = self.state.mission_id if self.state is not None else ""
        now = self.clock.now_ns()
        self._estop = (mission_id or "hil-estop", now + round(ESTOP_RESEND_S * 1e9))
        self._next_estop_ns = now
        self.pump()

    def pump(self) -> None:
        """Due re-sends (call every loop)."""
        if self._estop is None:
            return
        now = self.clock.now_ns()
        mission_id, until = self._estop
        if now > until:
            self._estop = None
        elif now >= self._next_estop_ns:
            self._mission.put(self._signer.sign("estop", mission_id))
            self._next_estop_ns = now + round(ESTOP_RESEND_PERIOD_S * 1e9)

    def stray_command(self, kind: str) -> None:
        """An unsigned mission command, as a stray process on the network would send it."""
        now = self.clock.now_ns()
        cmd = MissionCommand(
            seq=now, t_ns=now, kind=kind, mission_id="stray", fleet=self.fleet, sender="stray", params={}
        )
        self._mission.put(encode(cmd))

    def close(self) -> None:
        self._zs.close()


@dataclass
class _Run:
    """What one `run_hil` call shares between its missions."""

    opts: HilOptions
    clock: Clock
    kids: Children
    observer: Observer
    fleet: str
    robots: list[str]
    common: list[str]
    client_cfg: Path
    out: Path
    time_limit_s: float
    model_args: list[str]

    def start_agent(self, rid: str) -> None:
        self.kids.start(
            f"agent-{rid}",
            ["onboard", "--robot", rid, *self.common, *self.model_args, "--zenoh", str(self.client_cfg)],
        )

    def check_infrastructure(self) -> None:
        """HilError when the router or the plant has died (no later mission could fly)."""
        for name in ("router", "plant"):
            proc = self.kids.procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise HilError(self.kids.describe(name, proc.returncode))


def run_hil(opts: HilOptions) -> dict:
    """Run `opts.missions` HIL missions; return the summary dict (`--json` of `meca hil`).

    Raises HilError (a MecaError: one line, exit code 2) when a process of the run fails to come up or the
    router or the plant dies; every child is ended before it returns or raises.
    """
    fleet = load_fleet(opts.fleet)
    mission = load_mission(opts.mission)
    key = fleet_key(fleet)
    robots = [r.id for r in fleet.enabled_robots]
    for f in opts.faults.faults:
        if f.kind == "kill_agent" and f.robot not in robots:
            raise ConfigError(
                f"fault kill_agent: robot {f.robot!r} is not an enabled robot ({', '.join(robots)})"
            )
    out = Path(opts.out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "flights").mkdir(parents=True, exist_ok=True)
    port = free_port()
    router_cfg, client_cfg = _write_zenoh_configs(out / "zenoh", port)
    env = dict(os.environ)
    epoch_ns = clock_from_env(1.0).now_ns()
    env["MECA_TIME_SCALE"] = str(opts.time_scale)
    env["MECA_EPOCH_NS"] = str(epoch_ns)
    env.pop("MECA_ZENOH", None)
    clock = clock_from_env(opts.time_scale, epoch_ns)  # the clock of every child
    common = ["--fleet", str(opts.fleet), "--mission", str(opts.mission)]
    model_args = []
    if opts.model is not None:
        model_args += ["--model", str(opts.model)]
    if opts.manifest is not None:
        model_args += ["--manifest", str(opts.manifest)]
    kids = Children(out / "logs", env)
    results: list[MissionResult] = []
    observer = None
    with signals_interrupt():
        try:
            kids.start("router", ["router", "--zenoh", str(router_cfg)])
            _wait_listening(port, kids, "router", clock, opts.ready_timeout_s)  # clients give up at once
            kids.start(
                "plant", ["sim", "plant", *common, "--zenoh", str(client_cfg), "--seed", str(opts.seed)]
            )
            observer = Observer(client_cfg, fleet.fleet, key, clock)
            run = _Run(
                opts, clock, kids, observer, fleet.fleet, robots, common, client_cfg, out,
                mission.time_limit_s, model_args,
            )  # fmt: skip
            for rid in robots:
                run.start_agent(rid)
            _wait_alive(run)
            opts.log(
                f"hil: router on 127.0.0.1:{port}, plant and {len(robots)} agents up; logs in {out / 'logs'}"
            )
            for m in range(opts.missions):
                seed = opts.seed * 10_000 + m
                res = _one_mission(run, m, seed)
                results.append(res)
                elapsed = None if res.elapsed_s is None else round(res.elapsed_s, 2)
                opts.log(
                    f"hil: mission {m + 1}/{opts.missions} seed {seed}: {res.state}"
                    f" (paper {'yes' if res.success_paper else 'no'},"
                    f" strict {'yes' if res.success_strict else 'no'}, {elapsed} s);"
                    f" plant contacts {format_contacts(res.contacts)}"
                    + (f"; ERROR: {res.error}" if res.error else "")
                )
                run.check_infrastructure()
                if m + 1 < opts.missions:
                    _restart_agents(run, res)
        finally:
            ignore_stop_signals()
            if observer is not None:
                with contextlib.suppress(Exception):  # the children must go whatever zenoh says
                    observer.close()
            kids.close()
    summary = summarize(results)
    model = Path(opts.model) if opts.model is not None else mission.model
    summary["model"] = str(model)
    summary["model_sha256"] = file_sha256(model)  # the figures belong to this model file
    return summary


def _wait_listening(port: int, kids: Children, name: str, clock: Clock, timeout_s: float) -> None:
    """Until something accepts TCP connections on 127.0.0.1:port; HilError when child `name` exits first."""
    deadline = clock.now_ns() + round(timeout_s * 1e9)
    wake = threading.Event()
    while clock.now_ns() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        proc = kids.procs[name]
        if proc.poll() is not None:
            raise HilError(f"{kids.describe(name, proc.returncode)}; it did not come up")
        clock.wait(wake, 0.05)
    raise HilError(
        f"{name} does not listen on 127.0.0.1:{port} after {timeout_s:g} s (log: {kids.log_path(name)})"
    )


def _restart_agents(run: _Run, res: MissionResult) -> None:
    """An e-stopped agent stays latched and a killed one is gone: restart them for the next mission."""
    kids = run.kids
    dead = [
        r for r in run.robots if f"agent-{r}" not in kids.procs or kids.procs[f"agent-{r}"].poll() is not None
    ]
    if any(f["kind"] == "estop" for f in res.applied):
        dead = run.robots
    if dead:
        for rid in dead:
            kids.stop(f"agent-{rid}")
            run.start_agent(rid)
        _wait_alive(run)


def _wait_alive(run: _Run) -> None:
    """Until every agent's and the plant's liveliness tokens are seen; HilError when a child exits first
    or ready_timeout_s passes."""
    observer, kids, clock = run.observer, run.kids, run.clock
    want = {keys.alive(run.fleet, "robot", r) for r in run.robots}
    deadline = clock.now_ns() + round(run.opts.ready_timeout_s * 1e9)
    wake = threading.Event()
    have: set[str] = set()
    while clock.now_ns() < deadline:
        with observer.lock:
            have = set(observer.alive)
        if want <= have and any("/alive/plant/" in k for k in have):
            return
        for name, rc in kids.exited().items():
            raise HilError(f"{kids.describe(name, rc)}; it did not come up")
        clock.wait(wake, 0.05)
    missing = sorted(r for r in run.robots if keys.alive(run.fleet, "robot", r) not in have)
    raise HilError(
        f"not alive after {run.opts.ready_timeout_s:g} s: {', '.join(missing) or 'plant'}"
        f" (logs in {kids.log_dir})"
    )


def _one_mission(run: _Run, m: int, seed: int) -> MissionResult:
    opts, kids, observer, clock = run.opts, run.kids, run.observer, run.clock
    res = MissionResult(index=m, seed=seed, faults=list(opts.faults.for_mission(m)))
    observer.control("reset", value=float(seed))
    wake = threading.Event()
    clock.wait(wake, 0.3)  # the plant resets before the station looks at the fleet
    observer.new_mission()
    before = set((run.out / "flights").glob("*.mcap"))
    args = [
        "ground",
        *run.common,
        "--zenoh",
        str(run.client_cfg),
        "--record",
        str(run.out / "flights"),
        "--start",
        "--once",
        "--ready-timeout",
        str(opts.ready_timeout_s),
    ]
    if not opts.view:
        args.append("--no-view")
    if opts.foxglove_port is not None:
        args += ["--foxglove", str(opts.foxglove_port)]
    name = f"ground-{m}"
    proc = kids.start(name, args, stdout_to_terminal=opts.view)  # the live view goes to this terminal
    pending = list(res.faults)
    killed: set[str] = set()
    limit_ns = clock.now_ns() + round((opts.ready_timeout_s + run.time_limit_s + 30.0) * 1e9)
    while proc.poll() is None and clock.now_ns() < limit_ns:
        with observer.lock:
            t_run = observer.running_t_ns
        if t_run is not None:
            while pending and clock.now_ns() >= t_run + round(pending[0].at_s * 1e9):
                f = pending.pop(0)
                res.applied.append(_apply_fault(f, run))
                if f.kind == "kill_agent":
                    killed.add(f"agent-{f.robot}")
        observer.pump()
        for child, rc in kids.exited().items():
            if child.startswith("agent-") and child not in killed and child not in res.agents_exited:
                res.agents_exited[child] = rc
                opts.log(f"hil: {kids.describe(child, rc)}")
            elif child in ("router", "plant"):
                run.check_infrastructure()
        clock.wait(wake, LOOP_S)
    hung = proc.poll() is None
    res.ground_rc = kids.stop(name, timeout_s=5.0)
    clock.wait(wake, 0.25)  # the plant's next truth message
    with observer.lock:
        terminal, truth = observer.terminal, observer.truth
        st = terminal or observer.state
    if st is not None:
        res.state = st.state
        res.reason = st.reason
        res.elapsed_s = st.elapsed_s
        res.success_paper = st.state == "SUCCEEDED" and bool(st.success_paper)
        res.success_strict = st.state == "SUCCEEDED" and bool(st.success_strict)
    if truth is not None:
        res.contacts = dict(truth.get("contacts", {}))
        res.min_separation_m = dict(truth.get("min_separation_m", {}))
        res.latency_ms_p99 = (truth.get("cmd_latency_ms") or {}).get("p99")
        res.plant_mocap = dict(truth.get("mocap") or {})
    errors = []
    if hung:
        errors.append(f"{name} did not end within the mission's time (stopped)")
    elif res.ground_rc not in (0, 1) or terminal is None:
        errors.append(kids.describe(name, res.ground_rc) + ("" if terminal else ", no verdict"))
    errors += [kids.describe(a, rc) for a, rc in res.agents_exited.items()]
    res.error = "; ".join(errors)
    if res.ground_rc == 2:  # a user error (configuration, key, zenoh config): every mission would fail
        raise HilError(kids.describe(name, 2))
    new = sorted(set((run.out / "flights").glob("*.mcap")) - before)
    res.mcap = str(new[-1]) if new else None
    return res


def _apply_fault(f: Fault, run: _Run) -> dict:
    """Apply one fault now; returns what was done, with the clock time [ns] just before it was done (so any
    effect recorded anywhere comes after it)."""
    observer, kids = run.observer, run.kids
    what = {"kind": f.kind, "at_s": f.at_s, "robot": f.robot, "body": f.body, "t_ns": run.clock.now_ns()}
    if f.kind == "dropout":
        observer.control("dropout", duration_s=f.duration_s, value=100.0 if f.value is None else f.value)
    elif f.kind in ("latency", "noise"):
        observer.control(f.kind, duration_s=f.duration_s, value=f.value or 0.0)
    elif f.kind == "occlude":
        observer.control("occlude", body=f.body, duration_s=f.duration_s)
    elif f.kind == "kill_agent":
        if not kids.kill9(f"agent-{f.robot}"):
            what["error"] = f"agent-{f.robot} was not running"
    elif f.kind == "estop":
        observer.estop()
    elif f.kind == "stray_command":
        observer.stray_command(f.command)
    run.opts.log(f"hil: fault at {f.at_s:.2f} s: {f.kind} {f.body or f.robot or ''}".rstrip())
    return what


# The plant's contact kinds (sim.plant.CONTACT_KINDS) in the order a summary names them. A contact's total
# leaves robot-target touches out: encircling robots brush their target, which is no collision.
CONTACT_ORDER = (
    "robot_robot",
    "robot_obstacle",
    "robot_wall",
    "target_target",
    "target_obstacle",
    "target_wall",
    "robot_target",
)
UNCOUNTED_CONTACTS = ("robot_target",)
# Skipped mocap captures per capture (since the plant started, its start-up included) from which a summary
# says the plant fell behind real time: a plant that misses one capture in twenty is starved of CPU.
BEHIND_FRACTION = 0.05


def contacts_total(contacts: dict) -> int:
    """Contact events of every kind but robot-target (UNCOUNTED_CONTACTS)."""
    return int(sum(v for k, v in contacts.items() if k not in UNCOUNTED_CONTACTS))


def format_contacts(contacts: dict) -> str:
    """'5 (robot-robot 0, ..., target-target 2, ...; robot-target 4 not counted)': the total, then every
    kind the plant reported by name."""
    kinds = [k for k in CONTACT_ORDER if k in contacts] + sorted(set(contacts) - set(CONTACT_ORDER))
    counted = [f"{k.replace('_', '-')} {int(contacts[k])}" for k in kinds if k not in UNCOUNTED_CONTACTS]
    uncounted = [f"{k.replace('_', '-')} {int(contacts[k])}" for k in kinds if k in UNCOUNTED_CONTACTS]
    text = f"{contacts_total(contacts)} ({', '.join(counted) or 'none reported'}"
    return text + (f"; {', '.join(uncounted)} not counted)" if uncounted else ")")


def _contact_kinds(results: list[MissionResult]) -> list[str]:
    """The robot kinds always, the other kinds the plant reported, in CONTACT_ORDER (unknown ones last)."""
    seen = {k for r in results for k in r.contacts} | {k for k in CONTACT_ORDER if k.startswith("robot_")}
    return [k for k in CONTACT_ORDER if k in seen] + sorted(seen - set(CONTACT_ORDER))


def _behind(results: list[MissionResult]) -> dict:
    """How far the plant fell behind real time over the run: mocap captures it made and skipped (counts
    since the plant started, so the last mission's are the run's), the skipped fraction and whether it
    reaches BEHIND_FRACTION."""
    last = next((r.plant_mocap for r in reversed(results) if r.plant_mocap), {})
    captured, skipped = int(last.get("captured", 0)), int(last.get("skipped", 0))
    fraction = skipped / (captured + skipped) if captured + skipped else None
    return {
        "captured": captured,
        "skipped": skipped,
        "skipped_fraction": fraction,
        "fell_behind": fraction is not None and fraction >= BEHIND_FRACTION,
    }


def summarize(results: list[MissionResult]) -> dict:
    """The run's summary (`meca hil --json`). contacts: the plant's events by kind (every kind it reports),
    contacts_total: those of every kind but robot-target, collisions: robot-robot and robot-obstacle only.
    latency_ms_p99: the worst mission's p99 of the command age at the plant (the agent's stamp t_ns ->
    the plant received it). plant_mocap: the plant's captures and those it skipped for falling behind."""
    n = len(results)
    ok = [r for r in results if r.success_paper]

    def total(kind: str) -> int:
        return int(sum(r.contacts.get(kind, 0) for r in results))

    def min_sep(kind: str) -> float | None:
        vals = [r.min_separation_m.get(kind) for r in results if r.min_separation_m.get(kind) is not None]
        return min(vals) if vals else None

    lats = [r.latency_ms_p99 for r in results if r.latency_ms_p99 is not None]
    return {
        "missions": n,
        "success_rate": len(ok) / n if n else 0.0,
        "success_rate_strict": sum(r.success_strict for r in results) / n if n else 0.0,
        "mel_s": (sum(r.elapsed_s for r in ok) / len(ok)) if ok else None,
        "collisions": total("robot_robot") + total("robot_obstacle"),
        "missions_with_collision": sum(
            1 for r in results if r.contacts.get("robot_robot", 0) + r.contacts.get("robot_obstacle", 0)
        ),
        "contacts": {k: total(k) for k in _contact_kinds(results)},
        "contacts_total": sum(contacts_total(r.contacts) for r in results),
        # smallest robot-robot or robot-obstacle surface gap of any mission [m] (negative: overlap)
        "min_separation_m": min(
            (v for v in (min_sep("robot_robot"), min_sep("robot_obstacle")) if v is not None), default=None
        ),
        "min_separation_by_kind_m": {
            k: min_sep(k) for k in ("robot_robot", "robot_obstacle", "robot_target")
        },
        "latency_ms_p99": max(lats) if lats else None,
        "plant_mocap": _behind(results),
        "errors": [f"mission {r.index}: {r.error}" for r in results if r.error],
        "per_mission": [r.__dict__ | {"faults": [f.__dict__ for f in r.faults]} for r in results],
    }
