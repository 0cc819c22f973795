"""Foxglove's well-known schemas in the run log: the robot's pose and the paths in 3D.

``FoxgloveTopics`` sits between the runner and ``Recorder.write`` (and
``Recorder.row_writer``): every record goes on to the recorder unchanged, and
from the plant's ground truth
(/plant/state: x, y, psi) and the reference (/reference: x_ref, y_ref) it
also records, with the messages and schemas of ``foxglove-sdk``
(``foxglove.messages``, protobuf):

- /tf: ``foxglove.FrameTransform`` world -> base_link, each control step;
- /pose/robot and /pose/reference: ``foxglove.PoseInFrame`` in world, each
  control step (the reference's heading is the direction from its previous
  point: /reference carries no heading);
- /scene: ``foxglove.SceneUpdate``, once a second of sim time: the robot
  body (a box and a heading arrow in base_link, frame-locked, so it follows
  /tf) and the two paths (world, line strips of the points since the last
  update, a new entity each time, so the whole path stays drawn).

All are stamped with the sim time (log time and the messages' timestamps),
like every other topic. Foxglove's 3D panel then shows the robot on its path
with no settings; logs/foxglove_layout.json arranges it with the plots.
"""
from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from typing import Any

from .protorow import _varint
from .topics import (FOXGLOVE_REFERENCE_POSE, FOXGLOVE_ROBOT_POSE, FOXGLOVE_SCENE, FOXGLOVE_TF, PLANT_STATE,
                     REFERENCE, ROBOT_FRAME, WORLD_FRAME)

__all__ = ["FoxgloveTopics", "SCHEMAS"]


def _messages():
    import foxglove.messages as fm  # foxglove-sdk; imported when a run records its Foxglove topics

    return fm


def schema_of(cls) -> tuple[str, str, bytes]:
    """(name, encoding, FileDescriptorSet bytes) of a foxglove-sdk message class."""
    s = cls.get_schema()
    return s.name, s.encoding, bytes(s.data)


def _field(number: int, wire: int) -> int:
    return (number << 3) | wire


# The per-step messages by struct.pack (a step's three cost ~3 us instead of ~20 us through
# foxglove-sdk's encode); the fields as foxglove.FrameTransform and foxglove.PoseInFrame
# number them, checked against foxglove-sdk's own schemas when a FoxgloveTopics starts
# (and foxglove-sdk's encode is used if they ever differ). Every field is written, zeros
# too (valid protobuf: a decoder reads the same message).
_VEC3_QUAT = struct.Struct("<BdBdBd" "BB" "BdBdBdBd")  # Vector3 x y z, then Quaternion's tag+length and x y z w
_DOUBLE = struct.Struct("<d")
_POINT_XY = struct.Struct("<BBBdBd")  # LinePrimitive.points (field 5): a Point3 of x (1) and y (2), z = 0 left out
_EXPECTED = {
    "foxglove.Vector3": {"x": 1, "y": 2, "z": 3},
    "foxglove.Quaternion": {"x": 1, "y": 2, "z": 3, "w": 4},
    "foxglove.Pose": {"position": 1, "orientation": 2},
    "foxglove.PoseInFrame": {"timestamp": 1, "frame_id": 2, "pose": 3},
    "foxglove.FrameTransform": {"timestamp": 1, "parent_frame_id": 2, "child_frame_id": 3, "translation": 4,
                                "rotation": 5},
    "google.protobuf.Timestamp": {"seconds": 1, "nanos": 2},
}


# /scene's paths, packed around foxglove-sdk's own encode of the rest (see FoxgloveTopics._path_entity)
_SCENE_EXPECTED = {
    "foxglove.SceneUpdate": {"deletions": 1, "entities": 2},
    "foxglove.SceneEntity": {"timestamp": 1, "frame_id": 2, "id": 3, "lifetime": 4, "frame_locked": 5, "metadata": 6,
                             "arrows": 7, "cubes": 8, "spheres": 9, "cylinders": 10, "lines": 11, "triangles": 12,
                             "texts": 13, "models": 14},
    "foxglove.LinePrimitive": {"type": 1, "pose": 2, "thickness": 3, "scale_invariant": 4, "points": 5, "color": 6,
                               "colors": 7, "indices": 8},
    "foxglove.Point3": {"x": 1, "y": 2, "z": 3},
    "google.protobuf.Timestamp": {"seconds": 1, "nanos": 2},
}


def _numbers_match(*schemas: tuple[str, str, bytes], expected: dict[str, dict[str, int]] = _EXPECTED,
                   exact: bool = False) -> bool:
    """Whether the schemas number the expected messages' fields as expected; ``exact``: those
    fields and no other (where bytes are packed around foxglove-sdk's, a field added later would
    go unwritten)."""
    from google.protobuf import descriptor_pb2

    found: dict[str, dict[str, int]] = {}
    for _, _, data in schemas:
        for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
            for m in f.message_type:
                found[f"{f.package}.{m.name}"] = {fd.name: fd.number for fd in m.field}
    return all(found.get(name) == fields if exact else
               all(found.get(name, {}).get(k) == v for k, v in fields.items())
               for name, fields in expected.items())


class _Packer:
    """PoseInFrame and FrameTransform bytes for a planar pose (x, y, psi) at sim time t."""

    def __init__(self):
        d = 1  # wire type of a double
        self._vq = (_field(1, d), _field(2, d), _field(3, d), _field(2, 2), 36,
                    _field(1, d), _field(2, d), _field(3, d), _field(4, d))
        world, base = b"world", b"base_link"
        self._frame = bytes((_field(2, 2), len(world))) + world  # PoseInFrame.frame_id
        self._tf_frames = (bytes((_field(2, 2), len(world))) + world + bytes((_field(3, 2), len(base))) + base)
        self._pose_head = bytes((_field(3, 2), 2 + 27 + 2 + 36, _field(1, 2), 27))  # pose { position {

    def _stamp(self, t: float) -> bytes:
        ns = round(t * 1e9)
        body = bytes((_field(1, 0),)) + _varint(ns // 1_000_000_000) + bytes((_field(2, 0),)) + _varint(ns % 1_000_000_000)
        return bytes((_field(1, 2), len(body))) + body

    def _vec_quat(self, x: float, y: float, psi: float) -> bytes:
        a, b, c, qt, ql, qa, qb, qc, qd = self._vq
        return _VEC3_QUAT.pack(a, x, b, y, c, 0.0, qt, ql, qa, 0.0, qb, 0.0, qc, math.sin(psi / 2), qd, math.cos(psi / 2))

    def pose_in_frame(self, t: float, x: float, y: float, psi: float) -> bytes:
        return self._stamp(t) + self._frame + self._pose_head + self._vec_quat(x, y, psi)

    def frame_transform(self, t: float, x: float, y: float, psi: float) -> bytes:
        vq = self._vec_quat(x, y, psi)  # translation (field 4) then rotation (field 5): retag both
        return (self._stamp(t) + self._tf_frames + bytes((_field(4, 2), 27)) + vq[:27]
                + bytes((_field(5, 2), 36)) + vq[29:])

    @staticmethod
    def path_points(path: list[tuple[float, float]]) -> bytes | None:
        """A line strip's points (LinePrimitive.points: Point3 (x, y, 0) each) as foxglove-sdk
        encodes them: a coordinate equal to 0.0 (-0.0 too) left out, as proto3 leaves a default.
        None if a point is not a pair of floats (then foxglove-sdk builds the line)."""
        parts = []
        append, pack, both = parts.append, _DOUBLE.pack, _POINT_XY.pack
        for pt in path:
            if pt.__class__ is not tuple or len(pt) != 2:
                return None
            x, y = pt
            if x.__class__ is not float or y.__class__ is not float:
                return None
            if x != 0.0 and y != 0.0:  # NaN too: only a zero is left out
                append(both(0x2A, 18, 0x09, x, 0x11, y))
            else:
                body = (b"\x09" + pack(x) if x != 0.0 else b"") + (b"\x11" + pack(y) if y != 0.0 else b"")
                append(bytes((0x2A, len(body))) + body)
        return b"".join(parts)


SCHEMAS = {FOXGLOVE_TF: "FrameTransform", FOXGLOVE_ROBOT_POSE: "PoseInFrame",
           FOXGLOVE_REFERENCE_POSE: "PoseInFrame", FOXGLOVE_SCENE: "SceneUpdate"}


class FoxgloveTopics:
    """A record function (topic, sim time, message) that also writes the Foxglove topics.

    recorder: a logs.recorder.Recorder (its write and write_encoded are used).
    body: the robot's box (length, width, height) in m, drawn in base_link.
    scene_period_s: sim time between /scene updates.
    also: more sinks of the Foxglove messages, called as also(topic, sim_time, data, schema)
      with schema (name, encoding, bytes): e.g. a live Foxglove server.
    """

    def __init__(self, recorder, *, body: tuple[float, float, float] = (0.30, 0.25, 0.12),
                 scene_period_s: float = 1.0, also: list[Callable[[str, float, bytes, tuple], None]] | None = None):
        self.fm = _messages()
        self.recorder = recorder
        self.write = recorder.write
        self.body = body
        self.scene_period_s = scene_period_s
        self.also = list(also or [])
        fm = self.fm
        self._schemas = {topic: schema_of(getattr(fm, name)) for topic, name in SCHEMAS.items()}
        fast = _numbers_match(self._schemas[FOXGLOVE_TF], self._schemas[FOXGLOVE_ROBOT_POSE])
        # the same bytes in C where the recorder runs its C hot path (logs._row_native)
        native = getattr(recorder, "native_module", None)
        self.packer = (native if native is not None else _Packer()) if fast else None
        # /scene's path points packed (the same bytes as foxglove-sdk's; None: foxglove-sdk's Point3s)
        self._path_points = ((native if native is not None else _Packer()).path_points
                             if _numbers_match(self._schemas[FOXGLOVE_SCENE], expected=_SCENE_EXPECTED, exact=True) else None)
        self._line_parts: dict[str, tuple[bytes, bytes]] = {}  # path name -> (LinePrimitive's fields 1-4, its color)
        self._body_tail: bytes | None = None  # the body entity's bytes after its timestamp
        self._next_scene = 0.0
        self._segment = 0
        self._robot_path: list[tuple[float, float]] = []
        self._ref_path: list[tuple[float, float]] = []
        self._last_ref: tuple[float, float] | None = None
        self._ref_psi = 0.0
        self._encoded: dict[str, Callable[[float, bytes], None]] = {}  # _writer's, per topic
        self._plant_writers: tuple[Callable[[float, bytes], None], ...] | None = None  # /tf, /pose/robot
        self._reference_writer: Callable[[float, bytes], None] | None = None  # /pose/reference

    def row_writer(self, topic: str, field_names, kinds) -> Callable[..., None]:
        """The recorder's row writer of ``topic`` (logs.recorder.Recorder.row_writer); for
        /plant/state and /reference also the Foxglove topics derived from each row."""
        write = self.recorder.row_writer(topic, field_names, kinds)
        names = list(field_names)
        if topic == PLANT_STATE and {"x", "y", "psi"} <= set(names):
            ix, iy, ip = names.index("x"), names.index("y"), names.index("psi")
            plant = self._plant_xy

            def plant_row(t: float, *values) -> None:
                write(t, *values)
                plant(t, values[ix], values[iy], values[ip])
            return plant_row
        if topic == REFERENCE and {"x_ref", "y_ref"} <= set(names):
            ix, iy = names.index("x_ref"), names.index("y_ref")
            reference = self._reference_xy

            def reference_row(t: float, *values) -> None:
                write(t, *values)
                reference(t, values[ix], values[iy])
            return reference_row
        return write

    def __call__(self, topic: str, t: float, msg: Mapping[str, Any]) -> None:
        self.write(topic, t, msg)
        if topic == PLANT_STATE:
            self._plant(t, msg)
        elif topic == REFERENCE:
            self._reference(t, msg)

    # -- encoding -------------------------------------------------------------------
    def _emit(self, topic: str, t: float, data: bytes) -> None:
        write = self._encoded.get(topic)
        if write is None:
            write = self._writer(topic)
        write(t, data)

    def _writer(self, topic: str) -> Callable[[float, bytes], None]:
        """writer(t, data) of one Foxglove topic: the recorder's encoded writer (opening its
        channel), and the `also` sinks after it."""
        name, encoding, schema = self._schemas[topic]
        write = self.recorder.encoded_writer(topic, schema_name=name, schema_data=schema, schema_encoding=encoding)
        if self.also:
            record, sinks, schema_of_topic = write, list(self.also), self._schemas[topic]

            def write(t: float, data: bytes) -> None:
                record(t, data)
                for sink in sinks:
                    sink(topic, t, data, schema_of_topic)
        self._encoded[topic] = write
        return write

    def _stamp(self, t: float):
        ns = round(t * 1e9)
        return self.fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def _pose(self, x: float, y: float, psi: float):
        fm = self.fm
        return fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0),
                       orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2)))

    def _plant(self, t: float, msg: Mapping[str, Any]) -> None:
        x, y, psi = msg.get("x"), msg.get("y"), msg.get("psi")
        if x is None or y is None or psi is None:
            return
        self._plant_xy(t, x, y, psi)

    def _plant_xy(self, t: float, x: float, y: float, psi: float) -> None:
        packer = self.packer
        if packer is not None:
            writers = self._plant_writers  # each step: the two writers, no lookups
            if writers is not None:
                writers[0](t, packer.frame_transform(t, x, y, psi))
                writers[1](t, packer.pose_in_frame(t, x, y, psi))
            else:  # the first: each channel opens with its first message, as _emit opens it
                self._emit(FOXGLOVE_TF, t, packer.frame_transform(t, x, y, psi))
                self._emit(FOXGLOVE_ROBOT_POSE, t, packer.pose_in_frame(t, x, y, psi))
                self._plant_writers = (self._encoded[FOXGLOVE_TF], self._encoded[FOXGLOVE_ROBOT_POSE])
        else:
            self._plant_sdk(t, x, y, psi)
        self._robot_path.append((x, y))
        if t >= self._next_scene - 1e-9:
            self._scene(t)
            self._next_scene = t + self.scene_period_s

    def _plant_sdk(self, t: float, x: float, y: float, psi: float) -> None:
        fm = self.fm
        stamp = self._stamp(t)
        half = psi / 2
        self._emit(FOXGLOVE_TF, t, fm.FrameTransform(
            timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=ROBOT_FRAME,
            translation=fm.Vector3(x=x, y=y, z=0.0),
            rotation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))).encode())
        self._emit(FOXGLOVE_ROBOT_POSE, t, fm.PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME,
                                                          pose=self._pose(x, y, psi)).encode())

    def _reference(self, t: float, msg: Mapping[str, Any]) -> None:
        x, y = msg.get("x_ref"), msg.get("y_ref")
        if x is None or y is None:
            return
        self._reference_xy(t, x, y)

    def _reference_xy(self, t: float, x: float, y: float) -> None:
        if self._last_ref is not None and (x, y) != self._last_ref:
            self._ref_psi = math.atan2(y - self._last_ref[1], x - self._last_ref[0])
        self._last_ref = (x, y)
        if self.packer is not None:
            write = self._reference_writer
            if write is not None:
                write(t, self.packer.pose_in_frame(t, x, y, self._ref_psi))
            else:
                self._emit(FOXGLOVE_REFERENCE_POSE, t, self.packer.pose_in_frame(t, x, y, self._ref_psi))
                self._reference_writer = self._encoded[FOXGLOVE_REFERENCE_POSE]
        else:
            self._emit(FOXGLOVE_REFERENCE_POSE, t, self.fm.PoseInFrame(
                timestamp=self._stamp(t), frame_id=WORLD_FRAME, pose=self._pose(x, y, self._ref_psi)).encode())
        self._ref_path.append((x, y))

    def _body_entity(self, stamp):
        """The robot body's SceneEntity (a box and a heading arrow in base_link); stamp None: without
        its timestamp (field 1), for the bytes that follow it."""
        fm = self.fm
        length, width, height = self.body
        return fm.SceneEntity(
            timestamp=stamp, frame_id=ROBOT_FRAME, id="robot", frame_locked=True,
            cubes=[fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=height / 2),
                                                 orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                    size=fm.Vector3(x=length, y=width, z=height),
                                    color=fm.Color(r=0.2, g=0.45, b=0.9, a=0.9))],
            arrows=[fm.ArrowPrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=height),
                                                   orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                      shaft_length=length * 0.6, shaft_diameter=0.02, head_length=0.08,
                                      head_diameter=0.06, color=fm.Color(r=1.0, g=0.8, b=0.1, a=1.0))])

    def _scene(self, t: float) -> None:
        fm = self.fm
        stamp = self._stamp(t)
        ns = round(t * 1e9)
        if self._path_points is not None and ns >= 0:  # fields numbered as expected: the body's others encoded once
            if self._body_tail is None:
                self._body_tail = self._body_entity(None).encode()
            sec, nsec = divmod(ns, 1_000_000_000)
            # Timestamp {seconds (1), nanos (2)}, a zero left out as foxglove-sdk leaves it; field 1 of the entity
            ts = (b"\x08" + _varint(sec) if sec else b"") + (b"\x10" + _varint(nsec) if nsec else b"")
            encoded = [b"\x0a" + _varint(len(ts)) + ts + self._body_tail]
        else:
            encoded = [self._body_entity(stamp).encode()]
        for name, path, color in (("robot", self._robot_path, fm.Color(r=0.2, g=0.45, b=0.9, a=1.0)),
                                  ("reference", self._ref_path, fm.Color(r=0.9, g=0.3, b=0.2, a=1.0))):
            if len(path) >= 2:
                points = self._path_points(path) if self._path_points is not None else None
                if points is not None:
                    encoded.append(self._path_entity(stamp, name, color, points))
                else:
                    encoded.append(fm.SceneEntity(
                        timestamp=stamp, frame_id=WORLD_FRAME, id=f"path/{name}/{self._segment}",
                        lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.02,
                                                scale_invariant=False, color=color,
                                                points=[fm.Point3(x=px, y=py, z=0.0) for px, py in path])]).encode())
            del path[:-1]  # the next segment starts where this one ends
        self._segment += 1
        # SceneUpdate {entities (2)}: each entity's bytes as a length-delimited field, as its encode() writes them
        self._emit(FOXGLOVE_SCENE, t, b"".join(b"\x12" + _varint(len(e)) + e for e in encoded))

    def _path_entity(self, stamp, name: str, color, points: bytes) -> bytes:
        """The SceneEntity of one path segment as foxglove-sdk encodes it, its points packed:
        the entity's fields 1-3 and the line's other fields by foxglove-sdk, in field order."""
        fm = self.fm
        parts = self._line_parts.get(name)
        if parts is None:
            head = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.02,
                                    scale_invariant=False).encode()  # fields 1-4, before the points (5)
            c = color.encode()
            parts = self._line_parts[name] = (head, b"\x32" + _varint(len(c)) + c)  # color: field 6
        line = parts[0] + points + parts[1]
        entity = fm.SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id=f"path/{name}/{self._segment}").encode()
        return entity + b"\x5a" + _varint(len(line)) + line  # lines: field 11, the entity's last here
