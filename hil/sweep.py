"""``ddmr-hil sweep``: robustness sweeps, Monte Carlo over uncertain robots.

A sweep file (TOML) names a base scenario, the controllers to compare, and
the scenario keys to vary::

    [sweep]
    name = "mass-friction"                  # [the file's stem]
    scenario = "../scenarios/circle.toml"   # base scenario, relative to this file
    controllers = ["fo-sta-ac", "smc-ac"]   # [the base scenario's controller]
    samples = 16                            # random draws (per grid cell)
    seed = 1                                # [0]
    rank_by = "position_rmse_ss_m"          # worst cases are the largest [position_rmse_m]
    keep_worst = 3                          # MCAPs kept per controller [3]
    transient_s = 10.0                      # left out of the _ss figures [10.0]

    [fixed]                                 # set in every sample
    "run.duration" = 30.0

    [vary]                                  # section.key of the scenario = a distribution
    "plant.m"       = { dist = "uniform", low = 6.0, high = 13.5 }
    "plant.c_r"     = { dist = "normal", mean = 1.0, std = 0.3 }
    "noise.seed"    = { dist = "integers", low = 0, high = 1000 }   # both ends included
    "disturbance.a" = { dist = "list", values = [0.0, 0.3] }

Every key with its type, default and range: docs/sweep.md, generated from the
declarations in hil/experiments/spec.py (``ddmr-hil schema sweep``).

Design: the ``list`` quantities make a full-factorial grid; the random ones
(uniform, normal, integers) are drawn ``samples`` times, and every grid cell
gets the same draws (common random numbers: levels of a grid quantity are
compared on the same robots). Each random quantity has its own generator,
seeded by (seed, crc32(key)), so adding or reordering quantities leaves the
draws of the others unchanged. Total runs = cells x samples x controllers.

``controller.*`` keys set the base scenario's [controller] table; like
``ddmr-hil run --controller``, another controller in ``controllers`` keeps
those of its settings it shares with the base one (Scenario.with_overrides),
so the sweep does exactly what the re-run command does.

Each sample is written as a concrete scenario, DIR/samples/<id>/scenario.toml
(lockstep mode), and run for each controller with the in-process fast path
(hil.runner.run_scenario(in_process=True)): the same frames, codecs and
plant as the full stack, bit for bit, so the re-run command in the table,
``ddmr-hil run DIR/samples/<id>/scenario.toml --controller NAME``, gives the
same figures over the real bus.

DIR holds: sweep.json (the definition), ledger.jsonl (one line per finished
run, appended as it finishes: an interrupted sweep continues where it
stopped), samples/<id>/scenario.toml, samples/<id>/<controller>/run.mcap for
the keep_worst worst runs per controller and for failed runs (all runs with
--keep-logs), results.csv (and results.parquet when pyarrow is importable),
report.html. A run that fails is recorded with its error; it does not stop
the sweep and is not retried on resume unless --retry-failed.

Runs go to local worker processes (concurrent.futures, spawn), to this
process with --workers 0, or to a running Dask cluster with --dask ADDRESS;
the workers must see DIR (same machine or a shared filesystem). A script
that calls run_sweep() with local workers needs the usual
``if __name__ == "__main__":`` guard (spawned workers import the main module).

The parts live in hil.experiments, one purpose each: spec (this file's
format), sampling (the samples), ledger (resume), table (results.csv),
sweep (the orchestration), and the worker, pool and progress display that
``ddmr-hil paper`` and ``ddmr-hil tune`` share. This module is the command line.
"""
from __future__ import annotations

import sys
from pathlib import Path

from hil.experiments.ledger import KeptLogs as _Logs, Ledger as _Ledger  # noqa: F401
from hil.experiments.pool import DaskCluster as _DaskCluster, DaskConnectError, add_pool_options
from hil.experiments.sampling import Sample, make_samples
from hil.experiments.spec import FORMAT, Quantity, SweepError, SweepSpec, load_sweep, parse_sweep
from hil.experiments.sweep import SweepOutcome, run_sample, run_sweep
from hil.experiments.table import METRIC_COLUMNS, rerun_command, table_metrics, write_table
from hil.outdir import make_out_dir

__all__ = ["FORMAT", "METRIC_COLUMNS", "Quantity", "Sample", "SweepError", "SweepOutcome", "SweepSpec",
           "add_parser", "load_sweep", "make_samples", "parse_sweep", "rerun_command", "run", "run_sample",
           "run_sweep", "table_metrics", "write_table", "DaskConnectError", "_DaskCluster"]


# -- command line -----------------------------------------------------------------------------------

def add_parser(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="robustness sweep: Monte Carlo over uncertain robots",
                              description="Run every sample of a sweep file (see sweeps/) for each of its "
                                          "controllers, in-process and in parallel; write DIR/results.csv and "
                                          "DIR/report.html. Run the same command again to continue an "
                                          "interrupted sweep.")
    p.add_argument("sweep", help="sweep TOML file (see sweeps/ and hil/sweep.py)")
    p.add_argument("-o", "--out", metavar="DIR", default=None, help="output folder (default out/sweep-<name>)")
    add_pool_options(p)
    p.add_argument("--keep-logs", action="store_true", help="keep every run's MCAP (default: the worst ones)")
    p.add_argument("--limit", type=int, metavar="N", default=None, help="do at most N runs now (the rest on the next call)")
    p.add_argument("--retry-failed", action="store_true", help="run again the runs recorded as failed")
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.set_defaults(handler=run)


def run(args) -> int:
    spec = load_sweep(args.sweep)
    if args.workers is not None and args.workers < 0:
        raise SweepError(args.sweep, "--workers", args.workers, "must be >= 0")
    if args.dask is not None and args.workers is not None:
        raise SweepError(args.sweep, "--workers", args.workers, "give --workers or --dask, not both")
    if args.limit is not None and args.limit < 0:
        raise SweepError(args.sweep, "--limit", args.limit, "must be >= 0")
    out = make_out_dir(Path(args.out) if args.out else Path("out") / f"sweep-{spec.name}", "-o")
    if any(q.key.startswith("controller.") for q in spec.quantities) and set(spec.controllers) - {spec.base_controller}:
        print(f"note: controller.* quantities set {spec.base_controller}'s settings; "
              f"{', '.join(sorted(set(spec.controllers) - {spec.base_controller}))} take only those they share",
              file=sys.stderr)
    try:
        res = run_sweep(spec, out, workers=args.workers, dask=args.dask, keep_logs=args.keep_logs,
                        limit=args.limit, retry_failed=args.retry_failed, progress=True, report=not args.no_report)
    except DaskConnectError as e:
        raise SweepError(args.sweep, "--dask", args.dask, str(e).split(": ", 1)[1]) from None
    if res.stale:
        print(f"note: {res.stale} ledger lines of an earlier definition of this sweep were ignored", file=sys.stderr)
    print(f"sweep {spec.name}: {res.done} of {res.total} runs done ({res.executed} now), {res.failed} failed")
    print(f"table: {res.table_path}" + (f" and {res.parquet_path}" if res.parquet_path else ""))
    if res.report_path:
        print(f"report: {res.report_path}")
    for c in spec.controllers:
        ok = [r for r in res.rows if r["controller"] == c and r["status"] == "ok"
              and isinstance(r.get(spec.rank_by), (int, float))]
        if ok:
            w = max(ok, key=lambda r: r[spec.rank_by])
            print(f"worst {c}: sample {w['sample']}, {spec.rank_by} = {w[spec.rank_by]:.6g}; re-run: {w['rerun']}")
    if res.error:
        print(f"ddmr-hil: sweep stopped: {res.error}; run the same command to continue", file=sys.stderr)
        return 1
    if res.interrupted:
        print(f"interrupted: run the same command to continue ({res.total - res.done} runs left)", file=sys.stderr)
        return 130
    if not res.complete:
        print(f"{res.total - res.done} runs left: run the same command to continue", file=sys.stderr)
    return 0
