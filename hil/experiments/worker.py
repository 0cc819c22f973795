"""The one worker: run a scenario, measure it, return its record (hil.experiments.record).

A task is a plain dict::

    key          the caller's identifiers (copied into the record)
    scenario     the scenario as TOML text, or as parsed data (a dict)
    path         the file name its errors name
    controller   optional: run it with this controller (Scenario.with_overrides,
                 as ``ddmr-hil run --controller``)
    out_dir      where the run writes run.mcap
    in_process   the in-process fast path (True) or the full stack (False)
    measure      "module:function" called as f(mcap_path, **measure_args) -> metrics
    measure_args keyword arguments of the measure
    drop_log     delete out_dir after measuring (the log is not kept)

The worker never raises for a failing run: the failure is its record.
"""
from __future__ import annotations

import importlib
import shutil
import tomllib
from typing import Any, Callable, Mapping

from .record import finish, new_record

__all__ = ["measure_function", "run_task"]


def measure_function(name: str) -> Callable[..., Any]:
    module, _, func = name.partition(":")
    return getattr(importlib.import_module(module), func)


def _scenario(task: Mapping[str, Any]):
    from hil.scenario import parse_scenario

    src = task["scenario"]
    if isinstance(src, str):
        sc = parse_scenario(tomllib.loads(src), path=task["path"], text=src)
    else:
        import tomli_w

        sc = parse_scenario(src, path=task["path"], text=tomli_w.dumps(src))
    if task.get("controller"):
        sc = sc.with_overrides(controller=task["controller"])
    return sc


def run_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """Run one task; the record says how it went (never raises for a failing run)."""
    from hil.runner import run_scenario

    rec = new_record(task)
    try:
        sc = _scenario(task)
        res = run_scenario(sc, out_dir=task["out_dir"], in_process=task.get("in_process", True), gcs="none",
                           record=True, report=False)
        rec["exit_reason"] = res.exit_reason
        rec["run_wall_s"] = res.wall_time
        rec["mcap"] = str(res.mcap_path) if res.mcap_path else None
        if res.exit_reason == "interrupted":
            rec["status"] = "interrupted"
        elif not res.ok:
            rec["status"], rec["error"] = "failed", res.error
        elif res.mcap_path is None:
            rec["status"], rec["error"] = "failed", "no recording"
        else:
            rec["metrics"] = measure_function(task["measure"])(res.mcap_path, **dict(task.get("measure_args", {})))
        if task.get("drop_log") and res.mcap_path is not None:
            shutil.rmtree(task["out_dir"], ignore_errors=True)
            rec["mcap"] = None
    except Exception as e:  # any failure of one run is its record, not the caller's end
        rec["status"], rec["error"] = "failed", f"{type(e).__name__}: {e}"
    return finish(rec)
