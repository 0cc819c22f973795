"""Recording and reading back: the Recorder's cost per message against its parts.

Per message: the shape of /plant/state or /controller/state, 20 float
fields, encoded alone as JSON (stdlib json and orjson), as protobuf
(logs.protorow, the Recorder's default) and as a fixed struct row (no field
names, no schema tools: the floor), then through the Recorder in each
encoding. Per control step: one step's records of a real full-stack run (the
dozen messages the runner writes: plant and controller state, reference,
three CAN frames raw and decoded, the ODOMETRY pose, the drive status),
through the Recorder in each encoding: us per step and MB per minute of run
at 100 Hz. Baselines measured in the same run: json encoding alone, and json +
mcap's Writer.add_message without the Recorder (its per-field type check,
time checks and chunk bookkeeping are the difference). The row writers
(Recorder.row_writer: positional values, no dict) are measured against
write() for the same messages, through the C extension (logs._row_native)
and through its pure-Python twin, per message and per step as the runner now
records (FoxgloveTopics.row_writer and encoded writers). The read-back rate is
load_run() plus table() of the topic: parse, CRC check, JSON decode, numpy
columns. Last, the whole reading side on a 120 s run at 100 Hz (12001 steps,
every topic of the contract): metrics, and the HTML report.
Each figure is the median of REPEATS interleaved rounds.
"""
from __future__ import annotations

import json
import shutil
import struct
import statistics
import tempfile
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from logs.metrics import compute_metrics
from logs.protorow import RowCodec
from logs.scene import SCHEMAS as _FOXGLOVE_SCHEMAS
from logs.scene import FoxgloveTopics

FOXGLOVE_TOPICS = set(_FOXGLOVE_SCHEMAS)
from logs.reader import load_run
from logs.recorder import Recorder
from logs.topics import CAN_RAW, PLANT_STATE
from logs.report import write_report
from logs.synthetic import write_synthetic_run

MESSAGES = 20000
REPEATS = 5
MESSAGE = {f"field_{i:02d}": 0.1234567 * (i + 1) for i in range(20)}


def _median_time(fn) -> float:
    return statistics.median(_timed(fn) for _ in range(REPEATS))


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _one_step_of_a_real_run(tmp: Path) -> list[tuple[str, float, dict, float | None]]:
    """The records of one control step of a short recorded full-stack (in-process) run, as the runner writes them."""
    from bench._common import ROOT, scenario_variant
    from hil.runner import run_scenario

    sc = scenario_variant(ROOT / "scenarios" / "circle.toml", duration=1.0)
    res = run_scenario(sc, out_dir=tmp / "step_source", in_process=True)
    run = load_run(res.mcap_path)
    t_step = 0.5
    out = []
    for topic, t, msg in run.iter_messages():
        if abs(t - t_step) < 1e-9 and topic != "/events" and topic not in FOXGLOVE_TOPICS:  # those are derived
            out.append((topic, t, msg, None))  # the runner writes wall_time as a field
    return out


def _step_figures(tmp: Path) -> list[dict]:
    records = _one_step_of_a_real_run(tmp)
    steps = 3000
    dt = 0.01

    def recorder(encoding: str, foxglove: bool = False):
        def go():
            name = f"{encoding}_foxglove" if foxglove else encoding
            with Recorder(tmp / f"steps_{name}.mcap", encoding=encoding) as rec:
                write = FoxgloveTopics(rec) if foxglove else rec.write
                for k in range(steps):
                    t = k * dt
                    for topic, _, msg, wall in records:
                        if wall is None:
                            write(topic, t, msg)
                        else:
                            write(topic, t, msg, wall_time=wall)
        return go

    def rows(native: bool):
        # as the runner records since the row writers: a row writer per topic (the Foxglove
        # topics derived from /plant/state and /reference rows), positional values
        def go():
            name = f"rows_{'native' if native else 'python'}"
            with Recorder(tmp / f"steps_{name}.mcap", native=native) as rec:
                fox = FoxgloveTopics(rec)
                writers = [(fox.row_writer(topic, list(msg), [type(v) for v in msg.values()]), tuple(msg.values()))
                           for topic, _, msg, _ in records]
                for k in range(steps):
                    t = k * dt
                    for write, values in writers:
                        write(t, *values)
        return go

    work = {"json": recorder("json"), "protobuf": recorder("protobuf"),
            "protobuf_foxglove": recorder("protobuf", foxglove=True), "rows_python": rows(False)}
    if _native_available():
        work["rows_native"] = rows(True)
    samples: dict[str, list[float]] = {name: [] for name in work}
    for _ in range(REPEATS):
        for name, fn in work.items():
            samples[name].append(_timed(fn))
    minutes = steps * dt / 60.0
    figs = []
    for name in work:
        t = statistics.median(samples[name])
        size = (tmp / f"steps_{name}.mcap").stat().st_size
        if name.startswith("rows_"):
            figs.append({"name": f"logs.step.{name}.us_per_step", "value": t / steps * 1e6, "unit": "us",
                         "what": f"one full-stack step's {len(records)} records by Recorder.row_writer "
                                 f"({'C extension logs._row_native' if name == 'rows_native' else 'pure-Python twin'}), "
                                 "+ /tf, /pose/*, /scene by FoxgloveTopics.row_writer, as the runner records now",
                         "baseline": "logs.step.protobuf_foxglove.us_per_step"})
            continue
        figs += [
            {"name": f"logs.step.{name}.us_per_step", "value": t / steps * 1e6, "unit": "us",
             "what": f"Recorder.write of one full-stack step's {len(records)} records ({name}, zstd"
                     + ("; + /tf, /pose/*, /scene by logs.scene.FoxgloveTopics, as the runner recorded before "
                        "the row writers)" if name.endswith("foxglove") else ")"),
             **({"baseline": "logs.step.json.us_per_step"} if name != "json" else {})},
            {"name": f"logs.step.{name}.mb_per_min", "value": size / 1e6 / minutes, "unit": "MB/min",
             "what": f"file size per minute of run at 100 Hz ({name}, zstd, 64 KiB chunks)",
             **({"baseline": "logs.step.json.mb_per_min"} if name != "json" else {})},
        ]
    return figs


def _native_available() -> bool:
    """logs._row_native can be had (built now if need be), unless DDMR_HIL_NATIVE=off."""
    from logs.rowwriter import PyChannelState, channel_state_class

    try:
        return channel_state_class(True) is not PyChannelState
    except Exception as e:  # no compiler, DDMR_HIL_NATIVE=off: the Python figures only
        print(f"[bench_logs] no native row writer figures: {e}")
        return False


RAW = {"t": 0.5, "wall_time": 1.7e9, "arbitration_id": 0x101, "is_extended": False, "is_fd": False, "dlc": 8,
       "data": "0011223344556677", "sender": "plant", "sender_pid": 0, "sender_node": 0, "direction": "tx"}


def _row_figures(tmp: Path) -> list[dict]:
    """Per message: Recorder.write against row_writer (Python twin, C extension), two shapes."""
    native = _native_available()
    shapes = {"floats20": MESSAGE, "can_raw": RAW}
    topics = {"floats20": PLANT_STATE, "can_raw": CAN_RAW}

    def writer(shape: str, how: str):
        msg = shapes[shape]
        names, kinds, values = list(msg), [type(v) for v in msg.values()], tuple(msg.values())
        topic = topics[shape]

        def go():
            with Recorder(tmp / f"row_{shape}_{how}.mcap", native=how == "native") as rec:
                if how == "write":
                    write = rec.write
                    for k in range(MESSAGES):
                        write(topic, k * 0.01, msg)
                else:
                    row = rec.row_writer(topic, names, kinds)
                    for k in range(MESSAGES):
                        row(k * 0.01, *values)
        return go

    hows = ["write", "python"] + (["native"] if native else [])
    work = {(shape, how): writer(shape, how) for shape in shapes for how in hows}
    samples: dict = {key: [] for key in work}
    for _ in range(REPEATS):
        for key, fn in work.items():
            samples[key].append(_timed(fn))
    figs = []
    what = {"write": "Recorder.write(topic, t, dict)", "python": "Recorder.row_writer, the pure-Python twin",
            "native": "Recorder.row_writer, the C extension logs._row_native"}
    shape_what = {"floats20": "a 20-float message", "can_raw": "a /can/raw message (6 numbers, 2 bools, 3 strings)"}
    for (shape, how), xs in samples.items():
        figs.append({"name": f"logs.row_writer.{shape}.{how}.us_per_msg",
                     "value": statistics.median(xs) / MESSAGES * 1e6, "unit": "us",
                     "what": f"{what[how]}: {shape_what[shape]}, protobuf, zstd, 64 KiB chunks"
                             + (" (baseline)" if how == "write" else ""),
                     **({"baseline": f"logs.row_writer.{shape}.write.us_per_msg"} if how != "write" else {})})
    return figs


def run() -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="bench_logs_"))
    encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False).encode

    def json_only():
        for _ in range(MESSAGES):
            encode(MESSAGE).encode()

    from orjson import dumps as orjson_dumps

    def orjson_only():
        for _ in range(MESSAGES):
            orjson_dumps(MESSAGE)

    codec = RowCodec("bench.Row", {name: float for name in MESSAGE})

    def protobuf_only():  # the Recorder's path for a full row of exact types: one struct.pack
        for _ in range(MESSAGES):
            codec.pack(MESSAGE)

    def protobuf_runtime():  # the protobuf runtime (upb): the path for anything else
        for _ in range(MESSAGES):
            codec.encode(MESSAGE)

    row = struct.Struct(f"<{len(MESSAGE)}d")

    def struct_only():
        for _ in range(MESSAGES):
            row.pack(*MESSAGE.values())

    def mcap_raw():
        with open(tmp / "raw.mcap", "wb") as f:
            w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
            w.start()
            cid = w.register_channel("/plant/state", "json", w.register_schema("s", "jsonschema", b"{}"))
            for k in range(MESSAGES):
                w.add_message(cid, k * 10_000_000, encode(MESSAGE).encode(), k * 10_000_000)
            w.finish()

    def recorder(compression: str, encoding: str = "protobuf"):
        def go():
            with Recorder(tmp / f"rec_{compression}_{encoding}.mcap", compression=compression,
                          encoding=encoding) as rec:
                for k in range(MESSAGES):
                    rec.write("/plant/state", k * 0.01, MESSAGE)
        return go

    # Interleaved rounds: the machine is shared, so load drifts; each kind
    # of work gets a sample in every round and the figure is the median.
    work = {"json": json_only, "orjson": orjson_only, "protobuf": protobuf_only, "protobuf_upb": protobuf_runtime,
            "struct": struct_only,
            "raw": mcap_raw, "rec": recorder("zstd"), "rec_json": recorder("zstd", "json"),
            "rec_none": recorder("none"),
            "read": lambda: load_run(tmp / "rec_zstd_protobuf.mcap").table("/plant/state"),
            "read_json": lambda: load_run(tmp / "rec_zstd_json.mcap").table("/plant/state")}
    samples: dict[str, list[float]] = {name: [] for name in work}
    for _ in range(REPEATS):
        for name, fn in work.items():
            samples[name].append(_timed(fn))
    (t_json, t_orjson, t_pb, t_upb, t_struct, t_raw, t_rec, t_rec_json, t_rec_none, t_read,
     t_read_json) = (statistics.median(samples[n]) for n in work)
    sizes = {"json": len(orjson_dumps(MESSAGE)), "protobuf": len(codec.encode(MESSAGE)), "struct": row.size}
    step_figs = _step_figures(tmp)
    row_figs = _row_figures(tmp)

    long_run = write_synthetic_run(tmp / "long.mcap", duration_s=120.0, dt=0.01,
                                   events=[(50.0, "param_change", '{"mass": 1.5}')])
    total_messages = sum(load_run(long_run).counts().values())
    t_metrics = _median_time(lambda: compute_metrics(load_run(long_run)))
    t_report = _timed(lambda: write_report([long_run], tmp / "report"))

    shutil.rmtree(tmp, ignore_errors=True)
    us = lambda seconds: seconds / MESSAGES * 1e6  # noqa: E731
    return [
        {"name": "logs.json_encode.us_per_msg", "value": us(t_json), "unit": "us",
         "what": "json encode of a 20-float message, alone (baseline)"},
        {"name": "logs.orjson_encode.us_per_msg", "value": us(t_orjson), "unit": "us",
         "what": f"orjson encode of that message ({sizes['json']} B)", "baseline": "logs.json_encode.us_per_msg"},
        {"name": "logs.protobuf_encode.us_per_msg", "value": us(t_pb), "unit": "us",
         "what": f"protobuf encode of that message, as the Recorder does (logs.protorow: struct.pack; "
                 f"{sizes['protobuf']} B)", "baseline": "logs.orjson_encode.us_per_msg"},
        {"name": "logs.protobuf_upb_encode.us_per_msg", "value": us(t_upb), "unit": "us",
         "what": "the same bytes through the protobuf runtime (upb: Class(**row).SerializeToString())",
         "baseline": "logs.orjson_encode.us_per_msg"},
        {"name": "logs.struct_encode.us_per_msg", "value": us(t_struct), "unit": "us",
         "what": f"struct.pack of its 20 values, no names (the floor; {sizes['struct']} B)",
         "baseline": "logs.orjson_encode.us_per_msg"},
        {"name": "logs.mcap_writer.us_per_msg", "value": us(t_raw), "unit": "us",
         "what": "json + mcap's public Writer.add_message, zstd chunks, no Recorder (baseline)",
         "baseline": "logs.json_encode.us_per_msg"},
        {"name": "logs.recorder.us_per_msg", "value": us(t_rec), "unit": "us",
         "what": "Recorder.write of a 20-float message, protobuf, zstd, 64 KiB chunks flushed to disk",
         "baseline": "logs.mcap_writer.us_per_msg"},
        {"name": "logs.recorder_json.us_per_msg", "value": us(t_rec_json), "unit": "us",
         "what": "Recorder.write of that message with encoding='json' (the earlier format)",
         "baseline": "logs.recorder.us_per_msg"},
        {"name": "logs.recorder.msgs_per_s", "value": MESSAGES / t_rec, "unit": "msg/s",
         "what": "Recorder.write throughput, 20-float protobuf messages, zstd"},
        {"name": "logs.recorder_uncompressed.us_per_msg", "value": us(t_rec_none), "unit": "us",
         "what": "Recorder.write with compression='none'", "baseline": "logs.recorder.us_per_msg"},
        {"name": "logs.read_back.msgs_per_s", "value": MESSAGES / t_read, "unit": "msg/s",
         "what": "load_run + table() of 20-float protobuf messages (CRC, decode, numpy columns)"},
        {"name": "logs.read_back.us_per_msg", "value": us(t_read), "unit": "us",
         "what": "read-back cost per 20-float protobuf message", "baseline": "logs.recorder.us_per_msg"},
        {"name": "logs.read_back_json.us_per_msg", "value": us(t_read_json), "unit": "us",
         "what": "read-back cost per 20-float JSON message", "baseline": "logs.read_back.us_per_msg"},
        *step_figs,
        *row_figs,
        {"name": "logs.metrics_120s_run.s", "value": t_metrics, "unit": "s",
         "what": f"load_run + compute_metrics of a 120 s, 100 Hz run ({total_messages} messages, all topics)"},
        {"name": "logs.report_120s_run.s", "value": t_report, "unit": "s",
         "what": "write_report of that run: load, metrics, 5 PNG plots, HTML (includes importing matplotlib)"},
    ]


if __name__ == "__main__":
    for fig in run():
        print(f"{fig['name']:40s} {fig['value']:12.4g} {fig['unit']:6s} {fig['what']}")
