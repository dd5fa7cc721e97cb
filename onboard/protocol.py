"""The wire API in one import: the message declarations and codec (onboard.messages) and mission
authentication (onboard.auth). Modules import what they use from here or from those two modules."""

from __future__ import annotations

from onboard import messages as _messages
from onboard.auth import MAC_DOMAIN, MissionSigner, MissionVerifier, mission_mac, sign_mission
from onboard.messages import *  # noqa: F403
from onboard.messages import (  # noqa: F401  (names outside messages.__all__ that callers use)
    BODY_NAME_MAX_LEN,
    DURATION_LIMIT,
    MAX_PARAM_STR_LEN,
    MAX_PARAMS,
    MAX_REASON_LEN,
    MISSION_TERMINAL_STATES,
    POSITION_LIMIT_M,
    VELOCITY_LIMIT_MPS,
    Message,
    canonical,
    decode_mission_command,
    decode_mission_state,
    decode_mocap_frame,
    decode_raw_mocap_frame,
    decode_robot_command,
    decode_robot_status,
    decode_signed_mission,
)
from onboard.spec import N_ACTIONS  # noqa: F401

__all__ = [*_messages.__all__, "MAC_DOMAIN", "MissionSigner", "MissionVerifier", "mission_mac", "sign_mission"]
