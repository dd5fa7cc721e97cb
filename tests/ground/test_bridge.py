"""The mocap bridge: name map, alpha-beta velocities (lag and noise measured), jump gate, lost bodies, and one
contract suite over every mocap source (sim over real zenoh, replay from a real MCAP file, mock, and
libmotioncapture's mock system when its bindings are installed)."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ground import bridge
from ground.bridge import (
    SOURCES,
    BodySpec,
    BridgeParams,
    MocapBridge,
    MotionCaptureMissing,
    SourceOptions,
    body_specs,
    bridge_source_id,
    make_source,
    obstacle_bodies,
    run_bridge,
    yaw_from_quaternion,
)
from onboard import keys, protocol
from onboard.clock import RealClock, ScaledClock
from onboard.config import load_fleet, load_mission
from onboard.errors import ConfigError
from onboard.protocol import MocapBody, MocapFrame, RawBody, RawMocapFrame
from tests.conftest import wait_until
from tests.ground.helpers import FLEET, write_files

T0 = 1_700_000_000_000_000_000
DT_NS = 10_000_000  # 100 Hz


def one_body_bridge(**params) -> MocapBridge:
    return MocapBridge({"rb": BodySpec("r1", "robot", 1.0)}, params=BridgeParams(**params))


def raw(i: int, *bodies: tuple[str, tuple[float, float]], dt_ns: int = DT_NS) -> RawMocapFrame:
    return RawMocapFrame(i, T0 + i * dt_ns, tuple(RawBody(n, p) for n, p in bodies))


def feed(b: MocapBridge, positions, dt_ns: int = DT_NS, start: int = 0) -> list[MocapBody]:
    """Feed one body ("rb") at these positions, one frame each; None leaves it out of the frame."""
    out = []
    for i, p in enumerate(positions, start=start):
        frame = b.process(raw(i, *([] if p is None else [("rb", p)]), dt_ns=dt_ns))
        out.append(frame.find("r1"))
    return out


@pytest.fixture
def configs(tmp_path: Path):
    files = write_files(
        tmp_path, 1, bodies={"r1": "meca_r1", "r2": "Robot Two", "t1": "target-1"}, disabled=("r6",)
    )
    return load_fleet(files.fleet), load_mission(files.mission)


# --- Name map and obstacles ---------------------------------------------------------------------------------


def test_body_names_map_to_fleet_ids_and_obstacles_come_from_the_mission(configs):
    fleet, mission = configs
    specs = body_specs(fleet, mission)
    assert specs["meca_r1"] == BodySpec("r1", "robot", 1.0)
    assert specs["Robot Two"].id == "r2" and specs["target-1"] == BodySpec("t1", "target", 0.4)
    assert "r6" not in specs  # disabled: no agent flies it
    b = MocapBridge(specs, obstacle_bodies(mission))
    frame = b.process(raw(0, ("meca_r1", (0.1, 0.2)), ("target-1", (0.5, 0.5)), ("wand", (9.0, 9.0))))
    assert [(x.id, x.kind) for x in frame.bodies] == [
        ("r1", "robot"),
        ("t1", "target"),
        ("o1", "obstacle"),
        ("o2", "obstacle"),
    ]
    assert frame.find("r1").position_m == (0.1, 0.2) and frame.find("r1").valid
    assert frame.find("o1") == MocapBody("o1", "obstacle", (0.4, 0.3), (0.0, 0.0), True)
    assert frame.find("r2") is None  # never seen: not published
    assert b.stats.unknown_bodies == {"wand"}
    assert (frame.seq, frame.t_ns) == (0, T0)


def test_frames_that_go_back_in_time_are_dropped_and_counted():
    b = one_body_bridge()
    assert b.process(raw(1, ("rb", (0.0, 0.0)))) is not None
    assert b.process(raw(1, ("rb", (0.0, 0.0)))) is None
    assert b.process(raw(0, ("rb", (0.0, 0.0)))) is None
    assert b.stats.out_of_order == 2 and b.stats.frames_out == 1


# --- Velocity filter ----------------------------------------------------------------------------------------


def test_constant_velocity_is_tracked_without_lag():
    b = one_body_bridge()
    out = feed(b, [(0.3 * i * 0.01, -0.2 * i * 0.01) for i in range(100)])
    assert out[0].velocity_mps == (0.0, 0.0)  # one sample: no velocity yet
    for body in out[1:]:  # from the second sample on: exact for a constant velocity
        assert body.velocity_mps == pytest.approx((0.3, -0.2), abs=1e-9)
        assert body.valid


def test_velocity_step_settles_within_10_percent_in_under_one_policy_period():
    b = one_body_bridge()
    x, settle_s, worst_pos_err = 0.0, None, 0.0
    for i in range(300):
        t = i * 0.01
        v = 0.5 if t >= 1.0 else 0.0
        body = b.process(raw(i, ("rb", (x, 0.0)))).find("r1")
        if t >= 1.0:
            worst_pos_err = max(worst_pos_err, abs(body.position_m[0] - x))
            if settle_s is None and abs(body.velocity_mps[0] - 0.5) < 0.05:
                settle_s = t - 1.0
        assert body.velocity_mps[0] <= 0.5 + 1e-9  # critically damped: no overshoot
        x += v * 0.01
    assert settle_s is not None and settle_s <= 0.1, settle_s  # measured 0.08 s at tau = 20 ms
    assert worst_pos_err < 0.003  # measured 2.2 mm


def test_velocity_noise_is_a_fraction_of_a_raw_finite_difference():
    rng = np.random.default_rng(7)
    b = one_body_bridge()
    sigma, dt = 0.001, 0.01  # 1 mm position noise at 100 Hz
    zs = [(0.3 * i * dt + rng.normal(0, sigma), rng.normal(0, sigma)) for i in range(3000)]
    est = np.array([body.velocity_mps[0] for body in feed(b, zs)])[300:]
    fd = np.diff([z[0] for z in zs])[300:] / dt
    assert abs(est.mean() - 0.3) < 0.002
    ratio = est.std() / fd.std()
    assert ratio < 0.2, ratio  # measured about 0.12 (17 mm/s against 140 mm/s)


def test_the_filter_time_constant_is_in_seconds_so_rates_behave_alike():
    settle = {}
    for rate in (50, 100, 200):
        b = one_body_bridge()
        dt_ns = round(1e9 / rate)
        n = rate  # one second
        pos = [(0.0, 0.0)] * (n // 2) + [(0.5 * k / rate, 0.0) for k in range(1, n // 2 + 1)]
        out = feed(b, pos, dt_ns=dt_ns)
        first = next(i for i, body in enumerate(out[n // 2 :]) if abs(body.velocity_mps[0] - 0.5) < 0.05)
        settle[rate] = first / rate
    assert max(settle.values()) - min(settle.values()) <= 0.03, settle


# --- Gate, relock, lost -------------------------------------------------------------------------------------


def test_an_implausible_jump_is_published_invalid_at_the_last_estimate_not_as_a_teleport():
    b = one_body_bridge()
    out = feed(b, [(0.0, 0.0)] * 10 + [(0.5, 0.0)] + [(0.0, 0.0)] * 3)
    jumped = out[10]
    assert not jumped.valid
    assert jumped.position_m == pytest.approx((0.0, 0.0), abs=1e-9)
    assert all(body.valid for body in out[11:])
    assert b.stats.gated == {"r1": 1}


def test_a_fast_but_plausible_move_passes_the_gate():
    # 1 m/s (the robot type's limit) at 100 Hz moves 1 cm a frame: well inside 3 x 1 x 0.01 + 0.02 m.
    out = feed(one_body_bridge(), [(0.01 * i, 0.0) for i in range(50)])
    assert all(body.valid for body in out)


def test_a_body_that_really_moved_is_relocked_after_consistent_samples():
    b = one_body_bridge(relock_frames=10)
    out = feed(b, [(0.0, 0.0)] * 10 + [(1.0, 1.0)] * 15)
    assert not any(body.valid for body in out[10:19])
    assert out[19].valid and out[19].position_m == (1.0, 1.0)
    assert all(body.valid for body in out[19:])
    assert b.stats.relocked == {"r1": 1}


def test_inconsistent_outliers_never_relock():
    b = one_body_bridge(relock_frames=3)
    spikes = [(0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5)] * 3
    out = feed(b, [(0.0, 0.0)] * 10 + spikes)
    assert not any(body.valid for body in out[10:])
    assert b.stats.relocked == {}


def test_a_briefly_missing_body_coasts_and_a_lost_one_is_invalid_until_seen_again():
    b = one_body_bridge(lost_after_frames=5)
    moving = [(0.01 * i, 0.0) for i in range(20)]
    out = feed(b, moving + [None] * 8 + [(2.0, 2.0), (2.0, 2.0)])
    coasting = out[20:25]
    assert all(body.valid for body in coasting)
    assert coasting[2].position_m[0] == pytest.approx(0.01 * 22, abs=1e-6)  # predicted at the frame's time
    lost = out[25:28]
    assert not any(body.valid for body in lost)
    assert b.stats.lost == {"r1": 1}
    back = out[28]
    assert back.valid and back.position_m == (2.0, 2.0)  # a new track: no gate against the stale one
    assert back.velocity_mps == (0.0, 0.0)


def test_samples_a_microsecond_apart_cannot_make_an_absurd_velocity():
    b = one_body_bridge()
    out = feed(b, [(0.0, 0.0), (0.01, 0.0), (0.02, 0.0)], dt_ns=1_000)  # 10 km/s by finite difference
    assert all(body.valid for body in out)
    assert max(abs(body.velocity_mps[0]) for body in out) <= 3.0 + 1e-9  # gate_factor x max speed
    protocol.encode(b.process(raw(4, ("rb", (0.03, 0.0)), dt_ns=1_000)))  # still a valid frame


# --- Yaw -----------------------------------------------------------------------------------------------------


def about_z(deg: float) -> tuple[float, float, float, float]:
    """The quaternion (w, x, y, z) of a rotation by deg degrees about z."""
    h = math.radians(deg) / 2.0
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def angle_between(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


@pytest.mark.parametrize("deg", [0, 1, 30, 90, 135, 179.999, -0.5, -45, -90, -150, -179.999, 270, -270])
def test_the_yaw_of_a_rotation_about_z_is_its_angle_in_minus_pi_to_pi(deg):
    yaw = yaw_from_quaternion(*about_z(deg))
    assert -math.pi <= yaw <= math.pi
    assert angle_between(yaw, math.radians(deg)) < 1e-12
    assert yaw == pytest.approx(math.remainder(math.radians(deg), 2.0 * math.pi), abs=1e-12)  # 270 -> -90
    w, x, y, z = about_z(deg)
    assert yaw_from_quaternion(-w, -x, -y, -z) == pytest.approx(yaw, abs=1e-12)  # q and -q: one rotation
    assert yaw_from_quaternion(3 * w, 3 * x, 3 * y, 3 * z) == pytest.approx(yaw, abs=1e-12)  # not unit length


@pytest.mark.parametrize("deg", [180, -180, 540])
def test_a_half_turn_wraps_to_plus_or_minus_pi(deg):
    yaw = yaw_from_quaternion(*about_z(deg))
    assert -math.pi <= yaw <= math.pi and abs(yaw) == pytest.approx(math.pi, abs=1e-12)
    assert yaw_from_quaternion(0.0, 0.0, 0.0, 1.0) == math.pi  # exactly pi
    assert yaw_from_quaternion(0.0, 0.0, 0.0, -1.0) == math.pi  # the same rotation
    assert yaw_from_quaternion(-1e-17, 0.0, 0.0, 1.0) == pytest.approx(-math.pi)  # just past: -pi side


def test_the_yaw_ignores_roll_and_pitch_and_matches_the_rotation_matrix():
    rng = np.random.default_rng(3)
    for q in rng.normal(size=(500, 4)):
        w, x, y, z = q / np.linalg.norm(q)
        # Heading of the body's x axis: atan2(R[1, 0], R[0, 0]) of the rotation matrix.
        r10, r00 = 2 * (x * y + w * z), 1 - 2 * (y * y + z * z)
        assert yaw_from_quaternion(*map(float, q)) == pytest.approx(math.atan2(r10, r00), abs=1e-9)
    # 60 degrees about z after a 10 degree roll about x and a 5 degree pitch about y: yaw 60 degrees.
    roll, pitch, yaw = math.radians(10), math.radians(5), math.radians(60)
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    q = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    assert yaw_from_quaternion(*q) == pytest.approx(yaw, abs=1e-12)


@pytest.mark.parametrize(
    "q", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), (1.0, math.inf, 0.0, 0.0), (1e-9, 0.0, 0.0, 0.0)]
)
def test_an_unusable_quaternion_gives_no_yaw(q):
    assert yaw_from_quaternion(*q) is None


def test_the_bridge_passes_the_yaw_of_the_last_accepted_sample():
    b = one_body_bridge(lost_after_frames=2)
    frames = [b.process(RawMocapFrame(0, T0, (RawBody("rb", (0.0, 0.0), 0.5),)))]
    frames.append(b.process(RawMocapFrame(1, T0 + DT_NS, (RawBody("rb", (0.001, 0.0), 0.6),))))
    frames.append(b.process(RawMocapFrame(2, T0 + 2 * DT_NS, (RawBody("rb", (0.9, 0.0), -3.0),))))  # gated
    frames.append(b.process(RawMocapFrame(3, T0 + 3 * DT_NS, ())))  # missing: coasts
    frames.append(b.process(RawMocapFrame(4, T0 + 4 * DT_NS, (RawBody("rb", (0.004, 0.0)),))))  # no yaw
    got = [(f.find("r1").valid, f.find("r1").yaw_rad) for f in frames]
    assert got == [(True, 0.5), (True, 0.6), (False, 0.6), (False, 0.6), (True, None)]
    payload = protocol.encode(frames[1])
    assert protocol.decode_mocap_frame(payload).find("r1").yaw_rad == 0.6
    assert b"yaw_rad" not in protocol.encode(frames[-1])  # none from the source: as frames were before


def test_a_replayed_bridge_log_keeps_the_yaw(tmp_path):
    path = tmp_path / "flight.mcap"
    frames = [
        MocapFrame(i, T0 + i * DT_NS, (MocapBody("r1", "robot", (0.01 * i, 0.0), (1.0, 0.0), True, -1.25),))
        for i in range(5)
    ]
    write_mcap(path, MocapFrame.SCHEMA_NAME, [(f.t_ns, protocol.encode(f)) for f in frames])
    got = bridge.read_mocap_log(path, {"r1": "meca_r1"})
    assert [b.yaw_rad for f in got for b in f.bodies] == [-1.25] * 5


def test_bridge_parameters_out_of_range_are_config_errors():
    with pytest.raises(ConfigError):
        BridgeParams(velocity_tau_s=0.0)
    with pytest.raises(ConfigError):
        BridgeParams(relock_frames=0)


# --- Sources: one contract suite ----------------------------------------------------------------------------

N_CONTRACT_FRAMES = 20


def write_mcap(path: Path, schema_name: str, payloads: list[tuple[int, bytes]]) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema_name, "jsonschema", json.dumps(protocol.SCHEMAS[schema_name]).encode())
        cid = w.register_channel("meca/x/mocap", "json", sid)
        for t_ns, data in payloads:
            w.add_message(cid, log_time=t_ns, data=data, publish_time=t_ns)
        w.finish()


class _SimPlant:
    """Stands in for the sim plant: raw mocap frames at 100 Hz on keys.raw_mocap, over a real zenoh peer."""

    def __init__(self, session, positions: dict[str, tuple[float, float]]) -> None:
        self.session, self.positions = session, positions
        self._quit = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        i = 0
        while not self._quit.wait(0.01):
            frame = RawMocapFrame(i, time.time_ns(), tuple(RawBody(n, p) for n, p in self.positions.items()))
            self.session.put(keys.raw_mocap(FLEET), protocol.encode(frame))
            self.session.put(keys.raw_mocap(FLEET), b"not a frame")  # malformed: counted, dropped
            i += 1

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._quit.set()
        self._thread.join()


def _motioncapture_available() -> bool:
    try:
        import motioncapture  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_every_source_yields_increasing_raw_frames_of_the_configured_bodies(
    name, configs, tmp_path, zenoh_pair
):
    fleet, mission = configs
    clock = RealClock()
    expected = {"meca_r1", "target-1"}
    opts = {"fleet": fleet, "mission": mission, "clock": clock}
    plant = None
    if name == "sim":
        opts["session"] = zenoh_pair.listener
        plant = _SimPlant(zenoh_pair.connector, {"meca_r1": (0.1, 0.2), "target-1": (0.5, 0.5)})
    elif name == "replay":
        path = tmp_path / "log.mcap"
        frames = [raw(i, ("meca_r1", (0.01 * i, 0.0)), ("target-1", (0.5, 0.5))) for i in range(40)]
        write_mcap(path, RawMocapFrame.SCHEMA_NAME, [(f.t_ns, protocol.encode(f)) for f in frames])
        opts["replay_path"] = path
    elif name == "mock":
        expected = {r.body for r in fleet.enabled_robots} | {t.body for t in mission.targets}
    elif name == "motioncapture":
        if not _motioncapture_available():
            pytest.skip("libmotioncapture's Python bindings are not installed (pip install motioncapture)")
        opts["mocap_type"] = "mock"
        opts["mocap_args"] = {
            "rigid_bodies": "meca_r1(0.1,0.2,0,0.7071,0,0,0.7071);target-1(0.5,0.5,0,1,0,0,0)"
        }
        opts["mocap_args"]["frequency"] = "100"
    source = make_source(name, SourceOptions(**opts))
    assert source.name == name
    source.open()
    frames = []
    try:
        if plant is not None:
            plant.__enter__()
        deadline = time.monotonic() + 10.0
        while len(frames) < N_CONTRACT_FRAMES and time.monotonic() < deadline:
            f = source.next_frame(0.05)
            if f is not None:
                frames.append(f)
    finally:
        if plant is not None:
            plant.__exit__()
        source.close()
        source.close()  # idempotent
    assert len(frames) == N_CONTRACT_FRAMES
    assert all(type(f) is RawMocapFrame for f in frames)
    t = [f.t_ns for f in frames]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    assert all({b.name for b in f.bodies} == expected for f in frames)
    rate_hz = (len(t) - 1) * 1e9 / (t[-1] - t[0])
    assert 50 <= rate_hz <= 200, rate_hz  # every source here runs at 100 Hz
    if name == "sim":
        assert source.malformed > 0
    if name == "motioncapture":  # the mock's orientations: 90 degrees about z, and the identity
        yaw = {b.name: b.yaw_rad for b in frames[-1].bodies}
        assert yaw["meca_r1"] == pytest.approx(math.pi / 2, abs=1e-6) and yaw["target-1"] == 0.0


def test_unknown_source_names_the_choices(configs):
    fleet, mission = configs
    with pytest.raises(ConfigError, match="sim, replay, mock, motioncapture"):
        make_source("kinect", SourceOptions(fleet, mission, RealClock()))


def test_missing_motioncapture_bindings_say_how_to_install_them(configs, monkeypatch):
    fleet, mission = configs
    monkeypatch.setitem(__import__("sys").modules, "motioncapture", None)  # import raises ModuleNotFoundError
    source = make_source("motioncapture", SourceOptions(fleet, mission, RealClock(), mocap_type="vicon"))
    with pytest.raises(MotionCaptureMissing, match="pip install motioncapture"):
        source.open()


# libmotioncapture's mock system: bodies "name(x,y,z,qw,qx,qy,qz)" at a fixed position and orientation. The
# quaternion's order there is (w, x, y, z), as the bindings' Quaternion reads back: rb1 is 90 degrees about z,
# rb2 -150 degrees about z, rb3 is 180 degrees about x (yaw 0), rb4 has a zero quaternion (no yaw).
MOCK_BODIES = (
    "rb1(1.0,2.0,0.0,0.7071,0,0,0.7071);rb2(-0.5,0.25,0.1,0.258819,0,0,-0.965926);"
    "rb3(0.0,-1.0,0.0,0,1,0,0);rb4(0.5,0.5,0.0,0,0,0,0)"
)


def test_libmotioncapture_mock_bodies_reach_the_bridge_frames_with_their_yaw():
    if not _motioncapture_available():
        pytest.skip("libmotioncapture's Python bindings are not installed (pip install motioncapture)")
    import motioncapture

    mc = motioncapture.connect("mock", {"rigid_bodies": "rb(0,0,0,0.1,0.2,0.3,0.4)", "frequency": "100"})
    mc.waitForNextFrame()
    q = mc.rigidBodies["rb"].rotation
    assert (q.w, q.x, q.y, q.z) == pytest.approx((0.1, 0.2, 0.3, 0.4))  # the order this test relies on

    source = bridge.MotionCaptureSource(
        "mock", {"rigid_bodies": MOCK_BODIES, "frequency": "100"}, RealClock()
    )
    specs = {f"rb{i}": BodySpec(f"r{i}", "robot", 1.0) for i in range(1, 5)}
    b = MocapBridge(specs, source_id="bridge:test:1")
    source.open()
    raws, frames = [], []
    try:
        deadline = time.monotonic() + 10.0
        while len(frames) < 20 and time.monotonic() < deadline:
            r = source.next_frame(0.05)
            if r is not None:
                raws.append(r)
                frames.append(protocol.decode_mocap_frame(protocol.encode(b.process(r))))
    finally:
        source.close()
    assert len(frames) == 20 and source.error is None
    yaw = {x.name: x.yaw_rad for x in raws[-1].bodies}
    assert yaw["rb1"] == pytest.approx(math.pi / 2, abs=1e-6)
    assert yaw["rb2"] == pytest.approx(math.radians(-150), abs=1e-5)
    assert yaw["rb3"] == 0.0 and yaw["rb4"] is None
    for f in frames:
        assert f.find("r1").position_m == pytest.approx((1.0, 2.0)) and f.find("r1").valid
        assert f.find("r1").yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)
        assert f.find("r2").yaw_rad == pytest.approx(math.radians(-150), abs=1e-5)
        assert f.find("r3").yaw_rad == 0.0 and f.find("r4").yaw_rad is None
    t = [f.t_ns for f in frames]
    assert 50 <= (len(t) - 1) * 1e9 / (t[-1] - t[0]) <= 200  # the mock's 100 Hz


def test_replay_of_a_bridge_log_renames_ids_back_to_body_names_and_restamps(configs, tmp_path):
    fleet, mission = configs
    path = tmp_path / "flight.mcap"
    frames = []
    for i in range(30):
        bodies = (
            MocapBody("r1", "robot", (0.01 * i, 0.0), (1.0, 0.0), valid=True),
            MocapBody("r2", "robot", (0.3, 0.3), None, valid=False),  # invalid: not replayed
            MocapBody(
                "o1", "obstacle", (0.4, 0.3), (0.0, 0.0), valid=True
            ),  # obstacles come from the mission
        )
        frames.append(MocapFrame(i, T0 + i * DT_NS, bodies))
    write_mcap(path, MocapFrame.SCHEMA_NAME, [(f.t_ns, protocol.encode(f)) for f in frames])
    clock = ScaledClock(10.0)  # a scaled clock replays ten times faster
    source = make_source("replay", SourceOptions(fleet, mission, clock, replay_path=path))
    source.open()
    got = []
    wall0 = time.monotonic()
    while not source.finished:
        f = source.next_frame(0.05)
        if f is not None:
            got.append(f)
    wall = time.monotonic() - wall0
    assert len(got) == 30
    assert all([b.name for b in f.bodies] == ["meca_r1"] for f in got)
    assert got[0].t_ns >= clock.now_ns() - 10**9  # stamped now, not in 2023
    spacing = np.diff([f.t_ns for f in got]) * 1e-9
    assert np.median(spacing) == pytest.approx(0.01, abs=0.003)
    assert wall < 0.29 * 1.5  # 0.29 s of log at 10x


def test_replay_of_a_file_without_mocap_is_a_config_error(configs, tmp_path):
    fleet, mission = configs
    path = tmp_path / "empty.mcap"
    write_mcap(path, protocol.RobotStatus.SCHEMA_NAME, [])
    with pytest.raises(ConfigError, match="no meca.RawMocapFrame"):
        make_source("replay", SourceOptions(fleet, mission, RealClock(), replay_path=path))
    with pytest.raises(ConfigError, match="not found"):
        make_source("replay", SourceOptions(fleet, mission, RealClock(), replay_path=tmp_path / "nope.mcap"))


def test_run_bridge_publishes_one_mocap_frame_per_source_frame_over_zenoh(configs, zenoh_pair):
    fleet, mission = configs
    got: list[bytes] = []
    zenoh_pair.listener.declare_subscriber(keys.mocap(FLEET), lambda s: got.append(s.payload.to_bytes()))
    source = make_source("mock", SourceOptions(fleet, mission, RealClock()))
    b = MocapBridge(body_specs(fleet, mission), obstacle_bodies(mission))
    stop = threading.Event()
    seen: list[MocapFrame] = []
    source.open()
    pub = zenoh_pair.connector.declare_publisher(keys.mocap(FLEET))
    assert wait_until(lambda: pub.matching_status.matching, timeout_s=5.0)  # so no frame goes unheard
    thread = threading.Thread(target=run_bridge, args=(source, b, pub.put, stop, seen.append))
    thread.start()
    try:
        assert wait_until(lambda: len(got) >= 50, timeout_s=10.0)
    finally:
        stop.set()
        thread.join()
    assert wait_until(lambda: len(got) == len(seen), timeout_s=2.0)
    frames = [protocol.decode_mocap_frame(p) for p in got]
    assert frames == seen
    assert {f.source for f in frames} == {bridge_source_id()}  # "bridge:<host>:<pid>": agents tell two apart
    assert len(frames[-1].of_kind("robot")) == 5 and len(frames[-1].of_kind("obstacle")) == 2
    assert b.rate_hz == pytest.approx(mission.mocap_rate_hz, rel=0.1)


def test_source_registry_matches_the_cli_choices():
    from ground.commands import SOURCE_CHOICES

    assert tuple(SOURCES) == SOURCE_CHOICES
    assert bridge.MOTIONCAPTURE_INSTALL == "pip install motioncapture"
