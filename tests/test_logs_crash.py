"""A recording whose writer dies: SIGKILL mid-run, and files cut at any byte."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.records import Message
from mcap.stream_reader import StreamReader

from logs.reader import LogError, load_run
from logs.recorder import Recorder

REPO = Path(__file__).resolve().parents[1]

# The child records /plant/state-like messages whose field k is the message
# number, and reports on stdout how many messages are durable (in flushed
# chunks). In "idle" mode it stops writing after `limit` messages with a
# chunk in progress and waits to be killed; in "busy" mode it writes until
# killed. With "background" the chunks go through the writer thread (real-time runs):
# when idle it reports ready once that thread has written every chunk handed to it, by
# itself (the promise: a chunk handed over is written at once, not held to the end).
CHILD = r"""
import sys, time
from logs.recorder import Recorder
path, mode, limit, background = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "background"
rec = Recorder(path, chunk_size=2048, metadata={"scenario": {"toml": "a = 1", "path": "a.toml"}},
               background=background)
durable = -1
k = 0
deadline = time.monotonic() + 60
while time.monotonic() < deadline:
    rec.write("/plant/state", k * 0.01, {"t": k * 0.01, "k": k, "x": 0.5 * k, "y": -0.25 * k})
    k += 1
    if rec.durable_count != durable:
        durable = rec.durable_count
        print("durable", durable, flush=True)
    if mode == "idle" and k == limit:
        while rec.durable_count < rec._writer.handed_messages and time.monotonic() < deadline:
            time.sleep(0.001)
        print("ready", rec.durable_count, k, flush=True)
        time.sleep(60)
"""


def _spawn(path: Path, mode: str, limit: int, writer: str = "direct") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CHILD, str(path), mode, str(limit), writer], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)


def _kill(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL


def _mcap_stream_count(path: Path) -> int:
    """Messages mcap's own stream reader yields before the file ends (no footer)."""
    n = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                n += isinstance(record, Message)
        except EndOfFile:
            pass
    return n


@pytest.mark.parametrize("writer", ["direct", "background"])
def test_sigkill_while_idle_keeps_exactly_the_flushed_chunks(tmp_path, writer):
    path = tmp_path / "killed.mcap"
    proc = _spawn(path, "idle", 1000, writer)
    durable = written = None
    for line in proc.stdout:
        if line.startswith("ready"):
            _, durable, written = line.split()
            durable, written = int(durable), int(written)
            break
    assert durable is not None, "child never got ready"
    _kill(proc)
    assert 0 < durable < written  # a chunk was in progress: it is lost, the rest is not
    run = load_run(path)
    assert run.partial
    table = run.table("/plant/state")
    assert table["k"].tolist() == list(range(durable))
    assert np.array_equal(table["x"], 0.5 * np.arange(durable))
    assert np.allclose(table["log_time"], 0.01 * np.arange(durable), rtol=0, atol=1e-9)
    assert run.metadata["scenario"] == {"toml": "a = 1", "path": "a.toml"}
    # mcap's own stream reader reads the footerless file too, to the same message.
    assert _mcap_stream_count(path) == durable


@pytest.mark.parametrize("writer", ["direct", "background"])
def test_sigkill_while_writing_keeps_at_least_the_flushed_chunks(tmp_path, writer):
    path = tmp_path / "killed.mcap"
    proc = _spawn(path, "busy", 0, writer)
    last = 0
    for line in proc.stdout:
        last = int(line.split()[1])
        if last >= 3000:
            break
    _kill(proc)
    run = load_run(path)
    assert run.partial
    k = run.table("/plant/state")["k"]
    assert k.size >= last
    assert k.tolist() == list(range(k.size))  # a prefix: nothing torn, nothing out of order


def _complete_file(path: Path, messages: int = 400) -> None:
    with Recorder(path, chunk_size=600, compression="none",
                  metadata={"scenario": {"toml": "a = 1", "path": "a.toml"}}) as rec:
        for k in range(messages):
            rec.write("/x", k * 0.01, {"k": k, "v": 1.5 * k})


def test_a_file_cut_at_any_byte_reads_as_a_prefix_or_a_clear_error(tmp_path):
    whole = tmp_path / "whole.mcap"
    _complete_file(whole)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    offsets = sorted(set(range(0, len(data), 53)) | set(range(len(data) - 300, len(data))))
    previous = 0
    for size in offsets:
        cut.write_bytes(data[:size])
        try:
            run = load_run(cut)
        except LogError as exc:
            assert str(cut) in str(exc)
            assert previous == 0, f"error at {size} bytes after a readable shorter cut: {exc}"
            continue
        # Only the closing magic missing (footer intact) still counts as complete.
        assert run.partial == (size < len(data) - 8)
        k = run.table("/x")["k"].tolist()
        assert k == list(range(len(k)))
        assert len(k) >= previous  # a longer cut never loses messages
        previous = len(k)
    assert previous == 400  # cut inside the summary: every message is still there
    full = load_run(whole)
    assert not full.partial and full.counts() == {"/x": 400}


def test_cut_inside_the_header_or_before_any_chunk_is_truncated_beyond_use(tmp_path):
    whole = tmp_path / "whole.mcap"
    _complete_file(whole)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    for size in (3, 8, 20, 200):
        cut.write_bytes(data[:size])
        with pytest.raises(LogError, match="truncated"):
            load_run(cut)
