"""A sweep's orchestration: plan the samples, run what the ledger lacks on a pool, write the table.

The file format and the folder's layout are described in hil/sweep.py (the command line).
"""
from __future__ import annotations

import json
from concurrent.futures import BrokenExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .ledger import KeptLogs, Ledger, current_rows, json_default
from .pool import make_pool
from .progress import Progress
from .sampling import Sample, make_samples
from .spec import SweepSpec
from .table import columns, table_rows, write_table
from .worker import run_task

_ROW_KEYS = ("status", "error", "exit_reason", "started", "pid", "host", "finished", "wall_s")


def _row(rec: Mapping[str, Any]) -> dict[str, Any]:
    """A sweep's ledger line of one record."""
    return {"id": rec["key"]["id"], "controller": rec["key"]["controller"], **{k: rec.get(k) for k in _ROW_KEYS},
            "metrics": rec.get("metrics") or {}}


def _task(t: Mapping[str, Any]) -> dict[str, Any]:
    return {"key": {"id": t["id"], "controller": t["controller"]}, "scenario": t["scenario_text"],
            "path": t["scenario_path"], "controller": t["controller"], "out_dir": t["out_dir"], "in_process": True,
            "measure": "hil.experiments.table:measure", "measure_args": {"transient_s": t["transient_s"]}}


def run_sample(task: Mapping[str, Any]) -> dict[str, Any]:
    """Run one sample with one controller; never raises for a failing run (status "failed").

    task: id, controller, scenario_path, scenario_text, out_dir, transient_s.
    The scenario is parsed from its text exactly as ``load_scenario`` reads the
    file, then ``with_overrides(controller=...)`` as ``ddmr-hil run --controller``.
    """
    return _row(run_task(_task(task)))


# -- the sweep --------------------------------------------------------------------------------------

@dataclass
class SweepOutcome:
    out_dir: Path
    total: int  # runs of the sweep: samples x controllers
    rows: list[dict]  # the table, one per finished run
    executed: int  # runs done by this call
    interrupted: bool = False
    table_path: Path | None = None
    parquet_path: Path | None = None
    report_path: Path | None = None
    stale: int = 0  # ledger lines of an earlier definition, ignored
    error: str | None = None  # why the sweep stopped early, other than Ctrl-C

    @property
    def done(self) -> int:
        return len(self.rows)

    @property
    def failed(self) -> int:
        return sum(1 for r in self.rows if r["status"] != "ok")

    @property
    def complete(self) -> bool:
        return self.done == self.total



def _plan(out_dir: Path, spec: SweepSpec, samples: list[Sample]) -> None:
    (out_dir / "samples").mkdir(parents=True, exist_ok=True)
    for s in samples:
        p = out_dir / "samples" / s.id / "scenario.toml"
        if not (p.exists() and p.read_text() == s.text):
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_suffix(".toml.tmp")
            tmp.write_text(s.text)
            tmp.replace(p)
    manifest = spec.describe()
    manifest["out_dir"] = str(out_dir)
    manifest["sample_ids"] = [s.id for s in samples]
    manifest["total_runs"] = len(samples) * len(spec.controllers)
    (out_dir / "sweep.json").write_text(json.dumps(manifest, indent=2, default=json_default) + "\n")


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, workers: int | None = None, dask: Any = None,
              keep_logs: bool = False, limit: int | None = None, retry_failed: bool = False,
              progress: bool = False, report: bool = True) -> SweepOutcome:
    """Run every (sample, controller) not yet in DIR's ledger; write the table and the report.

    workers: local worker processes (default: CPU count, at most the runs to
    do); 0 runs in this process. dask: a scheduler address or a
    distributed.Client (then workers is ignored). limit: do at most this many
    runs in this call (the rest on the next). retry_failed: run again the
    runs recorded as failed.
    """
    out = Path(out_dir)
    samples = make_samples(spec)
    _plan(out, spec, samples)
    by_id = {s.id: s for s in samples}
    ledger = Ledger(out / "ledger.jsonl")
    current, stale = current_rows(ledger.read(), by_id, spec)
    logs = KeptLogs(out, spec, keep_logs)
    for row in current.values():
        logs.add(row)
    todo = [(s.id, c) for s in samples for c in spec.controllers
            if (s.id, c) not in current or (retry_failed and current[(s.id, c)]["status"] != "ok")]
    if limit is not None:
        todo = todo[:max(0, limit)]
    total = len(samples) * len(spec.controllers)
    tasks = [{"id": sid, "controller": c, "scenario_path": str(out / "samples" / sid / "scenario.toml"),
              "scenario_text": by_id[sid].text, "out_dir": str(out / "samples" / sid / c),
              "transient_s": spec.transient_s} for sid, c in todo]

    backend = make_pool(workers=workers, dask=dask, tasks=len(tasks), prefix="ddmr-sweep")
    shared = [_task(t) for t in tasks]
    todo_keys = set(todo)
    kept = {k: r for k, r in current.items() if k not in todo_keys}
    display = Progress(f"sweep {spec.name}", total, done=len(kept),
                       failed=sum(1 for r in kept.values() if r["status"] != "ok"), enabled=progress)
    executed = 0
    interrupted = False
    worker_error: str | None = None

    def record(result: dict) -> None:
        nonlocal executed, interrupted
        if result["status"] == "interrupted":
            interrupted = True
            return
        row = {**result, "sha256": by_id[result["id"]].sha256, "transient_s": spec.transient_s,
               "inputs": dict(by_id[result["id"]].inputs)}
        ledger.append(row)
        current[(row["id"], row["controller"])] = row
        executed += 1
        logs.add(row)
        display.advance(row["status"] != "ok")

    if tasks:
        display.start(len(tasks), f"sweep {spec.name}: {len(tasks)} runs to do on {backend.label} "
                                  f"({display.done} of {total} already done)")
        try:
            for _, result in backend.results(shared):
                record(_row(result))
                if interrupted:
                    break
        except BrokenExecutor as e:
            # a worker died outside any run's own error handling (killed, out of memory, a crash in C)
            worker_error = f"a worker process died ({type(e).__name__}: {e}); the finished runs are recorded"
        except KeyboardInterrupt:
            interrupted = True
            display.note("interrupted: finishing the runs under way (Ctrl-C again to stop them)")
            try:
                for _, result in backend.drain():
                    record(_row(result))
            except KeyboardInterrupt:
                pass
        finally:
            display.stop()
            try:
                backend.close()
            except KeyboardInterrupt:
                pass
    # the ledger is the truth: a Ctrl-C may have landed between its write and the lines above
    current, stale = current_rows(ledger.read(), by_id, spec)
    logs = KeptLogs(out, spec, keep_logs)
    for row in current.values():
        logs.add(row)
    rows = table_rows(out, spec, samples, current, logs)
    outcome = SweepOutcome(out, total, rows, executed, interrupted, stale=stale, error=worker_error)
    outcome.table_path, outcome.parquet_path = write_table(rows, out, columns(spec, rows))
    if report and rows:
        from logs.sweep_report import write_sweep_report

        outcome.report_path = write_sweep_report(outcome.table_path, out / "report.html",
                                                 manifest=out / "sweep.json")
    return outcome


