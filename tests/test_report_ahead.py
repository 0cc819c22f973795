"""The report writer started ahead (hil/report_ahead.py, logs/report_worker.py): the same report as in-process."""
import os
import signal

import pytest

from hil.report_ahead import ReportAhead
from logs.reader import LogError
from logs.report import write_report
from logs.synthetic import write_synthetic_run


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("ahead") / "run.mcap"
    write_synthetic_run(path)
    return path


def test_the_worker_writes_the_report_the_process_itself_would(log, tmp_path):
    ahead = ReportAhead()
    ahead.start(None)
    assert ahead._proc is not None
    ahead.write([log], tmp_path / "worker")
    write_report([log], tmp_path / "here")
    for name in ("metrics.json", "report.html"):
        assert (tmp_path / "worker" / name).read_bytes() == (tmp_path / "here" / name).read_bytes()


def test_an_unreadable_log_is_the_same_log_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError) as here:
        write_report([bad], tmp_path / "here")
    ahead = ReportAhead()
    ahead.start(None)
    with pytest.raises(LogError) as worker:
        ahead.write([bad], tmp_path / "worker")
    assert str(worker.value) == str(here.value)


def test_a_worker_that_died_leaves_the_report_to_this_process(log, tmp_path):
    ahead = ReportAhead()
    ahead.start(None)
    os.kill(ahead._proc.pid, signal.SIGKILL)
    ahead._proc.wait()
    ahead.write([log], tmp_path / "fallback")
    write_report([log], tmp_path / "here")
    assert (tmp_path / "fallback" / "metrics.json").read_bytes() == (tmp_path / "here" / "metrics.json").read_bytes()


def test_a_run_that_wants_no_report_ends_the_worker(tmp_path):
    ahead = ReportAhead()
    ahead.start(None)
    proc = ahead._proc
    ahead.close()
    assert proc.returncode == 0 and not list(tmp_path.iterdir())


def test_figures_drawn_by_forked_processes_are_the_same_bytes(log, tmp_path):
    write_report([log], tmp_path / "one", jobs=1)
    write_report([log], tmp_path / "three", jobs=3)
    assert (tmp_path / "three" / "report.html").read_bytes() == (tmp_path / "one" / "report.html").read_bytes()


def test_a_forked_drawer_that_fails_leaves_its_figures_to_the_parent(log, tmp_path, monkeypatch):
    from logs import report

    parent = os.getpid()
    real = report._plot_error

    def fails_in_a_child(data):
        if os.getpid() != parent:
            raise RuntimeError("a child's figure failed")
        return real(data)

    write_report([log], tmp_path / "one", jobs=1)
    monkeypatch.setattr(report, "_plot_error", fails_in_a_child)  # the second figure: a child's share
    write_report([log], tmp_path / "two", jobs=2)
    assert (tmp_path / "two" / "report.html").read_bytes() == (tmp_path / "one" / "report.html").read_bytes()
