"""Reading a long run's log for metrics and a report: bounded memory, the same numbers.

table() decodes a topic from the file in batches into the fields asked for
(logs/reader.py); the plain path (batched=False) decodes it whole, as the
reader always did. Both must give the same columns and the same metrics, to
the last bit, on a real log of the full stack. Peak memory is measured in
`make bench` (bench/bench_report_memory.py), not asserted here.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import logs.reader as reader
from logs.metrics import USED_FIELDS, compute_metrics
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def real_log(tmp_path_factory):
    """A real run over the full stack, with faults so that events, CRC failures and gaps are in it."""
    import tomllib

    from hil.runner import run_scenario
    from hil.scenario import parse_scenario

    data = tomllib.loads((REPO / "scenarios" / "circle.toml").read_text())
    data["run"]["duration"] = 12.0
    data["faults"] = {"seed": 3, "frames": [{"frames": ["TorqueCommand"], "corrupt": 0.05, "drop": 0.02}]}
    data["events"] = [{"t": 6.0, "set": {"scale_friction": 1.5}}]
    sc = parse_scenario(data, path="memory.toml")
    res = run_scenario(sc, out_dir=tmp_path_factory.mktemp("memory") / "run", gcs=None)
    assert res.ok, res.error
    return res.mcap_path


def _same(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for name in a:
        x, y = a[name], b[name]
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if x.dtype == object:
            assert list(x) == list(y), name
        else:
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


def test_batched_tables_equal_the_whole_topic_decoded_at_once(real_log, monkeypatch):
    monkeypatch.setattr(reader, "BATCH_ROWS", 97)  # many batches, a ragged last one
    run = load_run(real_log)
    for topic in run.topics:
        _same(run.table(topic), load_run(real_log).table(topic, batched=False))
        fields = USED_FIELDS.get(topic)
        if fields:
            got = load_run(real_log).table(topic, fields)
            want = {n: c for n, c in load_run(real_log).table(topic, batched=False).items() if n in got}
            _same(got, want)
            assert all(reader._wanted(n, fields) or n == "log_time" for n in got)


def test_metrics_from_batched_selected_fields_equal_the_in_memory_ones_to_the_last_bit(real_log, monkeypatch):
    new = compute_metrics(load_run(real_log))
    plain = load_run(real_log)
    whole = plain.table
    monkeypatch.setattr(plain, "table", lambda topic, fields=None, **kw: whole(topic, batched=False))
    old = compute_metrics(plain)
    assert json.dumps(new, sort_keys=True) == json.dumps(old, sort_keys=True)  # repr of every float: bit for bit
    assert new["bus"]["crc_failures"] > 0 and new["events"]


def test_a_topic_whose_rows_batches_cannot_merge_falls_back_to_the_exact_plain_path(tmp_path, monkeypatch):
    from mcap.writer import Writer

    monkeypatch.setattr(reader, "BATCH_ROWS", 4)
    p = tmp_path / "ragged.mcap"
    with open(p, "wb") as f:  # schemaless, as another tool may write: every type is inferred
        w = Writer(f)
        w.start()
        cid = w.register_channel("/odd", "json", 0)
        for k in range(10):  # a number field that is null in one batch only, and a field that starts late
            msg = {"t": k * 0.1, "n": k if k != 6 else None, "flag": k % 2 == 0}
            if k >= 7:
                msg["late"] = "yes"
            w.add_message(cid, round(k * 1e8), json.dumps(msg).encode(), round(k * 1e8))
        w.finish()
    run = load_run(p, check_version=False)
    _same(run.table("/odd"), load_run(p, check_version=False).table("/odd", batched=False))
    assert math.isnan(run.table("/odd")["n"][6]) and list(run.table("/odd")["late"][-3:]) == ["yes"] * 3
    assert run.table("/odd")["flag"].dtype == bool
