"""No replay across restarts: an agent refuses a mission command signed before it started (a restart forgets
the senders' seqs), except an e-stop, which can only stop it (`onboard.auth.MissionVerifier.not_before_ns`)."""

from __future__ import annotations

import pytest

from onboard.agent import Agent, AgentOptions
from onboard.auth import AuthError, MissionSigner, MissionVerifier
from onboard.config import fleet_key, load_fleet
from tests.conftest import REPO_ROOT
from tests.ground.helpers import ManualClock

FLEET_FILE = REPO_ROOT / "deploy" / "fleet.yaml"
MISSION_FILE = REPO_ROOT / "deploy" / "mission.yaml"
T_START = 1_000_000_000_000


def test_the_verifier_refuses_what_was_signed_before_it_started_but_an_estop():
    key = bytes(range(32))
    clock = ManualClock(T_START)
    verifier = MissionVerifier(key, clock=clock.now_ns, fleet="demo", not_before_ns=T_START)
    earlier = MissionSigner(key, "demo", clock=lambda: T_START - 500_000_000)  # 0.5 s before: in the window
    captured = earlier.sign("start", "m-1")
    with pytest.raises(AuthError) as exc:
        verifier.verify(captured)
    assert exc.value.reason == "before_start" and "0.500 s before this agent started" in str(exc.value)
    assert verifier.verify(earlier.sign("estop", "m-1")).kind == "estop"  # an e-stop is obeyed
    clock.t_ns += 100_000_000
    later = MissionSigner(key, "demo", clock=clock.now_ns)
    assert verifier.verify(later.sign("start", "m-2")).kind == "start"
    # Without not_before_ns (the ground station's own verifier) the old rule stands: the window alone.
    assert MissionVerifier(key, clock=clock.now_ns, fleet="demo").verify(captured).kind == "start"


def test_a_restarted_agent_refuses_a_start_captured_before_it_started(monkeypatch):
    clock = ManualClock(T_START)
    monkeypatch.setattr("onboard.agent.clock_from_env", lambda *_args: clock)
    key = fleet_key(load_fleet(FLEET_FILE))
    captured = MissionSigner(key, "demo", clock=lambda: T_START - 1_190_000_000).sign("start", "m-1")
    agent = Agent(AgentOptions("r1", FLEET_FILE, MISSION_FILE))
    clock.t_ns += 200_000_000
    with pytest.raises(AuthError) as exc:
        agent.verifier.verify(captured)
    assert exc.value.reason == "before_start"
