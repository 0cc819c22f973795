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


def test_a_pinned_lockstep_run_hands_its_report_to_the_worker_on_another_cpu(tmp_path, monkeypatch):
    from hil import report_ahead
    from hil.runner import run_scenario
    from tests.test_hil_stack import circle

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: no worker is started")
    seen = {}
    real = report_ahead.ReportAhead.write

    def spy(self, runs, out):
        proc = self._proc
        seen["alive"] = proc is not None and proc.poll() is None
        seen["cpus"] = os.sched_getaffinity(proc.pid) if seen["alive"] else None
        return real(self, runs, out)

    monkeypatch.setattr(report_ahead.ReportAhead, "write", spy)
    r = run_scenario(circle(1.0), out_dir=tmp_path / "run", report=True, cpu="auto")
    assert r.ok, r.error
    assert seen["alive"]  # started ahead, still waiting for the log
    assert (tmp_path / "run" / "report.html").is_file()
    cpu = int(load_meta(r.mcap_path)["cpu_affinity"])
    assert cpu not in seen["cpus"]  # not on the run's CPU


def load_meta(path):
    from logs.reader import load_run

    return load_run(path).metadata["run"]


def test_a_wedged_worker_is_ended_and_the_report_written_here(log, tmp_path, monkeypatch):
    from hil import report_ahead

    monkeypatch.setattr(report_ahead, "REPLY_TIMEOUT_S", 1.0)
    ahead = ReportAhead()
    ahead.start(None)
    proc = ahead._proc
    os.kill(proc.pid, signal.SIGSTOP)  # alive, but never answers
    ahead.write([log], tmp_path / "here")
    assert proc.poll() is not None  # ended
    write_report([log], tmp_path / "ref")
    assert (tmp_path / "here" / "metrics.json").read_bytes() == (tmp_path / "ref" / "metrics.json").read_bytes()
