"""The recording contract shared by the Recorder, the reader, metrics and reports.

One MCAP file per run. Topic names and the fields the runner writes on each
are listed in logs/README.md; the constants here are the names code uses.
SCHEMA_VERSION is written into the "run" metadata by every Recorder and
checked by the reader: bump it when a topic's meaning or a field's unit
changes, so an old file gets a clear error rather than wrong numbers.
"""
from __future__ import annotations

SCHEMA_VERSION = 1
PROFILE = "ddmr-hil"

PLANT_STATE = "/plant/state"
CONTROLLER_STATE = "/controller/state"
CONTROLLER_EVENTS = "/controller/events"  # t, kind (armed, param_set, ...), detail: what replay re-applies
CONTROLLER_SUMMARY = "/controller/summary"  # once, as the controller process ends
REFERENCE = "/reference"
CAN_RAW = "/can/raw"
CAN_PREFIX = "/can/"  # + a DBC message name: each frame decoded (can_topic)
MAVLINK_PREFIX = "/mavlink/"  # + a MAVLink message name: each message's fields (mavlink_topic)
DRIVE_STATUS = "/drive/status"
EVENTS = "/events"
RUN_SUMMARY = "/run/summary"
BUS_DROPS = "/bus/drops"  # t, node, dropped, total: frames a SocketCAN receive queue dropped
# Not recorded: the controller process's first telemetry line (its pose URL), to the runner.
READY = "/ready"


def can_topic(frame_name: str) -> str:
    """The topic of one DBC message's decoded frames: ``/can/TorqueCommand``."""
    return CAN_PREFIX + frame_name


def mavlink_topic(msg_type: str) -> str:
    """The topic of one MAVLink message type's fields: ``/mavlink/ODOMETRY``."""
    return MAVLINK_PREFIX + msg_type


MAVLINK_ODOMETRY = mavlink_topic("ODOMETRY")  # the pose, as sent (raw) and decoded

# Foxglove's well-known schemas (foxglove-sdk), derived from /plant/state and
# /reference by logs.scene.FoxgloveTopics, for Foxglove's 3D panel.
FOXGLOVE_TF = "/tf"  # foxglove.FrameTransform world -> base_link, each control step
FOXGLOVE_ROBOT_POSE = "/pose/robot"  # foxglove.PoseInFrame in world, each control step
FOXGLOVE_REFERENCE_POSE = "/pose/reference"  # foxglove.PoseInFrame in world, each control step
FOXGLOVE_SCENE = "/scene"  # foxglove.SceneUpdate: the robot body and the paths, once a second of sim time
WORLD_FRAME = "world"
ROBOT_FRAME = "base_link"

# Every topic name above, and the families a name is built in (can_topic, mavlink_topic):
# tests/test_topics.py checks that hil writes no topic outside them.
TOPICS = frozenset({PLANT_STATE, CONTROLLER_STATE, CONTROLLER_EVENTS, CONTROLLER_SUMMARY, REFERENCE, CAN_RAW,
                    DRIVE_STATUS, EVENTS, RUN_SUMMARY, BUS_DROPS, READY, MAVLINK_ODOMETRY, FOXGLOVE_TF,
                    FOXGLOVE_ROBOT_POSE, FOXGLOVE_REFERENCE_POSE, FOXGLOVE_SCENE})
TOPIC_FAMILIES = (CAN_PREFIX, MAVLINK_PREFIX)


def is_declared(topic: str) -> bool:
    """A topic this module names, or one of its families' (``/can/<message>``, ``/mavlink/<message>``)."""
    return topic in TOPICS or any(topic.startswith(p) and len(topic) > len(p) and "/" not in topic[len(p):]
                                  for p in TOPIC_FAMILIES)

# Metadata record names and the keys the runner fills in.
META_RUN = "run"  # version, controller, bus, mode, fmu_sha256, dbc_sha256, schema_version
META_SCENARIO = "scenario"  # toml, path

# Extra column the reader adds to every table: the message's log time in
# seconds (sim time), so that topics without a "t" field can be plotted too.
LOG_TIME_COLUMN = "log_time"
