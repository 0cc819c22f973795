"""``ddmr-hil tune``: tune every controller with the same budget (Optuna), then judge the claims again.

The tuning file's format, the determinism and the output folder are described
in hil/experiments/tuning.py; tuning/fair.toml is the example shipped with the
package. ``ddmr-hil paper --gains DIR/best.toml`` judges the paper's claims
at the tuned gains, held out from the training scenarios.
"""
from __future__ import annotations

import sys
from pathlib import Path

from hil.experiments.pool import DaskConnectError, add_pool_options
from hil.experiments.tuning import TuneError, load_tune, run_tune
from hil.outdir import make_out_dir

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune every controller's gains with the same budget (Optuna)",
                              description="Tune each controller of a tuning file (see tuning/) on its training "
                                          "scenarios, in-process and in parallel, with Optuna's sampler and the "
                                          "file's seed; write DIR/best.toml, DIR/trials.csv and DIR/report.html. "
                                          "Run the same command again to continue an interrupted tuning.")
    p.add_argument("tune", help="tuning TOML file (see tuning/ and hil/experiments/tuning.py)")
    p.add_argument("-o", "--out", metavar="DIR", default=None, help="output folder (default out/tune-<name>)")
    add_pool_options(p)
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.set_defaults(handler=run)


def run(args) -> int:
    spec = load_tune(args.tune)
    if args.workers is not None and args.workers < 0:
        raise TuneError(args.tune, "--workers", args.workers, "must be >= 0")
    if args.dask is not None and args.workers is not None:
        raise TuneError(args.tune, "--workers", args.workers, "give --workers or --dask, not both")
    out = make_out_dir(Path(args.out) if args.out else Path("out") / f"tune-{spec.name}", "-o")
    try:
        res = run_tune(spec, out, workers=args.workers, dask=args.dask, progress=True, report=not args.no_report)
    except DaskConnectError as e:
        raise TuneError(args.tune, "--dask", args.dask, str(e).split(": ", 1)[1]) from None
    print(f"tune {spec.name}: {spec.trials} trials per controller ({res.executed_trials} now, "
          f"{res.wall_s:.0f} s); objective {spec.objective_text()}")
    for c in spec.controllers:
        b = res.best.get(c)
        if b:
            gains = ", ".join(f"{k} = {v:.4g}" for k, v in b["gains"].items())
            print(f"best {c}: {b['value']:.6g} (trial {b['trial']}): {gains}")
    print(f"best gains: {res.best_path}")
    print(f"table: {res.table_path}")
    if res.report_path:
        print(f"report: {res.report_path}")
    if res.interrupted:
        print("interrupted: run the same command to continue", file=sys.stderr)
        return 130
    print(f"judge the claims at these gains: ddmr-hil paper --gains {res.best_path}")
    return 0
