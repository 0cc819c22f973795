"""The results table of a sweep: its columns, its rows, results.csv (and .parquet), re-run commands."""
from __future__ import annotations

import shlex
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from logs.metrics import metric_value

if TYPE_CHECKING:
    from .ledger import KeptLogs
    from .sampling import Sample
    from .spec import SweepSpec

# Figures of logs.metrics.compute_metrics kept in the table (dotted = nested);
# per-event recovery times are added as events[i].recovery_time_s.
METRIC_COLUMNS: tuple[str, ...] = (
    "position_rmse_m", "position_rmse_ss_m", "position_max_m", "position_max_ss_m", "position_mean_m",
    "position_final_m", "iae", "ise", "itae", "velocity_rmse.v", "velocity_rmse.w", "velocity_rmse_ss.v",
    "velocity_rmse_ss.w", "control_energy", "control_energy_commanded", "torque_total_variation.L",
    "torque_total_variation.R", "torque_saturation_fraction", "fault_fraction", "steps", "sim_time_s")


def table_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The figures of one run that go into the sweep table (METRIC_COLUMNS and event recovery times)."""
    row = {name: metric_value(metrics, name) for name in METRIC_COLUMNS}
    for i, ev in enumerate(metrics.get("events") or []):
        row[f"events[{i}].recovery_time_s"] = ev.get("recovery_time_s")
    return row



def rerun_command(out_dir: Path, sample_id: str, controller: str) -> str:
    """The command that re-runs one row over the full stack (separate controller process, real bus)."""
    sample_dir = out_dir / "samples" / sample_id
    return shlex.join(["ddmr-hil", "run", str(sample_dir / "scenario.toml"), "--controller", controller,
                       "--out", str(sample_dir / f"{controller}-rerun")])



def columns(spec: "SweepSpec", rows: list[dict]) -> list[str]:
    extra = sorted({k for r in rows for k in r if k.startswith("events[")},
                   key=lambda k: int(k[len("events["):k.index("]")]))
    return (["sample", "controller", "status", *(q.key for q in spec.quantities), *METRIC_COLUMNS, *extra,
             "exit_reason", "error", "wall_s", "log", "rerun"])


def table_rows(out: Path, spec: "SweepSpec", samples: "list[Sample]", current: Mapping, logs: "KeptLogs") -> list[dict]:
    rows = []
    for s in samples:
        for c in spec.controllers:
            r = current.get((s.id, c))
            if r is None:
                continue
            log = logs.path(s.id, c)
            rows.append({"sample": s.id, "controller": c, "status": r["status"], **dict(s.inputs),
                         **r.get("metrics", {}), "exit_reason": r.get("exit_reason"), "error": r.get("error"),
                         "wall_s": r.get("wall_s"),
                         "log": str(log.relative_to(out)) if log.exists() else None,
                         "rerun": rerun_command(out, s.id, c)})
    return rows


def write_csv(path: Path, rows: list[dict], columns: Sequence[str]) -> Path:
    """One row per dict, in ``columns``: floats as repr (they read back exactly), bools as
    true/false, None as empty; written to a temporary file and renamed into place."""
    import csv

    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow(["" if r.get(c) is None else ("true" if r[c] is True else "false" if r[c] is False
                                                       else repr(r[c]) if isinstance(r[c], float) else r[c])
                        for c in columns])
    tmp.replace(path)
    return path


def write_table(rows: list[dict], out: Path, columns: Sequence[str]) -> tuple[Path, Path | None]:
    """results.csv (write_csv), and results.parquet if pyarrow is there."""
    path = write_csv(out / "results.csv", rows, columns)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return path, None
    ppath = out / "results.parquet"
    pq.write_table(pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows]), ppath)
    return path, ppath



def measure(mcap_path: str | Path, *, transient_s: float) -> dict[str, Any]:
    """The worker's measure for a sweep: the table's figures of one run's log."""
    from logs.metrics import compute_metrics
    from logs.reader import load_run

    return table_metrics(compute_metrics(load_run(mcap_path), transient_s=transient_s))
