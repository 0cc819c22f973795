"""MAVLink 2 links (pymavlink, dialect "common").

- pose_link: sim to controller, the robot's pose each step as ODOMETRY
  (frame mapping paper ENU-like <-> MAVLink NED documented there).
- gcs: controller to ground stations (HEARTBEAT, state, arm/disarm, params).
- transport: the shared endpoint (URL checks, signing, counters, message hook).

Importing this package sets MAVLINK20=1 in the environment if unset (before
pymavlink's mavutil is first imported), so mavutil connections made by others
in the process speak MAVLink 2 too.

pymavlink itself is imported when first needed (``mavlink2``, the ground-station
link, an endpoint that sends): a controller process that only receives poses
(``--gcs none``) frames them with hil.mavlink.wire and never loads it (~75 ms).
"""
from typing import Any

from .transport import MavlinkEndpoint, MessageEvent, check_url
from .pose_link import (PoseCodec, PoseReceiver, PoseSample, PoseSender, decode_pose, encode_pose,
                        pose_message, wrap_angle)

__all__ = ["MavlinkEndpoint", "MessageEvent", "check_url", "mavlink2",
           "PoseCodec", "PoseReceiver", "PoseSample", "PoseSender", "decode_pose", "encode_pose",
           "pose_message", "wrap_angle", "GroundStationLink", "ParamTable", "ROVER_MODES"]

_GCS = ("GroundStationLink", "ParamTable", "ROVER_MODES")


def __getattr__(name: str) -> Any:
    """The names whose modules import pymavlink, imported on first use."""
    if name == "mavlink2":
        from .transport import mavlink2 as value
    elif name in _GCS:
        from . import gcs

        value = getattr(gcs, name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value
