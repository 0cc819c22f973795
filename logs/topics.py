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
REFERENCE = "/reference"
CAN_RAW = "/can/raw"
CAN_PREFIX = "/can/"
MAVLINK_PREFIX = "/mavlink/"
DRIVE_STATUS = "/drive/status"
EVENTS = "/events"
RUN_SUMMARY = "/run/summary"
BUS_DROPS = "/bus/drops"  # t, node, dropped, total: frames a SocketCAN receive queue dropped

# Foxglove's well-known schemas (foxglove-sdk), derived from /plant/state and
# /reference by logs.scene.FoxgloveTopics, for Foxglove's 3D panel.
FOXGLOVE_TF = "/tf"  # foxglove.FrameTransform world -> base_link, each control step
FOXGLOVE_ROBOT_POSE = "/pose/robot"  # foxglove.PoseInFrame in world, each control step
FOXGLOVE_REFERENCE_POSE = "/pose/reference"  # foxglove.PoseInFrame in world, each control step
FOXGLOVE_SCENE = "/scene"  # foxglove.SceneUpdate: the robot body and the paths, once a second of sim time
WORLD_FRAME = "world"
ROBOT_FRAME = "base_link"

# Metadata record names and the keys the runner fills in.
META_RUN = "run"  # version, controller, bus, mode, fmu_sha256, dbc_sha256, schema_version
META_SCENARIO = "scenario"  # toml, path

# Extra column the reader adds to every table: the message's log time in
# seconds (sim time), so that topics without a "t" field can be plotted too.
LOG_TIME_COLUMN = "log_time"
