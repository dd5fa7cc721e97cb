"""The sim plant core in-process: motor model, braking, fleeing targets, walls and obstacles, mocap faults,
determinism, the control and truth messages, and the bench."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from onboard import protocol
from onboard.config import load_fleet, load_mission
from onboard.errors import ConfigError
from onboard.protocol import WireError
from sim.bench_plant import run_plant_bench
from sim.mocap import MocapEmulator, MocapParams
from sim.plant import (
    CONTACT_KINDS,
    Plant,
    PlantControl,
    decode_control,
    decode_truth,
    encode_control,
    encode_truth,
)
from sim.scene import ObstacleSpec, PlantParams, RobotSpec, Scene, TargetSpec, spawn_layout

R = 0.05


def one_robot(params: PlantParams | None = None, **scene) -> Plant:
    sc = Scene(robots=(RobotSpec("r1", "r1"),), **scene)
    return Plant(sc, params, positions={"r1": (0.0, 0.0)})


def drive(plant: Plant, robot: str, v, until_s: float, cmd_period_s: float = 0.1) -> None:
    """Send `v` to `robot` every cmd_period_s (as an agent does) until plant time until_s."""
    t = plant.time_s
    while t < until_s - 1e-9:
        plant.set_command(robot, v)
        t = min(until_s, t + cmd_period_s)
        plant.advance_to(t)


# --- Motor model ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau", [0.05, 0.1])
def test_motor_tracks_a_setpoint_step_with_the_configured_first_order_lag(tau):
    plant = one_robot(PlantParams(motor_tau_s=tau))
    v_set = 0.2  # a small step: the lag, not the force limit, sets the response (0.2 / tau < 8 m/s^2)
    for k in (1, 2, 3):
        drive(plant, "r1", (v_set, 0.0), k * tau, cmd_period_s=0.01)
        vx, vy = plant.velocity("r1")
        assert vx == pytest.approx(v_set * (1 - math.exp(-k)), rel=0.01)
        assert vy == pytest.approx(0.0, abs=1e-12)
    drive(plant, "r1", (v_set, 0.0), 10 * tau, cmd_period_s=0.01)
    assert plant.velocity("r1")[0] == pytest.approx(v_set, rel=1e-3)


def test_motor_force_limit_caps_the_acceleration():
    plant = one_robot()  # max_accel 8 m/s^2, mass 1 kg: a 1 m/s step is force limited at first
    drive(plant, "r1", (0.0, 1.0), 0.05, cmd_period_s=0.01)
    assert plant.velocity("r1")[1] == pytest.approx(8.0 * 0.05, rel=0.01)
    drive(plant, "r1", (0.0, 1.0), 1.0, cmd_period_s=0.05)
    assert plant.velocity("r1")[1] == pytest.approx(1.0, rel=1e-3)


def test_setpoint_is_clipped_to_the_robot_type_speed():
    sc = Scene(robots=(RobotSpec("r1", "r1", max_speed_mps=0.5),))
    plant = Plant(sc, positions={"r1": (0.0, 0.0)})
    drive(plant, "r1", (3.0, 4.0), 0.8)
    vx, vy = plant.velocity("r1")
    assert math.hypot(vx, vy) == pytest.approx(0.5, rel=1e-3)
    assert vy / vx == pytest.approx(4.0 / 3.0, rel=1e-6)


def test_robot_without_fresh_commands_brakes_to_a_stop():
    plant = one_robot(PlantParams(cmd_timeout_s=0.3))
    drive(plant, "r1", (0.5, 0.0), 0.6)
    t_last = plant.time_s - 0.1  # the last command went out at 0.5 s
    plant.advance_to(t_last + 0.29)
    assert plant.velocity("r1")[0] == pytest.approx(0.5, rel=1e-3)  # still fresh: keeps going
    assert not plant.braking()[0]
    plant.advance_to(t_last + 0.31)
    assert plant.braking()[0]
    x_brake = plant.position("r1")[0]
    plant.advance_to(t_last + 0.3 + 0.5)
    assert abs(plant.velocity("r1")[0]) < 1e-4
    x_stop = plant.position("r1")[0]
    # braking at the 8 m/s^2 force limit then the lag: it stops within a few centimetres
    assert 0.0 < x_stop - x_brake < 0.5**2 / (2 * 8.0) + 0.5 * 0.05
    plant.advance_to(plant.time_s + 0.5)
    assert plant.position("r1")[0] == pytest.approx(x_stop, abs=1e-5)  # only the lag's tail is left


@pytest.mark.parametrize("mode", ["hold", "stop", "estop"])
def test_non_run_modes_brake_at_once(mode):
    plant = one_robot()
    drive(plant, "r1", (0.5, 0.0), 0.5)
    plant.set_command("r1", (0.5, 0.0), mode)
    plant.advance_to(plant.time_s + 0.1)
    assert plant.velocity("r1")[0] < 0.1  # mostly stopped within one policy period, not after the timeout
    plant.advance_to(plant.time_s + 0.4)
    assert abs(plant.velocity("r1")[0]) < 1e-3


def test_unknown_robot_and_bad_setpoint_are_rejected():
    plant = one_robot()
    with pytest.raises(KeyError):
        plant.set_command("r9", (0.0, 0.0))
    with pytest.raises(ValueError):
        plant.set_command("r1", (float("nan"), 0.0))
    with pytest.raises(ValueError):
        plant.set_command("r1", (0.0, 0.0), "fly")


# --- Targets --------------------------------------------------------------------------------------------------


def chase_scene(speed: float = 0.4, escape: str = "vertex-f5-norm") -> tuple[Scene, dict]:
    sc = Scene(
        robots=(RobotSpec("r1", "r1"),),
        targets=(TargetSpec("t1", "t1"),),
        target_max_speed_mps=speed,
        target_escape=escape,
    )
    return sc, {"r1": (-0.4, 0.0), "t1": (0.0, 0.0)}


def test_an_axis_limited_target_flees_diagonally_at_the_cap_on_each_axis():
    # The vertex of its cell farthest from a robot at (-0.4, 0) is a box corner: diagonal flight, each
    # velocity component capped at 0.4 m/s (sqrt(2) 0.4 in norm), as the env's `axis` limit.
    sc, start = chase_scene(0.4, "vertex-f5-axis")
    plant = Plant(sc, positions=start)
    drive(plant, "r1", (0.3, 0.0), 1.0)
    _, vel = plant.state()
    assert np.abs(vel[1]).max() == pytest.approx(0.4, rel=0.01)
    assert np.linalg.norm(vel[1]) > 0.45


def test_a_target_with_a_sensing_radius_waits_until_a_robot_comes_near():
    sc, start = chase_scene(0.4, "vertex-f5-norm-s0.2")
    plant = Plant(sc, positions=start)
    drive(plant, "r1", (0.0, 0.0), 0.5)  # the robot 0.4 m away, outside 0.2 m: the target stays
    pos, vel = plant.state()
    assert np.linalg.norm(vel[1]) < 1e-6 and np.allclose(pos[1], start["t1"])
    drive(plant, "r1", (0.5, 0.0), 1.2)  # it comes within 0.2 m at about 0.9 s: the target flees
    pos, vel = plant.state()
    assert np.linalg.norm(vel[1]) > 0.2 and np.dot(vel[1], pos[1] - pos[0]) > 0.0


def test_a_bad_escape_preset_is_a_config_error_naming_it():
    with pytest.raises(ConfigError, match="teleport"):
        chase_scene(0.4, "teleport")


def test_targets_flee_from_an_approaching_robot_at_their_speed_cap():
    sc, start = chase_scene(0.4)
    plant = Plant(sc, positions=start)
    drive(plant, "r1", (0.3, 0.0), 1.0)
    pos, vel = plant.state()
    away = pos[1] - pos[0]
    assert np.dot(vel[1], away) > 0.0  # moving away from the robot
    assert np.linalg.norm(vel[1]) == pytest.approx(0.4, rel=0.01)
    assert np.linalg.norm(pos[1] - start["t1"]) > 0.3  # it ran (0.4 m/s after a short ramp)
    assert np.linalg.norm(away) > 0.4 + 0.05  # and kept away from the slower robot


def test_targets_of_a_large_fleet_flee_from_their_nearest_robots():
    robots = tuple(RobotSpec(f"r{i}", f"r{i}") for i in range(20))
    start = {f"r{i}": (-1.2 + 0.12 * i, -1.0) for i in range(20)}
    start["t1"] = (0.0, -0.6)
    # no sensing radius: the target keeps fleeing however far it got (the calibrated one stops 0.5 m away)
    sc = Scene(robots=robots, targets=(TargetSpec("t1", "t1"),), target_escape="vertex-f2.5-axis")
    plant = Plant(sc, positions=start)
    plant.advance_to(1.0)
    x, y = plant.position("t1")
    assert y > -0.6 + 0.25  # away from the row of robots below it


def test_targets_wait_while_inactive_and_with_zero_speed():
    sc, start = chase_scene(0.4)
    plant = Plant(sc, positions=start)
    plant.set_targets_active(False)
    plant.advance_to(1.0)
    assert plant.position("t1") == pytest.approx((0.0, 0.0), abs=1e-9)
    plant.set_targets_active(True)
    plant.advance_to(1.5)
    assert np.linalg.norm(plant.position("t1")) > 0.05
    still = Plant(chase_scene(0.0)[0], positions=start)
    still.advance_to(1.0)
    assert still.position("t1") == pytest.approx((0.0, 0.0), abs=1e-9)


def test_fleeing_targets_stay_in_the_arena_box():
    fleet, mission = load_fleet("deploy/fleet.yaml"), load_mission("deploy/mission.yaml")
    # the calibrated preset without its sensing radius, so that both targets keep running to the walls
    mission = dataclasses.replace(mission, target_escape="vertex-f2.5-axis")
    sc = Scene.from_configs(fleet, mission)
    plant = Plant(sc, seed=4)
    (x0, x1), (y0, y1) = sc.arena_x_m, sc.arena_y_m
    worst = math.inf
    for k in range(1, 81):  # 8 s: the targets reach the walls and slide along them
        pos, _ = plant.state()
        for i, rid in enumerate(plant.robot_ids):  # robots converge on target t1
            d = pos[6] - pos[i]
            plant.set_command(rid, 0.5 * d / max(np.linalg.norm(d), 1e-9))
        plant.advance_to(k * 0.1)
        tp = plant.state()[0][6:]
        worst = min(worst, float(np.min([tp[:, 0] - x0, x1 - tp[:, 0], tp[:, 1] - y0, y1 - tp[:, 1]])))
    assert worst >= R - 1e-3  # centres never closer to a wall than their radius (1 mm solver slack)
    assert worst < 0.3  # and they did run to the edge
    assert plant.contact_counts["target_wall"] >= 1


# --- Walls, obstacles, contacts -------------------------------------------------------------------------------


def test_walls_stop_robots():
    plant = Plant(Scene(robots=(RobotSpec("r1", "r1"),)), positions={"r1": (1.0, 0.0)})
    drive(plant, "r1", (1.0, 0.0), 2.0)
    x, _ = plant.position("r1")
    assert 1.5 - R - 1e-3 <= x <= 1.5 - R + 1e-3
    assert plant.contact_counts["robot_wall"] == 1
    assert -1e-3 <= plant.min_separation_m["robot_wall"] <= 1e-3


def test_obstacles_stop_robots_and_contacts_are_counted():
    sc = Scene(robots=(RobotSpec("r1", "r1"),), obstacles=(ObstacleSpec("o1", (0.5, 0.0), 0.08),))
    plant = Plant(sc, positions={"r1": (0.0, 0.0)})
    drive(plant, "r1", (0.5, 0.0), 0.5)
    assert plant.contact_counts["robot_obstacle"] == 0
    assert plant.min_separation_m["robot_obstacle"] > 0.1
    drive(plant, "r1", (0.5, 0.0), 2.0)
    x, y = plant.position("r1")
    assert x == pytest.approx(0.5 - 0.08 - R, abs=1e-3) and y == pytest.approx(0.0, abs=1e-6)
    assert plant.contact_counts["robot_obstacle"] == 1
    assert plant.contact_pairs == {"r1|o1": 1}
    # at impact the overlap is at most one substep of travel (0.5 m/s x 2.5 ms), then it is pushed out
    assert -1.5e-3 <= plant.min_separation_m["robot_obstacle"] <= 1e-3
    assert -2e-4 <= plant.separation_now_m["robot_obstacle"] <= 0.0


def test_robot_robot_contact_is_counted_once_per_touch_with_the_separation():
    sc = Scene(robots=(RobotSpec("r1", "r1"), RobotSpec("r2", "r2")))
    plant = Plant(sc, positions={"r1": (-0.3, 0.0), "r2": (0.3, 0.0)})
    while plant.time_s < 1.0:
        plant.set_command("r1", (0.4, 0.0))
        plant.set_command("r2", (-0.4, 0.0))
        plant.advance_to(plant.time_s + 0.1)
    assert plant.contact_counts["robot_robot"] == 1
    assert plant.contact_pairs == {"r1|r2": 1}
    assert plant.separation_now_m["robot_robot"] == pytest.approx(0.0, abs=1e-3)
    plant.reset(seed=1, positions={"r1": (-0.3, 0.0), "r2": (0.3, 0.0)})
    assert plant.contact_counts == dict.fromkeys(CONTACT_KINDS, 0)
    assert plant.min_separation_m["robot_robot"] == pytest.approx(0.5)


# --- Headings -------------------------------------------------------------------------------------------------


def test_headings_stay_zero_without_an_angular_command_through_glancing_contacts_and_fleeing():
    sc = Scene(
        robots=(RobotSpec("r1", "r1"), RobotSpec("r2", "r2")),
        targets=(TargetSpec("t1", "t1"),),
        obstacles=(ObstacleSpec("o1", (0.5, 0.6), 0.08),),
        target_max_speed_mps=0.4,
    )
    plant = Plant(sc, positions={"r1": (-0.3, 0.0), "r2": (0.3, 0.04), "t1": (0.3, 0.5)})
    assert plant.headings().shape == (3,) and (plant.headings() == 0.0).all()
    t_start = plant.position("t1")
    while plant.time_s < 2.0:  # r1 hits the idle r2 off-centre and pushes it on; the target flees
        plant.set_command("r1", (0.4, 0.0))
        plant.advance_to(plant.time_s + 0.1)
    assert plant.contact_counts["robot_robot"] >= 1 and plant.position("t1") != t_start
    assert (plant.headings() == 0.0).all()  # rotation locked: an omni base translates without turning


def test_headings_are_the_body_angles_wrapped_to_plus_minus_pi_and_reset_to_zero():
    plant = one_robot()
    for angle, want in [
        (0.5, 0.5),
        (3 * math.pi / 2, -math.pi / 2),
        (-7.0, -7.0 + 2 * math.pi),
        (math.pi, math.pi),
    ]:
        plant._bodies[0].angle = angle  # as a plant with an angular command would turn it
        got = float(plant.headings()[0])
        assert -math.pi <= got <= math.pi and got == pytest.approx(want, abs=1e-12)
    plant.reset(seed=1, positions={"r1": (0.0, 0.0)})
    assert plant.headings()[0] == 0.0


def test_the_plants_raw_mocap_frames_carry_its_headings():
    plant = one_robot()
    emu = MocapEmulator(plant.body_names, MocapParams(noise_mm=1.0), seed=4)
    pos, _ = plant.state()
    emu.capture(0, pos, plant.headings())
    frame = protocol.decode_raw_mocap_frame(emu.pop_due(0)[0])
    assert [(b.name, b.yaw_rad) for b in frame.bodies] == [("r1", 0.0)]
    plant._bodies[0].angle = 1.25
    emu.capture(PERIOD, pos, plant.headings())
    assert (
        protocol.decode_raw_mocap_frame(emu.pop_due(PERIOD)[0]).bodies[0].yaw_rad == 1.25
    )  # exact: no noise


def test_mocap_without_headings_publishes_no_yaw_and_the_same_noise():
    yaw = np.array([0.1, -0.2, math.pi])
    with_yaw, without = (
        MocapEmulator(NAMES, MocapParams(noise_mm=2.0), seed=9),
        MocapEmulator(NAMES, MocapParams(noise_mm=2.0), seed=9),
    )
    for k in range(5):
        a, b = with_yaw.capture(k * PERIOD, TRUE, yaw), without.capture(k * PERIOD, TRUE)
        assert [x.position_m for x in a.bodies] == [x.position_m for x in b.bodies]  # same draws
        assert [x.yaw_rad for x in a.bodies] == [0.1, -0.2, math.pi]
        assert all(x.yaw_rad is None for x in b.bodies)
    assert all(b"yaw_rad" not in p for p in without.pop_due(10 * PERIOD))  # the bytes frames had before
    emu = MocapEmulator(NAMES, MocapParams(), seed=0)
    emu.occlude("r2", 0, PERIOD)
    assert [(x.name, x.yaw_rad) for x in emu.capture(0, TRUE, yaw).bodies] == [("r1", 0.1), ("t1", math.pi)]


# --- Spawning and determinism ---------------------------------------------------------------------------------


def test_spawn_is_non_overlapping_in_the_square_and_clear_of_obstacles():
    fleet, mission = load_fleet("deploy/fleet.yaml"), load_mission("deploy/mission.yaml")
    sc = Scene.from_configs(fleet, mission)
    obs = np.array([o.position_m for o in sc.obstacles])
    for seed in range(20):
        pos, _ = Plant(sc, seed=seed).state()
        assert np.all(np.abs(pos) <= 1.0)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos))
        assert d.min() >= 2 * R
        assert np.linalg.norm(pos[:, None] - obs[None], axis=-1).min() >= R + 0.08


def test_spawn_layout_places_many_bodies_one_by_one():
    rng = np.random.default_rng(0)
    pos = spawn_layout(rng, np.full(60, R), (-1.0, -1.0), (1.0, 1.0))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(60)
    assert d.min() >= 2 * R


def test_explicit_positions_are_used_and_checked():
    sc, start = chase_scene()
    plant = Plant(sc, positions=start)
    assert plant.position("r1") == pytest.approx(start["r1"])
    with pytest.raises(ConfigError, match="not inside the arena"):
        Plant(sc, positions={"r1": (1.49, 0.0)})
    with pytest.raises(ConfigError, match="no robot or target"):
        Plant(sc, positions={"r7": (0.0, 0.0)})


def run_scripted(seed: int) -> np.ndarray:
    fleet, mission = load_fleet("deploy/fleet.yaml"), load_mission("deploy/mission.yaml")
    plant = Plant(Scene.from_configs(fleet, mission), seed=seed)
    rng = np.random.default_rng(99)
    for k in range(1, 21):
        for rid in plant.robot_ids:
            plant.set_command(rid, rng.uniform(-0.5, 0.5, 2))
        plant.advance_to(k * 0.1)
    return plant.state()[0]


def test_same_seed_and_commands_give_the_same_run():
    a, b = run_scripted(7), run_scripted(7)
    assert np.array_equal(a, b)
    assert not np.allclose(a, run_scripted(8))


# --- Mocap emulation ------------------------------------------------------------------------------------------

NAMES = ("r1", "r2", "t1")
TRUE = np.array([[0.1, 0.2], [-0.3, 0.4], [0.5, -0.6]])
PERIOD = 10_000_000  # 100 Hz


def frames(emu: MocapEmulator, n: int, t0: int = 0) -> list[protocol.RawMocapFrame]:
    out = []
    for k in range(n):
        t = t0 + k * PERIOD
        emu.capture(t, TRUE)
        out += [protocol.decode_raw_mocap_frame(p) for p in emu.pop_due(t)]
    return out


def test_mocap_noise_is_gaussian_with_the_configured_sigma():
    emu = MocapEmulator(NAMES, MocapParams(noise_mm=2.0), seed=1)
    got = frames(emu, 3000)
    err = np.array([[b.position_m for b in f.bodies] for f in got]) - TRUE  # (frames, bodies, 2)
    assert np.abs(err.mean(axis=0)).max() < 0.2e-3
    assert err.std(axis=0) == pytest.approx(np.full((3, 2), 2e-3), rel=0.06)
    assert frames(MocapEmulator(NAMES, MocapParams(), seed=1), 1)[0].bodies[0].position_m == (0.1, 0.2)


def test_mocap_dropout_drops_the_configured_share_and_leaves_seq_gaps():
    emu = MocapEmulator(NAMES, MocapParams(dropout_pct=20.0), seed=2)
    got = frames(emu, 5000)
    assert emu.dropped == 5000 - len(got)
    assert len(got) / 5000 == pytest.approx(0.8, abs=0.02)
    seqs = [f.seq for f in got]
    assert seqs == sorted(seqs) and len(set(range(5000)) - set(seqs)) == emu.dropped


def test_mocap_latency_delays_publication_and_keeps_order():
    emu = MocapEmulator(NAMES, MocapParams(latency_ms=30.0), seed=0)
    emu.capture(0, TRUE)
    assert emu.pop_due(29_999_999) == []
    assert emu.next_due_ns() == 30_000_000
    (payload,) = emu.pop_due(30_000_000)
    assert protocol.decode_raw_mocap_frame(payload).t_ns == 0  # stamped with its capture time
    emu.set_extra_latency(50.0, until_ns=5 * PERIOD)  # a latency spike that ends: frames must not overtake
    published = []
    for k in range(1, 20):
        emu.capture(k * PERIOD, TRUE)
        published += [(k * PERIOD, protocol.decode_raw_mocap_frame(p)) for p in emu.pop_due(k * PERIOD)]
    seqs = [f.seq for _, f in published]
    assert seqs == sorted(seqs) == list(range(1, len(seqs) + 1))
    delays = [now - f.t_ns for now, f in published]
    assert min(delays) >= 30_000_000 and max(delays) >= 80_000_000


def test_mocap_occlusion_hides_one_body_for_its_interval():
    emu = MocapEmulator(NAMES, MocapParams(), seed=0)
    emu.occlude("r2", 10 * PERIOD, 40 * PERIOD)
    got = frames(emu, 60)
    missing = [f.seq for f in got if f.bodies and "r2" not in {b.name for b in f.bodies}]
    assert missing == list(range(10, 40))
    assert all(len(f.bodies) == (2 if 10 <= f.seq < 40 else 3) for f in got)
    with pytest.raises(KeyError):
        emu.occlude("nobody", 0, 1)


def test_mocap_dropout_burst_drops_every_frame_of_its_window():
    emu = MocapEmulator(NAMES, MocapParams(), seed=0)
    emu.dropout_burst(20 * PERIOD, 50 * PERIOD)
    seqs = [f.seq for f in frames(emu, 80)]
    assert seqs == list(range(20)) + list(range(50, 80))


def test_mocap_noise_override_expires():
    emu = MocapEmulator(NAMES, MocapParams(noise_mm=0.0), seed=0)
    emu.set_noise(5.0, until_ns=100 * PERIOD)
    got = frames(emu, 200)
    noisy = [f for f in got if f.seq < 100]
    clean = [f for f in got if f.seq >= 100]
    assert np.std([f.bodies[0].position_m[0] for f in noisy]) == pytest.approx(5e-3, rel=0.2)
    assert all(f.bodies[0].position_m == (0.1, 0.2) for f in clean)


# --- Messages -------------------------------------------------------------------------------------------------


def test_control_messages_round_trip():
    for c in (
        PlantControl(1, 2, "occlude", body="r2", duration_s=0.5),
        PlantControl(3, 4, "dropout", duration_s=0.3),
        PlantControl(5, 6, "dropout", duration_s=0.3, value=50.0),
        PlantControl(7, 8, "latency", value=40.0),
        PlantControl(9, 10, "noise", value=1.5, duration_s=2.0),
        PlantControl(11, 12, "reset", value=3.0),
        PlantControl(13, 14, "reset"),
    ):
        assert decode_control(encode_control(c)) == c
    minimal = decode_control(b'{"v":1,"seq":0,"t_ns":0,"action":"reset"}')
    assert minimal == PlantControl(0, 0, "reset")


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b'{"v":1,"seq":0,"t_ns":0,"action":"reset","extra":1}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0}', "malformed"),
        (b'{"v":2,"seq":0,"t_ns":0,"action":"reset"}', "version"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"explode"}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"latency","value":NaN}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"latency","value":true}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"latency"}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"latency","value":1e9}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"occlude","duration_s":1}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"dropout","duration_s":-1}', "malformed"),
        (b'{"v":1,"seq":0,"t_ns":0,"action":"reset","value":1.5}', "malformed"),
        (b'{"v":1,"seq":-1,"t_ns":0,"action":"reset"}', "malformed"),
        (b"[1, 2]", "malformed"),
        (b"\xff\xfe", "malformed"),
        (b" " * 5000, "oversized"),
    ],
)
def test_control_decoding_is_strict(payload, reason):
    with pytest.raises(WireError) as info:
        decode_control(payload)
    assert info.value.reason == reason


def test_truth_carries_contacts_and_separations_and_round_trips():
    sc = Scene(robots=(RobotSpec("r1", "r1"),), obstacles=(ObstacleSpec("o1", (0.3, 0.0)),))
    plant = Plant(sc, positions={"r1": (0.0, 0.0)})
    drive(plant, "r1", (0.5, 0.0), 1.0)
    truth = decode_truth(encode_truth(plant.truth(123, {"extra": 1})))
    assert truth["t_ns"] == 123 and truth["extra"] == 1
    assert truth["contacts"]["robot_obstacle"] == 1
    assert truth["min_separation_m"]["robot_obstacle"] == pytest.approx(0.0, abs=1e-3)
    assert truth["min_separation_m"]["robot_robot"] is None  # a single robot has no pair
    assert truth["robots"]["r1"]["position_m"][0] == pytest.approx(0.3 - 0.08 - R, abs=1e-3)
    with pytest.raises(WireError):
        decode_truth(json.dumps({"v": 1}).encode())


# --- Bench ----------------------------------------------------------------------------------------------------


def test_bench_sustains_fifty_robots_at_100_hz():
    result = run_plant_bench((50,), sim_seconds=0.3)
    (row,) = result["rows"]
    assert row["robots"] == 50 and row["realtime_factor"] == pytest.approx(10.0 / row["period_ms"])
    assert result["max_robots_at_100hz"] == 50


def test_bench_cli_prints_json(capsys):
    from onboard.cli import main

    assert main(["bench", "plant", "--robots", "10", "--seconds", "0.1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["rows"][0]) >= {"robots", "period_ms", "realtime_factor"}
    assert out["max_robots_at_100hz"] in (0, 10)
