"""The one control step (`onboard.controller.Controller`): its dt_s and frame-age rules, that the safety layer
runs with them, and that the agent and lockstep command the same for the same frame and clock.

Everything runs the shipped model, deploy/models/meca_rg.onnx, in onnxruntime."""

from __future__ import annotations

import pytest

from onboard import protocol, spec
from onboard.agent import Agent, AgentOptions
from onboard.config import load_fleet, load_mission
from onboard.controller import MIN_DT_S, Controller, Step
from onboard.frame_reader import FrameReader, VelocityEstimator
from onboard.model import PolicyModel
from onboard.protocol import MocapFrame
from onboard.safety import SafetyLayer, SafetyLimits
from tests.conftest import REPO_ROOT
from tests.messages import At, mocap_frame
from tests.test_layering import import_with_blocked

FLEET_FILE = REPO_ROOT / "deploy" / "fleet.yaml"
MISSION_FILE = REPO_ROOT / "deploy" / "mission.yaml"
MODEL_FILE = REPO_ROOT / "deploy" / "models" / "meca_rg.onnx"
MANIFEST_FILE = REPO_ROOT / "deploy" / "models" / "manifest.yaml"
PERIOD_S = 0.1  # policy period of deploy/mission.yaml
T0_NS = 1_000_000_000_000


class ManualClock:
    """A clock that stands still until a test moves it (only now_ns is read on the paths tested here)."""

    scale = 1.0

    def __init__(self, t_ns: int = T0_NS) -> None:
        self.t_ns = t_ns

    def now_ns(self) -> int:
        return self.t_ns


class Publisher:
    """Stands in for one of the agent's zenoh publishers: keeps the payloads put on it."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(bytes(payload))


@pytest.fixture(scope="module")
def configs():
    return load_fleet(FLEET_FILE), load_mission(MISSION_FILE)


@pytest.fixture(scope="module")
def model() -> PolicyModel:
    return PolicyModel(MODEL_FILE, MANIFEST_FILE)


def frame_at(t_ns: int, ego_p=(0.0, 0.0), ego_v=(0.0, 0.0)) -> MocapFrame:
    """r1 at ego_p moving at ego_v, the other robots and both targets away from it, no obstacle bodies (the
    reader adds the mission's o1 at (0.4, 0.3) and o2 at (-0.5, -0.4))."""
    others = {f"r{i}": (-1.0 + 0.3 * i, -1.2) for i in range(2, 7)}
    targets = {"t1": At((0.0, 0.8), (0.1, 0.0)), "t2": (-0.8, 0.6)}
    return mocap_frame(1, t_ns, {"r1": At(ego_p, ego_v)} | others, targets)


def view_of(configs, frame: MocapFrame):
    fleet, mission = configs
    view, why = FrameReader(fleet.robot("r1"), fleet, mission).read(frame, VelocityEstimator().update(frame))
    assert view is not None, why
    return view


def controller(configs, model, clock: ManualClock, tick_on_frame: bool = False) -> Controller:
    fleet, mission = configs
    return Controller.from_config(model, mission, fleet.robot("r1"), clock.now_ns, tick_on_frame)


def test_the_controller_imports_without_zenoh_torch_pymunk_or_scipy():
    # It runs on the robot beside the agent, and in lockstep and the bench: numpy and onnxruntime only.
    result = import_with_blocked(["onboard.controller"], ("zenoh", "torch", "pymunk", "scipy", "onnx"))
    assert result["errors"] == {} and result["leaked"] == []


# --- The controller alone -----------------------------------------------------------------------------------


def test_a_step_runs_the_actor_on_the_views_observation_and_the_training_setpoint(configs, model):
    clock = ManualClock()
    view = view_of(configs, frame_at(clock.t_ns, ego_v=(0.3, -0.2)))
    step = controller(configs, model, clock).step(view, clock.t_ns)
    want_action, _ = model.act(view.observation(view.pads(model.pads)))
    assert isinstance(step, Step) and step.action == want_action and step.t_ns == clock.t_ns
    assert step.policy_velocity_mps == tuple(spec.velocity_setpoint(view.ego_v, want_action))
    # Inference is wall time: the clock stood still, the call did not take zero time.
    assert 0.0 < step.inference_us < 1e6
    with pytest.raises(AttributeError):
        step.action = 0  # frozen


def test_dt_s_is_a_period_or_on_frames_the_time_since_the_last_command_clamped(configs, model):
    clock = ManualClock()
    view = view_of(configs, frame_at(clock.t_ns))
    per_period = controller(configs, model, clock)
    on_frame = controller(configs, model, clock, tick_on_frame=True)
    assert per_period.step(view, clock.t_ns).dt_s == PERIOD_S
    assert on_frame.step(view, clock.t_ns).dt_s == PERIOD_S  # no command before: one period
    for gap_ns, want_s in (
        (20_000_000, 0.02),  # frames 20 ms apart
        (100_000, MIN_DT_S),  # two frames 0.1 ms apart: the floor
        (5_000_000_000, PERIOD_S),  # after a pause of 5 s: one period
    ):
        clock.t_ns += gap_ns
        assert on_frame.step(view, clock.t_ns).dt_s == pytest.approx(want_s, rel=1e-12)
        assert per_period.step(view, clock.t_ns).dt_s == PERIOD_S
    on_frame.hold(clock.t_ns)  # a zero command counts as the last command too
    clock.t_ns += 30_000_000
    assert on_frame.step(view, clock.t_ns).dt_s == pytest.approx(0.03, rel=1e-12)


def test_the_acceleration_limit_runs_over_dt_s_from_rest_after_a_hold(configs, model):
    fleet, mission = configs
    accel = min(mission.safety.accel_limit_mps2, fleet.robot("r1").max_accel_mps2)
    clock = ManualClock()
    view = view_of(configs, frame_at(clock.t_ns, ego_v=(0.4, 0.0)))  # the setpoint asks for >= 0.3 m/s
    on_frame = controller(configs, model, clock, tick_on_frame=True)
    on_frame.hold(clock.t_ns)
    clock.t_ns += 20_000_000
    step = on_frame.step(view, clock.t_ns)
    assert "accel" in step.limited
    speed = (step.velocity_mps[0] ** 2 + step.velocity_mps[1] ** 2) ** 0.5
    assert speed == pytest.approx(accel * 0.02, rel=1e-9)  # from rest, 20 ms of acceleration
    per_period = controller(configs, model, clock)
    assert "accel" not in per_period.step(view, clock.t_ns).limited  # over 0.1 s, 0.8 m/s is allowed


def test_the_frame_age_is_capture_to_now_never_negative_and_at_most_the_stale_limit(configs, model):
    clock = ManualClock()
    ctl = controller(configs, model, clock)
    stale_s = spec.STALE_FRAME_PERIODS * PERIOD_S
    for frame_t_ns, want_s in (
        (clock.t_ns, 0.0),
        (clock.t_ns - 40_000_000, 0.04),
        (clock.t_ns + 5_000_000, 0.0),  # a frame from the future (skewed clocks): 0, not negative
        (clock.t_ns - 10_000_000_000, stale_s),
    ):
        view = view_of(configs, frame_at(frame_t_ns))
        assert ctl.step(view, frame_t_ns).frame_age_s == pytest.approx(want_s, rel=1e-12, abs=0.0)


def test_the_step_applies_the_safety_layer_with_its_dt_and_frame_age(configs, model):
    fleet, mission = configs
    limits = SafetyLimits.from_config(mission, fleet.robot("r1"))
    clock = ManualClock()
    # r1 at 0.35 m from obstacle o1's centre, coming at it at 0.8 m/s: the shield's look-ahead binds.
    frame_t = {"fresh": clock.t_ns, "old": clock.t_ns - 200_000_000}
    steps = {}
    for name, t_ns in frame_t.items():
        view = view_of(configs, frame_at(t_ns, ego_p=(0.05, 0.3), ego_v=(0.8, 0.0)))
        steps[name] = step = controller(configs, model, clock).step(view, t_ns)
        want = SafetyLayer(limits).apply(
            step.policy_velocity_mps,
            view.ego_p,
            view.neighbors,
            dt_s=None,
            v_self_mps=view.ego_v,
            frame_age_s=step.frame_age_s,
        )
        assert step.velocity_mps == want.velocity_mps and step.limited == want.limited
    fresh, old = steps["fresh"], steps["old"]
    assert fresh.frame_age_s == 0.0 and old.frame_age_s == pytest.approx(0.2)
    assert fresh.policy_velocity_mps == old.policy_velocity_mps  # the same view: the same policy setpoint
    # On the fresh frame the obstacle is far enough; 0.2 s older, the robot may already be at it: the shield
    # looks further ahead and stops the approach.
    assert fresh.velocity_mps == fresh.policy_velocity_mps and fresh.limited == frozenset()
    assert "shield" in old.limited and old.velocity_mps[0] < fresh.velocity_mps[0]


# --- Agent and lockstep: the same command for the same frame and clock --------------------------------------


def agent_of(robot_id: str, clock: ManualClock, monkeypatch) -> Agent:
    """A real agent (configs, model and safety from the deploy files) on a manual clock, publishers kept
    here, mission started by hand: its ticks run the code a robot runs, without zenoh."""
    monkeypatch.setattr("onboard.agent.clock_from_env", lambda *_args: clock)
    agent = Agent(
        AgentOptions(robot_id, FLEET_FILE, MISSION_FILE, model_path=MODEL_FILE, manifest_path=MANIFEST_FILE)
    )
    agent._cmd_pub, agent._status_pub = Publisher(), Publisher()
    agent.machine.mission("start", "controller-test")
    return agent


def test_the_agent_and_lockstep_send_the_same_commands_on_the_same_frames(configs, model, monkeypatch):
    from sim.lockstep import LockstepAgents, plant_frame
    from sim.plant import Plant
    from sim.scene import Scene

    fleet, mission = configs
    robots = [r for r in fleet.robots if r.enabled]
    scene = Scene.from_configs(fleet, mission)
    plant = Plant(scene, None, seed=20_001)
    plant.reset(seed=20_001)
    plant.set_targets_active(True)
    names = [*(r.id for r in robots), *(t.id for t in mission.targets)]
    kinds = ["robot"] * len(robots) + ["target"] * len(mission.targets)
    lockstep = LockstepAgents(robots, fleet, mission, model, clock=lambda: round(plant.time_s * 1e9))
    clock = ManualClock()
    agents = [agent_of(r.id, clock, monkeypatch) for r in robots]
    t0 = plant.time_s
    limited, actions = set(), set()
    for k in range(30):
        frame = plant_frame(plant, k, names, kinds)
        ours = lockstep.step(frame)
        # The agent's clock reads the plant time of the step: the frame arrives as it is captured.
        clock.t_ns = frame.t_ns
        for agent, want in zip(agents, ours, strict=True):
            agent._last_heartbeat_ns = clock.t_ns  # mission control's heartbeat
            agent._slot.put(protocol.encode(frame), clock.t_ns)
            agent._tick(clock.now_ns())
            cmd = protocol.decode_robot_command(agent._cmd_pub.payloads[-1])
            assert cmd.mode == "run", agent.machine.state
            assert (cmd.t_ns, cmd.action, cmd.velocity_mps) == (want.t_ns, want.action, want.velocity_mps)
            assert list(cmd.velocity_mps) == list(want.velocity_mps)  # exactly, not approximately
            # What lockstep passes: the agent's frame age on the plant clock (0) and one policy period.
            assert want.frame_age_s == 0.0 and want.dt_s == PERIOD_S
            limited |= want.limited
            actions.add(want.action)
        for r, want in zip(robots, ours, strict=True):
            plant.set_command(r.id, want.velocity_mps, "run")
        plant.advance_to(t0 + (k + 1) * PERIOD_S)
    # The run exercised the policy and the safety layer, not only a robot at rest.
    assert len(actions) >= 3 and limited & {"shield", "fence", "accel", "speed"}
