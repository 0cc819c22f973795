"""ddmr-hil export (issue 15 part 4): a run's CAN frames through python-can's
writers, read back with python-can's reader equal to /can/raw; the decoded
time series as CSV and Parquet for pandas users."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from logs import export
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]
# writer resolution of the timestamps: asc/log 1 us, trc 0.1 us (ms with 4 decimals), blf 1 ns, csv repr
RESOLUTION = {".asc": 1e-6, ".log": 1e-6, ".trc": 1e-6, ".blf": 1e-8, ".csv": 1e-12}


def _cli(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)}, **kwargs)


@pytest.fixture(scope="module")
def run_path(tmp_path_factory):
    out = tmp_path_factory.mktemp("export-run")
    res = _cli("run", "scenarios/circle.toml", "--duration", "1", "--in-process", "--gcs", "none", "--no-report",
               "--out", str(out))
    assert res.returncode == 0, res.stderr
    return out / "run.mcap"


@pytest.mark.parametrize("suffix", sorted(RESOLUTION))
def test_can_export_reads_back_with_python_can_equal_to_can_raw(run_path, tmp_path, suffix):
    out = tmp_path / f"capture{suffix}"
    res = _cli("export", str(run_path), "-o", str(out))
    assert res.returncode == 0, res.stderr
    raw = load_run(run_path).table("/can/raw")
    assert res.stdout.strip() == f"wrote {out}: {len(raw['t'])} CAN frames"
    back = list(can.LogReader(out))
    assert len(back) == len(raw["t"]) == 300
    assert [m.arbitration_id for m in back] == raw["arbitration_id"].tolist()
    assert [bytes(m.data).hex() for m in back] == raw["data"].tolist()
    assert [m.is_extended_id for m in back] == raw["is_extended"].tolist()
    assert [m.dlc for m in back] == raw["dlc"].tolist()
    stamps = np.array([m.timestamp for m in back])
    if suffix in (".blf", ".trc"):  # absolute: the start time in the header (sim time 0) comes back too
        stamps = stamps - stamps[0] + raw["t"][0]
    np.testing.assert_allclose(stamps, raw["t"], rtol=0, atol=RESOLUTION[suffix])
    if suffix in (".asc", ".blf", ".log", ".trc"):  # the formats that keep the direction
        assert [m.is_rx for m in back] == (raw["direction"] == "rx").tolist()


def test_series_csv_is_the_decoded_topics_on_one_time_axis(run_path, tmp_path):
    out = tmp_path / "series.csv"
    res = _cli("export", str(run_path), "-o", str(out), "--topics", "/plant/state,/can/TorqueCommand")
    assert res.returncode == 0, res.stderr
    run = load_run(run_path)
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    st, tc = run.table("/plant/state"), run.table("/can/TorqueCommand")
    assert len(rows) == len(st["t"]) == len(tc["t"]) == 100
    assert [float(r["/plant/state.x"]) for r in rows] == st["x"].tolist()  # every digit kept
    assert [float(r["/can/TorqueCommand.tau_L"]) for r in rows] == tc["tau_L"].tolist()
    assert [float(r["time"]) for r in rows] == st["log_time"].tolist()


def test_series_parquet_round_trips_through_pyarrow(run_path, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "series.parquet"
    run = load_run(run_path)
    n = export.export_series(run, out, ["/plant/state", "/controller/state", "/reference"])
    table = pq.read_table(out)
    assert table.num_rows == n == 100
    np.testing.assert_array_equal(table.column("/plant/state.psi").to_numpy(), run.table("/plant/state")["psi"])
    np.testing.assert_array_equal(table.column("/controller/state.tau_R").to_numpy(),
                                  run.table("/controller/state")["tau_R"])
    assert table.schema.metadata[b"ddmr_hil.topics"] == b"/plant/state,/controller/state,/reference"


def test_parquet_without_pyarrow_says_so_in_one_line(run_path, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow now raises ImportError
    with pytest.raises(export.ExportError, match=r"Parquet needs pyarrow.*pip install pyarrow") as exc:
        export.export_series(load_run(run_path), tmp_path / "s.parquet")
    assert "\n" not in str(exc.value)
    assert not (tmp_path / "s.parquet").exists()


def test_topics_of_different_rates_pair_by_log_time(tmp_path):
    from logs.recorder import Recorder

    path = tmp_path / "r.mcap"
    with Recorder(path) as rec:
        for k in range(4):
            rec.write("/fast", k * 0.5, {"t": k * 0.5, "a": float(k)})
        rec.write("/slow", 0.0, {"t": 0.0, "b": "start"})
        rec.write("/slow", 1.0, {"t": 1.0, "b": "mid"})
    cols = export._columns(load_run(path, check_version=False), ["/fast", "/slow"])
    assert cols["time"].tolist() == [0.0, 0.5, 1.0, 1.5]
    assert cols["/fast.a"].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert cols["/slow.b"].tolist() == ["start", None, "mid", None]


@pytest.mark.parametrize("args, words", [
    (["-o", "capture.xyz"], ("capture.xyz", "no .xyz files", ".blf")),
    (["-o", "s.json", "--topics", "/plant/state"], ("s.json", ".csv or .parquet")),
    (["-o", "s.csv", "--topics", "/no/such"], ("/no/such",)),
    (["-o", "s.csv", "--topics", "/can/raw"], ("/can/raw", "not a time series")),
])
def test_bad_exports_name_what_is_wrong(run_path, tmp_path, args, words):
    res = subprocess.run([sys.executable, "-m", "hil.cli", "export", str(run_path), *args], capture_output=True,
                         text=True, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert res.returncode == 2, res.stderr
    for w in words:
        assert w in res.stderr, res.stderr
