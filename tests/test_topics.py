"""logs/topics.py is the one list of topic names: no module writes or reads a topic it does not declare.

Two checks: the source (every record/write/emit/table/has call in hil/, logs/ and bench/ whose
topic is a literal or an f-string must name a declared topic or family) and a run (every topic a
full-stack run recorded is declared)."""
from __future__ import annotations

import ast
import tomllib
from pathlib import Path

from logs.topics import CAN_PREFIX, MAVLINK_PREFIX, TOPIC_FAMILIES, TOPICS, can_topic, is_declared, mavlink_topic

ROOT = Path(__file__).resolve().parents[1]
CIRCLE = ROOT / "scenarios" / "circle.toml"
# the calls that take a topic first: Recorder.write, the runner's and sim side's record, the
# controller process's telemetry emit, the reader's table / has
TOPIC_CALLS = {"record", "record_late", "rec", "write", "emit", "table", "has",
               "rows", "_rows", "row_writer", "late_row_writer", "encoded_writer", "_DictRows"}  # row writers


def undeclared_topics(source: str, filename: str = "<source>") -> list[str]:
    """"file:line topic" of each call in `source` that names a topic outside logs/topics.py."""
    bad = []
    for node in ast.walk(ast.parse(source, filename)):
        if not (isinstance(node, ast.Call) and node.args):
            continue
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
        if name not in TOPIC_CALLS:
            continue
        arg = node.args[0]
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and arg.value.startswith("/"):
            if not is_declared(arg.value):
                bad.append(f"{filename}:{node.lineno} {arg.value}")
        elif isinstance(arg, ast.JoinedStr) and arg.values:
            # an f-string topic must be one family's prefix and one name: f"/can/{name}"
            head = arg.values[0]
            prefix = head.value if isinstance(head, ast.Constant) else ""
            if prefix.startswith("/") and (prefix not in TOPIC_FAMILIES or len(arg.values) != 2
                                           or not isinstance(arg.values[1], ast.FormattedValue)):
                bad.append(f"{filename}:{node.lineno} {ast.unparse(arg)}")
    return bad


def test_the_checker_finds_a_topic_logs_topics_does_not_declare():
    src = '''
def step(self, rec, t, name):
    self.record("/plant/state", t, {})          # declared
    self.record(f"/can/{name}", t, {})           # a declared family
    rec("/plant/stat", t, {})                    # a typo
    telemetry.emit("/controller/statistics", t, {})
    self.record(f"/canbus/{name}", t, {})        # no such family
    self.record(f"/can/{name}/raw", t, {})       # a family name with more after it
    os.write(fd, b"/plant/state")                # not a topic call's topic: bytes
'''
    assert undeclared_topics(src) == ["<source>:5 /plant/stat", "<source>:6 /controller/statistics",
                                      "<source>:7 f'/canbus/{name}'", "<source>:8 f'/can/{name}/raw'"]


def test_no_hil_logs_or_bench_module_writes_or_reads_an_undeclared_topic():
    files = sorted(f for d in ("hil", "logs", "bench") for f in (ROOT / d).rglob("*.py"))
    assert len(files) > 40
    bad = [b for f in files for b in undeclared_topics(f.read_text(), str(f.relative_to(ROOT)))]
    assert not bad, "topics not in logs/topics.py (add a constant there and use it):\n" + "\n".join(bad)


def test_the_families_and_helpers_build_the_names_the_readers_take_apart():
    assert can_topic("TorqueCommand") == "/can/TorqueCommand" and can_topic("x").startswith(CAN_PREFIX)
    assert mavlink_topic("ODOMETRY") == "/mavlink/ODOMETRY" and mavlink_topic("x").startswith(MAVLINK_PREFIX)
    assert is_declared("/can/WheelFeedback") and is_declared("/mavlink/HEARTBEAT")
    assert not is_declared("/can/") and not is_declared("/can/a/b") and not is_declared("/plant")
    assert all(t.startswith("/") for t in TOPICS)


def test_every_topic_a_full_stack_run_records_is_declared(tmp_path):
    from hil.runner import run_scenario
    from hil.scenario import parse_scenario
    from logs.reader import load_run

    data = tomllib.loads(CIRCLE.read_text())
    data["run"].update(duration=0.3)
    res = run_scenario(parse_scenario(data, path=str(CIRCLE)), out_dir=tmp_path, gcs=None)
    assert res.ok, res.error
    topics = set(load_run(res.mcap_path).counts())
    # the run's own topics, each family at least once (the frames, the pose, the controller's telemetry)
    assert {"/plant/state", "/controller/state", "/can/raw", "/can/Sync", "/can/TorqueCommand",
            "/can/WheelFeedback", "/mavlink/ODOMETRY", "/run/summary", "/drive/status"} <= topics
    assert sorted(t for t in topics if not is_declared(t)) == []


def test_the_readmes_table_of_topics_is_the_declared_set():
    """README.md's "Recordings" table lists every recorded topic logs/topics.py declares, and no other."""
    import re

    from logs.topics import READY

    text = (ROOT / "README.md").read_text()
    table = text[text.index("| topic | when | fields |"):]
    table = table[:table.index("\n\n")]
    listed = {t for row in table.splitlines()[2:] for t in re.findall(r"`(/[^`]*)`", row.split("|")[1])}
    families = {t for t in listed if "<" in t}
    assert families == {"/mavlink/<MSG>"}
    assert sorted(t for t in listed - families if not is_declared(t)) == []
    assert sorted(TOPICS - {READY} - listed) == []
