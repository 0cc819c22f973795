"""The controller process spawned before the runner (hil/controller_launch.py): taken over, or ended."""
import os

import pytest

from hil.controller_launch import EarlyController
from hil.outdir import OutDirError, lock_out_dir
from hil.runner import run_scenario
from logs.reader import load_run
from tests.test_hil_stack import circle


def test_a_run_takes_over_the_early_controller_and_its_folder(tmp_path):
    sc = circle(0.5)
    early = EarlyController(sc, tmp_path / "run", None)
    pid = early.proc.pid
    with pytest.raises(OutDirError):
        lock_out_dir(tmp_path / "run")  # locked from the spawn on
    r = run_scenario(sc, out_dir=tmp_path / "run", early=early)
    assert r.ok, r.error
    assert early.proc is None and early.bus is None and early.lock is None  # all the run's now
    run = load_run(r.mcap_path)
    assert len(run.table("/can/TorqueCommand")["log_time"]) == 50  # the early process answered every step
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # ended with the run
    lock_out_dir(tmp_path / "run").release()  # and the folder free again


def test_an_early_controller_not_taken_over_is_ended_and_its_folder_freed(tmp_path):
    early = EarlyController(circle(0.5), tmp_path / "run", None)
    proc = early.proc
    early.close()
    assert proc.poll() is not None
    lock_out_dir(tmp_path / "run").release()


def test_an_early_controller_for_another_run_is_refused(tmp_path):
    sc = circle(0.5)
    early = EarlyController(sc, tmp_path / "run", None)
    try:
        with pytest.raises(ValueError, match="early="):
            run_scenario(sc, out_dir=tmp_path / "elsewhere", early=early)
        with pytest.raises(ValueError, match="early="):
            run_scenario(sc, out_dir=tmp_path / "run", early=early, in_process=True)
    finally:
        early.close()
