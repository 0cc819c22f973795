"""Peak memory of writing a run's report, against the length of the run.

``ddmr-hil report`` (metrics.json + report.html, logs.report.write_report)
on synthetic runs (logs.synthetic: every topic of the contract, the same
messages per step as the runner) of 60 s and 600 s at 100 Hz and 1 kHz.
Each report is written in a fresh interpreter (``_common.run_child``) and
its peak RSS read from /proc (VmHWM) when it is done; the baseline of each
is the interpreter with the reading side imported, before reading anything.
Goal (issue 14): at most 150 MiB for 600 s at 100 Hz, and no growth with the
run's length beyond what the plots need.

The synthetic logs are written once into a temporary folder (600 s at 1 kHz
takes a few minutes to record).
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from bench._common import proc_usage, run_child

CASES = ((60.0, 0.01), (600.0, 0.01), (60.0, 0.001), (600.0, 0.001))


def _label(duration: float, dt: float) -> str:
    return f"{duration:g}s_{round(1 / dt):d}hz"


def write_log(payload: dict, result_path: str) -> None:
    from logs.synthetic import write_synthetic_run

    t0 = time.perf_counter()
    write_synthetic_run(payload["path"], duration_s=payload["duration"], dt=payload["dt"],
                        error=lambda t: 0.01 + 0.005 * (t % 7.0), events=[(30.0, "param_set", "K1=2.0")])
    Path(result_path).write_text(f'{{"seconds": {time.perf_counter() - t0}}}')


def report_peak(payload: dict, result_path: str) -> None:
    import json

    import logs.metrics  # noqa: F401  (the baseline: what the reading side costs before reading)
    import logs.report
    import matplotlib.figure  # noqa: F401

    base = proc_usage()["peak_rss_mib"]
    t0 = time.perf_counter()
    logs.report.write_report([payload["path"]], payload["out"])
    seconds = time.perf_counter() - t0
    Path(result_path).write_text(json.dumps({"peak_mib": proc_usage()["peak_rss_mib"], "base_mib": base,
                                             "seconds": seconds}))


def run() -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="bench_report_memory_"))
    figures: list[dict] = []
    try:
        for duration, dt in CASES:
            name = _label(duration, dt)
            log = tmp / f"{name}.mcap"
            run_child("bench.bench_report_memory:write_log", {"path": str(log), "duration": duration, "dt": dt},
                      timeout=3600)
            res = run_child("bench.bench_report_memory:report_peak", {"path": str(log), "out": str(tmp / name)},
                            timeout=3600)
            steps = round(duration / dt) + 1
            figures += [
                {"name": f"report_memory.{name}.base_mib", "value": res["base_mib"], "unit": "MiB",
                 "what": "peak RSS of a fresh interpreter with logs.report and matplotlib imported, before reading"},
                {"name": f"report_memory.{name}.peak_mib", "value": res["peak_mib"], "unit": "MiB",
                 "what": f"peak RSS (VmHWM) of write_report on a synthetic {duration:g} s run at "
                         f"{round(1 / dt)} Hz ({steps} steps, {log.stat().st_size / 2**20:.0f} MiB of MCAP)",
                 "baseline": f"report_memory.{name}.base_mib"},
                {"name": f"report_memory.{name}.seconds", "value": res["seconds"], "unit": "s",
                 "what": f"wall time of that write_report ({duration:g} s at {round(1 / dt)} Hz)"},
            ]
            log.unlink()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return figures


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:<40} {f['value']:10.1f} {f['unit']:<4} {f['what']}")
