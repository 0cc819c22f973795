"""Foxglove's well-known schemas in a run's log: what the mcap reader and protobuf decoder see
equals the plant's ground truth and the reference."""
from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from hil.runner import run_scenario
from hil.scenario import parse_scenario
from logs.reader import load_run
from logs.topics import FOXGLOVE_REFERENCE_POSE, FOXGLOVE_ROBOT_POSE, FOXGLOVE_SCENE, FOXGLOVE_TF

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = 2.5
    sc = parse_scenario(data, path="circle-short.toml")
    r = run_scenario(sc, out_dir=tmp_path_factory.mktemp("foxglove"), in_process=True)
    assert r.ok, r.error
    return r.mcap_path


def _decoded(path: Path) -> dict[str, list]:
    """(log_time, decoded protobuf message, schema name) per Foxglove topic, through mcap's own reader."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message, obj in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[FOXGLOVE_TF, FOXGLOVE_ROBOT_POSE, FOXGLOVE_REFERENCE_POSE, FOXGLOVE_SCENE]):
            out.setdefault(channel.topic, []).append((message.log_time, obj, schema.name))
    return out


def _ns(stamp) -> int:
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def test_frame_transform_and_poses_equal_the_ground_truth(recorded):
    run = load_run(recorded)
    plant = run.messages("/plant/state")
    ref = run.messages("/reference")
    fox = _decoded(recorded)
    tf, pose, ref_pose = fox[FOXGLOVE_TF], fox[FOXGLOVE_ROBOT_POSE], fox[FOXGLOVE_REFERENCE_POSE]
    assert {s for *_, s in tf} == {"foxglove.FrameTransform"}
    assert {s for *_, s in pose} == {s for *_, s in ref_pose} == {"foxglove.PoseInFrame"}
    assert len(tf) == len(pose) == len(plant) and len(ref_pose) == len(ref) and len(plant) > 200
    for (log_ns, t, _), (_, p, _), row in zip(tf, pose, plant):
        assert log_ns == _ns(t.timestamp) == _ns(p.timestamp) == round(row["t"] * 1e9)
        assert (t.parent_frame_id, t.child_frame_id, p.frame_id) == ("world", "base_link", "world")
        assert (t.translation.x, t.translation.y, t.translation.z) == (row["x"], row["y"], 0.0)
        assert (p.pose.position.x, p.pose.position.y) == (row["x"], row["y"])
        for q in (t.rotation, p.pose.orientation):
            assert (q.x, q.y) == (0.0, 0.0)
            assert math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z) == pytest.approx(
                math.atan2(math.sin(row["psi"]), math.cos(row["psi"])), abs=1e-12)
    for (log_ns, p, _), row in zip(ref_pose, ref):
        assert log_ns == _ns(p.timestamp) == round(row["t"] * 1e9)
        assert (p.pose.position.x, p.pose.position.y) == (row["x_ref"], row["y_ref"])


def test_scene_has_the_robot_body_and_both_paths(recorded):
    run = load_run(recorded)
    plant = run.messages("/plant/state")
    scene = _decoded(recorded)[FOXGLOVE_SCENE]
    assert {s for *_, s in scene} == {"foxglove.SceneUpdate"}
    assert len(scene) == 3  # t = 0, 1, 2 s
    robot_points = []
    for _, update, _ in scene:
        ids = [e.id for e in update.entities]
        assert ids[0] == "robot"
        body = update.entities[0]
        assert body.frame_id == "base_link" and body.frame_locked and len(body.cubes) == 1
        for e in update.entities[1:]:
            assert e.frame_id == "world" and len(e.lines) == 1
            if e.id.startswith("path/robot/"):
                pts = [(p.x, p.y) for p in e.lines[0].points]
                robot_points += pts if not robot_points else pts[1:]  # segments share their joint
    assert robot_points == [(r["x"], r["y"]) for r in plant][:len(robot_points)]
    assert len(robot_points) > 150


def test_our_reader_reads_the_foxglove_topics_as_nested_dicts(recorded):
    run = load_run(recorded)
    first = run.messages(FOXGLOVE_TF)[0]
    assert first["parent_frame_id"] == "world" and first["child_frame_id"] == "base_link"
    assert "translation" in first and json.dumps(first)


def test_the_shipped_layout_is_the_built_one_and_names_topics_a_run_has(recorded):
    from logs.foxglove_layout import LAYOUT_PATH, layout_json

    text = LAYOUT_PATH.read_text()
    assert text == layout_json(), "regenerate: python -m logs.foxglove_layout > logs/foxglove_layout.json"
    layout = json.loads(text)
    panels, paths = [], []

    def walk(node):
        if isinstance(node, dict):
            if node.get("type") == "panel":
                panels.append(node["panelType"])
                config = node["config"]
                paths.extend(p["value"] for p in config.get("paths", []))
                if "topicPath" in config:
                    paths.append(config["topicPath"])
                paths.extend(config.get("topics", {}))
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(layout["content"])
    assert "ThreeDee" in panels and panels.count("Plot") >= 2 and "RawMessages" in panels
    run = load_run(recorded)
    for path in paths:
        topic, _, field = path.partition(".")
        assert run.has(topic), path
        if field:
            assert field in run.table(topic), path


@pytest.mark.parametrize("t, x, y, psi", [(0.0, 0.0, 0.0, 0.0), (1.25, 2.5, -1.0, 3.0), (1e5 + 0.01, -1e3, 7.0, -2.9)])
def test_packed_poses_are_what_foxglove_sdk_encodes(t, x, y, psi):
    from logs.protorow import runtime_class
    from logs.scene import _Packer, _numbers_match, schema_of
    import foxglove.messages as fm

    assert _numbers_match(schema_of(fm.FrameTransform), schema_of(fm.PoseInFrame))
    ns = round(t * 1e9)
    stamp = fm.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)
    q = fm.Quaternion(x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2))
    sdk_tf = fm.FrameTransform(timestamp=stamp, parent_frame_id="world", child_frame_id="base_link",
                               translation=fm.Vector3(x=x, y=y, z=0.0), rotation=q).encode()
    sdk_pose = fm.PoseInFrame(timestamp=stamp, frame_id="world",
                              pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0), orientation=q)).encode()
    packer = _Packer()
    for cls, ours, theirs in ((fm.FrameTransform, packer.frame_transform(t, x, y, psi), sdk_tf),
                              (fm.PoseInFrame, packer.pose_in_frame(t, x, y, psi), sdk_pose)):
        name, _, data = schema_of(cls)
        klass = runtime_class(data, name)
        assert klass.FromString(ours) == klass.FromString(theirs)


def _sdk_scene(fm, t, body, segment, robot, reference):
    """/scene's SceneUpdate as foxglove-sdk builds it whole (the reference for the packed paths)."""
    ns = round(t * 1e9)
    stamp = fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)
    length, width, height = body
    entities = [fm.SceneEntity(
        timestamp=stamp, frame_id="base_link", id="robot", frame_locked=True,
        cubes=[fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=height / 2),
                                             orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                size=fm.Vector3(x=length, y=width, z=height),
                                color=fm.Color(r=0.2, g=0.45, b=0.9, a=0.9))],
        arrows=[fm.ArrowPrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=height),
                                               orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                  shaft_length=length * 0.6, shaft_diameter=0.02, head_length=0.08,
                                  head_diameter=0.06, color=fm.Color(r=1.0, g=0.8, b=0.1, a=1.0))])]
    for name, path, color in (("robot", robot, fm.Color(r=0.2, g=0.45, b=0.9, a=1.0)),
                              ("reference", reference, fm.Color(r=0.9, g=0.3, b=0.2, a=1.0))):
        if len(path) >= 2:
            entities.append(fm.SceneEntity(
                timestamp=stamp, frame_id="world", id=f"path/{name}/{segment}",
                lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.02,
                                        scale_invariant=False, color=color,
                                        points=[fm.Point3(x=px, y=py, z=0.0) for px, py in path])]))
    return fm.SceneUpdate(entities=entities).encode()


@pytest.mark.parametrize("native", [False, True], ids=["python", "native"])
def test_scene_with_packed_paths_is_foxglove_sdks_bytes(native):
    """/scene's paths packed (logs.scene._Packer.path_points, or logs._row_native's) give the
    bytes foxglove-sdk's own SceneUpdate encode gives: zeros, -0.0, NaN, inf, long and short paths."""
    import random

    import foxglove.messages as fm
    from logs import rowwriter
    from logs.scene import FoxgloveTopics

    mod = rowwriter.native_module(build=True) if native else None
    if native and mod is None:
        pytest.skip("logs._row_native cannot be built here (DDMR_HIL_NATIVE=off or no compiler)")

    class Recorder:  # what FoxgloveTopics uses of logs.recorder.Recorder
        native_module = mod

        def write(self, topic, t, msg):
            pass

    ft = FoxgloveTopics(Recorder())
    assert ft._path_points is not None  # the packed path is taken
    got = []
    ft._emit = lambda topic, t, data: got.append((topic, t, data))
    rng = random.Random(3)
    odd = [0.0, -0.0, math.nan, math.inf, -math.inf, 5e-324, -1.5, 1e300]
    for segment in range(40):
        def point():
            return tuple(rng.choice(odd) if rng.random() < 0.2 else rng.uniform(-5, 5) for _ in range(2))
        robot = [point() for _ in range(rng.choice((0, 1, 2, 7, 101, 300)))]
        reference = [point() for _ in range(rng.choice((0, 1, 2, 101)))]
        t = segment * 1.0 + 0.25 if segment else 0.0  # t = 0: a Timestamp of zeros, still written
        ft._robot_path[:] = robot
        ft._ref_path[:] = reference
        ft._scene(t)
        assert got[-1][0] == "/scene"
        assert got[-1][2] == _sdk_scene(fm, t, ft.body, segment, robot, reference), segment
    # a time of many seconds (a longer varint), then a point that is not a pair of floats: foxglove-sdk
    # builds that line, with the same bytes
    for segment, t, robot in ((40, 123456.789, [(0.5, 1.0), (2.0, 0.0)]), (41, 123457.0, [(1, 2), (0.5, 0.25)])):
        ft._robot_path[:] = robot
        ft._ref_path[:] = []
        ft._scene(t)
        assert got[-1][2] == _sdk_scene(fm, t, ft.body, segment, robot, [])
