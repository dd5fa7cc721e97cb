"""A live Foxglove view of the ground station: foxglove-sdk's WebSocket server (`meca ground --foxglove`).

Channels (JSON encoding, jsonschema schemas):

    /scene          foxglove.SceneUpdate of the newest mocap frame, at most SCENE_RATE_HZ: the recorder's
                    topic, builder (ground.foxglove.scene_update) and schema bytes, so a live view and a
                    recorded flight open in the same layout
    /tf             foxglove.FrameTransforms of the same frame, sent just before its scene: world -> each
                    robot and target (ground.foxglove.frame_transforms, the recorder's topic and schema)
    /log            foxglove.Log of the station's mission events and robot health changes: the recorder's
                    topic and schema
    meca/<fleet>/mocap                  meca.MocapFrame: the newest frame, at most SCENE_RATE_HZ
    meca/<fleet>/robot/<id>/status      meca.RobotStatus of each robot, its newest at PUBLISH_HZ
    meca/<fleet>/ground/mission_state   meca.MissionState, the newest at PUBLISH_HZ
                    the fleet's own topics as the recorder records them: the key as topic, the payload
                    bytes as they came over zenoh (those that pass strict decoding), the JSON Schema of
                    onboard.protocol.SCHEMAS with the recorder's bytes (`wire_schema`). They need the
                    station's zenoh session (`session`); deploy/foxglove/layout.json reads only these and
                    /scene and /log, so it shows a live station and a recorded flight alike
    /fleet          meca.FleetLive: the mission state and one row per robot (a Table panel)
    /robot/<id>     meca.RobotLive per robot, for Plot panels: speed [m/s] from the mocap frame's velocity,
                    ring error [m] (distance to the robot's target minus rho, while it has a group), the
                    age of the frame its agent used [ms], inference latency p99 [us], status latency [ms]

The station only hands over references (`offer_frame` from the bridge thread, `update` from its loop,
`log_event`; the zenoh callbacks of the fleet topics only store the newest payload): a thread of this class
builds and sends the messages at PUBLISH_HZ, and builds none for a channel that no client subscribes to. A
client that goes away, cleanly or not, is the SDK server's business: the thread and the other clients go on.
The server binds 127.0.0.1 unless told otherwise. `meca log replay --foxglove` (ground.replay_foxglove) feeds
a view the same way from a flight log (`relay_fleet_topics`, `offer_raw` in place of the zenoh session).
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import threading
from collections.abc import Mapping
from typing import Any

import foxglove as fg

from ground import foxglove
from ground.recorder import LOG_TOPIC, SCENE_TOPIC, TF_TOPIC
from ground.roster import RobotHealth
from onboard import keys, protocol
from onboard.clock import Clock
from onboard.errors import ConfigError
from onboard.protocol import MocapFrame

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
FLEET_TOPIC = "/fleet"
ROBOT_TOPIC_PREFIX = "/robot/"
SCENE_RATE_HZ = 20.0
PUBLISH_HZ = 20.0
LOGGER_NAME = "meca.ground"
ROBOT_SCHEMA_NAME = "meca.RobotLive"
FLEET_SCHEMA_NAME = "meca.FleetLive"


def robot_topic(robot_id: str) -> str:
    """The per-robot plot channel of a robot: /robot/<id>."""
    return f"{ROBOT_TOPIC_PREFIX}{robot_id}"


def fleet_topics(fleet: str, robot_ids: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The fleet's own topics (zenoh keys) a live view with a session relays, as the recorder records them."""
    return (
        keys.mocap(fleet),
        keys.mission_state(fleet),
        *(keys.robot_status(fleet, r) for r in robot_ids),
    )


def topics(robot_ids: tuple[str, ...] | list[str], fleet: str | None = None) -> tuple[str, ...]:
    """Every topic a live view of these robots advertises (with `fleet`: the relayed fleet topics too)."""
    relayed = () if fleet is None else fleet_topics(fleet, robot_ids)
    return (SCENE_TOPIC, TF_TOPIC, LOG_TOPIC, *relayed, FLEET_TOPIC, *(robot_topic(r) for r in robot_ids))


def wire_schema(name: str) -> bytes:
    """The JSON Schema of a fleet message (onboard.protocol.SCHEMAS) with the bytes the recorder writes for it
    (ground.recorder.FlightRecorder._write_sample)."""
    return json.dumps(protocol.SCHEMAS[name], indent=1).encode()


def _wire_class(topic: str) -> type:
    return protocol.MESSAGE_TYPES[protocol.TOPIC_SCHEMAS[keys.parse(topic).topic]]


_NUM_OR_NULL = {"type": ["number", "null"]}
_STR_OR_NULL = {"type": ["string", "null"]}
ROBOT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": ROBOT_SCHEMA_NAME,
    "description": "One robot as the ground station sees it; null where nothing was measured.",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "minimum": 0, "description": "station clock [ns]"},
        "robot_id": {"type": "string"},
        "health": {"enum": ["alive", "stale", "lost"]},
        "state": _STR_OR_NULL,
        "tracked": {"type": "boolean", "description": "the newest mocap frame holds it, valid"},
        "speed_mps": {**_NUM_OR_NULL, "description": "norm of the mocap velocity [m/s]"},
        "ring_error_m": {**_NUM_OR_NULL, "description": "distance to its group's target minus rho [m]"},
        "mocap_age_ms": {**_NUM_OR_NULL, "description": "age of the frame the agent used [ms]"},
        "inference_p99_us": {**_NUM_OR_NULL, "description": "agent inference latency p99 [us]"},
        "status_latency_ms": {**_NUM_OR_NULL, "description": "status receive minus send time [ms]"},
    },
    "required": [
        "t_ns",
        "robot_id",
        "health",
        "state",
        "tracked",
        "speed_mps",
        "ring_error_m",
        "mocap_age_ms",
        "inference_p99_us",
        "status_latency_ms",
    ],
    "additionalProperties": False,
}
FLEET_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": FLEET_SCHEMA_NAME,
    "description": "The mission state and every robot of the fleet, as the ground station sees them.",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "minimum": 0},
        "fleet": {"type": "string"},
        "mission_state": _STR_OR_NULL,
        "mocap_rate_hz": _NUM_OR_NULL,
        "robots": {"type": "array", "items": {k: v for k, v in ROBOT_SCHEMA.items() if k != "$schema"}},
    },
    "required": ["t_ns", "fleet", "mission_state", "mocap_rate_hz", "robots"],
    "additionalProperties": False,
}


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def robot_row(
    robot_id: str,
    health: RobotHealth | None,
    frame: MocapFrame | None,
    groups: Mapping[str, str],
    rho_m: float | None,
    t_ns: int,
) -> dict[str, Any]:
    """A meca.RobotLive message of one robot."""
    body = None if frame is None else frame.find(robot_id)
    speed = ring = None
    if body is not None and body.velocity_mps is not None:
        speed = math.hypot(*body.velocity_mps)
    target_id = groups.get(robot_id)
    target = None if frame is None or target_id is None else frame.find(target_id)
    if body is not None and target is not None and rho_m is not None:
        ring = math.dist(body.position_m, target.position_m) - float(rho_m)
    return {
        "t_ns": int(t_ns),
        "robot_id": robot_id,
        "health": "lost" if health is None else health.health,
        "state": None if health is None else health.state,
        "tracked": body is not None and bool(body.valid),
        "speed_mps": _num(speed),
        "ring_error_m": _num(ring),
        "mocap_age_ms": None if health is None else _num(health.mocap_age_ms),
        "inference_p99_us": None if health is None else _num(health.inference_p99_us),
        "status_latency_ms": None if health is None else _num(health.latency_ms),
    }


def _recorder_schema(name: str) -> fg.Schema:
    """The schema record the recorder writes for a Foxglove well-known name, byte for byte."""
    return fg.Schema(name=name, encoding="jsonschema", data=foxglove.schema_text(name))


class LiveView:
    """foxglove-sdk WebSocket server publishing the station's scene, log and per-robot channels.

    port 0 lets the OS choose (see `port` once started). radii_m: disc radius per body id or kind, as the
    recorder's. session: the station's zenoh session, whose fleet topics (`fleet_topics`) are relayed; None:
    none are, unless relay_fleet_topics: then the caller hands their payloads over with `offer_raw` (a
    replay). Thread-safe hand-over: offer_frame, offer_raw, update and log_event may be called from any thread.
    """

    def __init__(
        self,
        fleet: str,
        robot_ids: tuple[str, ...],
        clock: Clock,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        radii_m: Mapping[str, float] | None = None,
        scene_rate_hz: float = SCENE_RATE_HZ,
        session: Any = None,
        relay_fleet_topics: bool = False,
        name: str | None = None,
    ) -> None:
        if not 0 < scene_rate_hz <= PUBLISH_HZ:
            raise ValueError(f"scene_rate_hz must be in (0, {PUBLISH_HZ:g}] Hz, got {scene_rate_hz}")
        self.fleet = fleet
        self.robot_ids = tuple(robot_ids)
        self.host, self._port = host, int(port)
        self._clock = clock
        self._radii_m = {str(k): float(v) for k, v in (radii_m or {}).items()}
        self._scene_period_ns = round(1e9 / scene_rate_hz)
        self._frame: MocapFrame | None = None
        self._state: tuple[
            Mapping[str, RobotHealth], Mapping[str, str], float | None, str | None, float | None
        ]
        self._state = ({}, {}, None, None, None)
        self._logs: queue.SimpleQueue[tuple[int, str, int]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._channels: dict[str, fg.Channel] = {}
        self._context: fg.Context | None = None
        self._session = session
        self._subscribers: list[Any] = []
        # newest payload per relayed topic: (bytes, receive time [ns]), replaced whole by the zenoh callbacks
        self._raw: dict[str, tuple[bytes, int]] = {}
        relay = session is not None or relay_fleet_topics
        self._raw_topics = fleet_topics(fleet, self.robot_ids) if relay else ()
        self._name = name or f"meca ground {fleet}"
        self._mocap_topic = keys.mocap(fleet)

    @property
    def port(self) -> int:
        """The port the server listens on (the chosen one when started with port 0)."""
        return self._server.port if self._server is not None else self._port

    def start(self) -> None:
        """Start the WebSocket server, advertise the channels and start the publishing thread."""
        # Its own context, so the channels of another view or the SDK's globals stay apart; held here, since
        # the channels close when their context is garbage-collected.
        self._context = context = fg.Context()
        self._server = fg.start_server(name=self._name, host=self.host, port=self._port, context=context)
        well_known = (
            (SCENE_TOPIC, foxglove.SCENE_UPDATE),
            (TF_TOPIC, foxglove.FRAME_TRANSFORMS),
            (LOG_TOPIC, foxglove.LOG),
        )
        for topic, name in well_known:
            self._channels[topic] = fg.Channel(
                topic, schema=_recorder_schema(name), message_encoding="json", context=context
            )
        self._channels[FLEET_TOPIC] = fg.Channel(FLEET_TOPIC, schema=FLEET_SCHEMA, context=context)
        for rid in self.robot_ids:
            self._channels[robot_topic(rid)] = fg.Channel(
                robot_topic(rid), schema=ROBOT_SCHEMA, context=context
            )
        for topic in self._raw_topics:
            name = _wire_class(topic).SCHEMA_NAME
            schema = fg.Schema(name=name, encoding="jsonschema", data=wire_schema(name))
            self._channels[topic] = fg.Channel(topic, schema=schema, message_encoding="json", context=context)
        if self._session is not None:
            wanted = set(self._raw_topics)

            def on_sample(sample: Any) -> None:
                key = str(sample.key_expr)
                if key in wanted:
                    self._raw[key] = (sample.payload.to_bytes(), self._clock.now_ns())

            for key in (keys.mocap(self.fleet), keys.mission_state(self.fleet), keys.all_status(self.fleet)):
                self._subscribers.append(self._session.declare_subscriber(key, on_sample))
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop publishing and stop the server; idempotent."""
        self._stop.set()
        for sub in self._subscribers:
            with contextlib.suppress(Exception):  # the session may already be closed
                sub.undeclare()
        self._subscribers.clear()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        if self._server is not None:
            with contextlib.suppress(Exception):  # the server may already be down at exit
                self._server.stop()
            self._server = None
        self._context = None

    # --- Hand-over (cheap, any thread) --------------------------------------------------------------------

    def offer_frame(self, frame: MocapFrame) -> None:
        """The newest mocap frame (the bridge's callback): only stored."""
        self._frame = frame

    def offer_raw(self, topic: str, payload: bytes, recv_ns: int) -> None:
        """The newest payload of a relayed fleet topic and its receive time [ns], as the zenoh callback stores
        it; ignored for a topic this view does not relay."""
        if topic in self._raw_topics:
            self._raw[topic] = (payload, int(recv_ns))

    def subscribed(self) -> bool:
        """Whether a client subscribes to any channel of this view now."""
        return any(ch.has_sinks() for ch in list(self._channels.values()))

    def update(
        self,
        robots: Mapping[str, RobotHealth],
        groups: Mapping[str, str] | None,
        rho_m: float | None,
        mission_state: str | None = None,
        mocap_rate_hz: float | None = None,
    ) -> None:
        """The station's roster snapshot, groups (robot id -> target id), rho [m] and mission state: stored as
        they are (the station replaces them rather than changing them in place)."""
        self._state = (robots, groups or {}, rho_m, mission_state, mocap_rate_hz)

    def log_event(self, level: str, message: str, t_ns: int | None = None) -> None:
        """A foxglove.Log line on /log (level: debug, info, warning, error, fatal)."""
        lvl = foxglove.log_level(level)
        self._logs.put((lvl, str(message), self._clock.now_ns() if t_ns is None else int(t_ns)))

    # --- Publishing thread --------------------------------------------------------------------------------

    def _run(self) -> None:
        period_s = 1.0 / PUBLISH_HZ
        last_frame: MocapFrame | None = None
        next_scene_ns = 0
        sent: dict[str, bytes] = {}  # the payload last sent per relayed topic
        next_mocap_ns = [0]
        while not self._stop.wait(period_s):
            try:
                last_frame, next_scene_ns = self._publish(last_frame, next_scene_ns)
                self._relay(sent, next_mocap_ns)
            except Exception as exc:  # noqa: BLE001 - a bad message must not end the view; the log says why
                with contextlib.suppress(Exception):
                    self._log(foxglove.log_level("error"), f"live view: {exc!r}", self._clock.now_ns())

    def _log(self, level: int, message: str, t_ns: int) -> None:
        ch = self._channels.get(LOG_TOPIC)
        if ch is not None:
            ch.log(foxglove.log_message(level, message, t_ns, LOGGER_NAME), log_time=t_ns)

    def _publish(self, last_frame: MocapFrame | None, next_scene_ns: int) -> tuple[MocapFrame | None, int]:
        channels = self._channels
        now = self._clock.now_ns()
        while True:
            try:
                level, message, t_ns = self._logs.get_nowait()
            except queue.Empty:
                break
            self._log(level, message, t_ns)
        frame = self._frame
        robots, groups, rho, mission_state, rate = self._state
        scene = channels.get(SCENE_TOPIC)
        if frame is not None and frame is not last_frame and now >= next_scene_ns and scene is not None:
            last_frame, next_scene_ns = frame, now + self._scene_period_ns
            tf = channels.get(TF_TOPIC)
            if tf is not None and tf.has_sinks():  # the frames first: the scene's bodies are drawn in them
                tf.log(foxglove.frame_transforms(frame, frame.t_ns), log_time=now)
            if scene.has_sinks():
                msg = foxglove.scene_update(frame, dict(groups) or None, rho, frame.t_ns, self._radii_m)
                scene.log(msg, log_time=now)
        rows = []
        fleet = channels.get(FLEET_TOPIC)
        for rid in self.robot_ids:
            ch = channels.get(robot_topic(rid))
            if ch is None or not (ch.has_sinks() or (fleet is not None and fleet.has_sinks())):
                continue
            row = robot_row(rid, robots.get(rid), frame, groups, rho, now)
            rows.append(row)
            if ch.has_sinks():
                ch.log(row, log_time=now)
        if fleet is not None and fleet.has_sinks():
            fleet.log(
                {
                    "t_ns": now,
                    "fleet": self.fleet,
                    "mission_state": mission_state,
                    "mocap_rate_hz": _num(rate),
                    "robots": rows,
                },
                log_time=now,
            )
        return last_frame, next_scene_ns

    def _relay(self, sent: dict[str, bytes], next_mocap_ns: list[int]) -> None:
        """The newest payload of each relayed fleet topic, once, if a client subscribes and it decodes strictly
        (the recorder keeps the others apart, on a raw channel that this view does not have); mocap at most
        at the scene's rate."""
        now = self._clock.now_ns()
        for topic in self._raw_topics:
            got = self._raw.get(topic)
            ch = self._channels.get(topic)
            if got is None or ch is None or sent.get(topic) is got[0] or not ch.has_sinks():
                continue
            if topic == self._mocap_topic:
                if now < next_mocap_ns[0]:
                    continue
                next_mocap_ns[0] = now + self._scene_period_ns
            payload, recv_ns = got
            sent[topic] = payload
            try:
                protocol.decode(_wire_class(topic), payload)
            except protocol.WireError:
                continue
            ch.log(payload, log_time=recv_ns)


def start_view(live: LiveView, option: str = "--foxglove") -> None:
    """Start `live`; a port that is taken, or a host that is not an address of this machine, is a
    ConfigError naming the option and host:port (one line, exit code 2 from the CLI)."""
    try:
        live.start()
    except RuntimeError as exc:
        live.close()
        raise ConfigError(f"{option}: cannot listen on {live.host}:{live._port}: {exc}") from None


# --- The layout (deploy/foxglove/layout.json) -----------------------------------------------------------------


def _plot(title: str, series: list[tuple[str, str]]) -> Any:
    from foxglove import layouts as fl

    paths = [
        fl.PlotSeries(label=label, value=value, timestamp_method="receiveTime") for label, value in series
    ]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths))


def layout(fleet: str, robot_ids: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """The Foxglove layout of deploy/foxglove/layout.json, built with foxglove-sdk's layout builder: it reads
    only topics that a live view and a flight log both carry (/scene, /log and the fleet's own topics), so it
    opens either alike. Plots use message paths on the status and mocap topics (a filter picks a robot's
    body out of the frame)."""
    from foxglove import layouts as fl

    status = {r: keys.robot_status(fleet, r) for r in robot_ids}
    mocap, state = keys.mocap(fleet), keys.mission_state(fleet)

    def body(rid: str, axis: int) -> str:
        return f'{mocap}.bodies[:]{{id=="{rid}"}}.velocity_mps[{axis}]'

    def item(proportion: float, panel: Any) -> Any:
        return fl.SplitItem(proportion=proportion, content=panel)

    arena = fl.ThreeDeePanel(
        title="arena",
        config=fl.ThreeDeeConfig(
            layers={
                "grid": fl.BaseRendererGridLayerSettings(layer_id="foxglove.Grid", frame_id=foxglove.FRAME_ID)
            },
            topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
            # the 3D panel reads every FrameTransforms topic (/tf) by itself: small axes at each body, no labels
            # (the scene's texts name them)
            scene=fl.BaseRendererSceneSettings(
                transforms=fl.BaseRendererTransforms(show_label=False, axis_size=0.08)
            ),
            follow_tf=foxglove.FRAME_ID,
        ),
    )
    left = fl.SplitContainer(
        direction="column",
        items=[
            item(3, arena),
            item(2, fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=LOG_TOPIC))),
        ],
    )
    right = fl.SplitContainer(
        direction="column",
        items=[
            item(2, fl.TablePanel(title="mocap bodies", config=fl.TableConfig(topic_path=f"{mocap}.bodies"))),
            item(2, fl.RawMessagesPanel(title="mission", config=fl.RawMessagesConfig(topic_path=state))),
            item(2, _plot("velocity x [m/s] (mocap)", [(r, body(r, 0)) for r in robot_ids])),
            item(2, _plot("velocity y [m/s] (mocap)", [(r, body(r, 1)) for r in robot_ids])),
            item(
                2, _plot("mocap age at the agent [ms]", [(r, f"{t}.mocap_age_ms") for r, t in status.items()])
            ),
            item(2, _plot("inference p99 [us]", [(r, f"{t}.latency_p99_us") for r, t in status.items()])),
        ],
    )
    built = fl.Layout(content=fl.SplitContainer(direction="row", items=[item(3, left), item(2, right)]))
    return json.loads(built.to_json())


def layout_text(fleet: str, robot_ids: tuple[str, ...] | list[str]) -> str:
    """`layout` as the file holds it."""
    return json.dumps(layout(fleet, robot_ids), indent=2) + "\n"
