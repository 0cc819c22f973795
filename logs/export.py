"""Export a run for the tools users already have (``ddmr-hil export``).

CAN frames. ``export_can(run, "capture.blf")`` writes every frame of
``/can/raw`` (each frame once, as the bus carried it) through python-can's
own writer for the file's suffix (``can.Logger``: .asc, .blf, .csv, .log,
.trc, .mf4 when asammdf is installed, ...), offline at file speed. The
timestamp of a frame is its sim time (s from the run's start, the run's own
clock: lockstep runs have no other); ``is_rx`` is True for the frames the sim
side received (the controller's). Read it back with ``can.LogReader``.

Time series. ``export_series(run, "series.parquet", topics)`` writes the
decoded topics (default /plant/state and /controller/state) as one table:
a ``time`` column (log time, s) and one column per field named
``TOPIC.FIELD`` (``/plant/state.x``). Rows of several topics at one log time
pair up in their order (the k-th row of each); a topic without a k-th row
there leaves its columns empty. CSV needs nothing more; Parquet needs
pyarrow (``pip install pyarrow``), imported only when Parquet is asked for.

``.csv`` is both: with ``topics`` it is the time series, without it the CAN
frames in python-can's CSV format.
"""
from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .reader import LogError, Run
from .topics import CAN_RAW, CONTROLLER_STATE, LOG_TIME_COLUMN, PLANT_STATE

__all__ = ["ExportError", "DEFAULT_SERIES_TOPICS", "SERIES_SUFFIXES", "can_suffixes", "export_can",
           "export_series"]

DEFAULT_SERIES_TOPICS = (PLANT_STATE, CONTROLLER_STATE)
SERIES_SUFFIXES = (".csv", ".parquet")


class ExportError(LogError):
    """An export that cannot be done as asked (suffix, topic, missing pyarrow); names the file."""


def can_suffixes() -> list[str]:
    """The file suffixes python-can can write here."""
    from can.io.logger import MESSAGE_WRITERS

    return sorted(MESSAGE_WRITERS)


def export_can(run: Run, out: str | Path) -> int:
    """Every frame of /can/raw into ``out`` through python-can's writer; returns the count."""
    import can

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in can_suffixes():
        raise ExportError(f"{out}: python-can writes no {suffix or 'suffix-less'} files; "
                          f"CAN frames go to one of {', '.join(can_suffixes())}")
    run.require(CAN_RAW)
    raw = run.table(CAN_RAW)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with can.Logger(out) as writer:
        for t, fid, ext, fd, dlc, data, direction in zip(raw["t"], raw["arbitration_id"], raw["is_extended"],
                                                        raw["is_fd"], raw["dlc"], raw["data"], raw["direction"]):
            payload = bytes.fromhex(data)
            writer.on_message_received(can.Message(
                timestamp=float(t), arbitration_id=int(fid), is_extended_id=bool(ext), is_fd=bool(fd),
                dlc=int(dlc), data=payload, is_rx=direction == "rx", check=True))
            n += 1
    return n


def _columns(run: Run, topics: Sequence[str]) -> dict[str, np.ndarray]:
    """The wide table: time, then TOPIC.FIELD columns, rows paired by (log time, rank)."""
    run.require(*topics)
    tables = {topic: run.table(topic) for topic in topics}
    keyed: dict[str, dict[tuple[int, int], int]] = {}
    keys: set[tuple[int, int]] = set()
    for topic, table in tables.items():
        ns = np.round(table[LOG_TIME_COLUMN] * 1e9).astype(np.int64)
        seen: dict[int, int] = {}
        index = {}
        for i, key_ns in enumerate(ns.tolist()):
            rank = seen.get(key_ns, 0)
            seen[key_ns] = rank + 1
            index[(key_ns, rank)] = i
        keyed[topic] = index
        keys.update(index)
    order = sorted(keys)
    columns: dict[str, np.ndarray] = {"time": np.array([k[0] / 1e9 for k in order])}
    for topic, table in tables.items():
        rows = [keyed[topic].get(k) for k in order]
        present = np.array([r is not None for r in rows])
        take = np.array([r if r is not None else 0 for r in rows], dtype=np.int64)
        for field, values in table.items():
            if field == LOG_TIME_COLUMN:
                continue
            col = values[take] if len(values) else np.empty(len(order), dtype=values.dtype)
            if not present.all():
                if col.dtype.kind in "fc":
                    col = col.astype(float)
                    col[~present] = np.nan
                else:
                    col = col.astype(object)
                    col[~present] = None
            columns[f"{topic}.{field}"] = col
    return columns


def export_series(run: Run, out: str | Path, topics: Sequence[str] | None = None) -> int:
    """The decoded topics as one table in ``out`` (.csv or .parquet); returns the row count."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in SERIES_SUFFIXES:
        raise ExportError(f"{out}: a time series goes to .csv or .parquet, not {suffix or 'no suffix'}")
    topics = list(topics or DEFAULT_SERIES_TOPICS)
    if CAN_RAW in topics:
        raise ExportError(f"{out}: {CAN_RAW} is not a time series; export the CAN frames to a capture file "
                          f"({', '.join(can_suffixes())}) without --topics")
    if suffix == ".parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ExportError(f"{out}: Parquet needs pyarrow, which is not installed: pip install pyarrow "
                              "(or export to .csv)") from None
    columns = _columns(run, topics)
    n = len(columns["time"])
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".parquet":
        table = pa.table({name: _arrow_values(col) for name, col in columns.items()})
        table = table.replace_schema_metadata({"ddmr_hil.run": str(run.path), "ddmr_hil.topics": ",".join(topics)})
        pq.write_table(table, out)
        return n
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for row in zip(*(col.tolist() for col in columns.values())):
            w.writerow(["" if v is None or (isinstance(v, float) and math.isnan(v)) else
                        (repr(v) if isinstance(v, float) else v) for v in row])
    return n


def _arrow_values(col: np.ndarray):
    if col.dtype == object:
        return [None if v is None or (isinstance(v, float) and math.isnan(v)) else v for v in col.tolist()]
    return col
