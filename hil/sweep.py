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
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import shlex
import socket
import sys
import time
import tomllib
import zlib
from concurrent.futures import BrokenExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from ddmr_errors import UserError
from hil.outdir import make_out_dir
from hil.scenario import ScenarioError, read_toml
from logs.metrics import metric_value

FORMAT = "ddmr-hil-sweep/1"
DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "uniform": ("low", "high"), "normal": ("mean", "std"), "integers": ("low", "high"), "list": ("values",)}
RANDOM = ("uniform", "normal", "integers")
VARIABLE_SECTIONS = ("run", "trajectory", "start", "controller", "plant", "noise", "disturbance", "drives")
# keys a sweep sets itself: the controller comes from sweep.controllers, and
# lockstep is what makes a sample repeatable over the full stack
RESERVED_KEYS = {"controller.name": "list controllers in sweep.controllers",
                 "run.mode": "sweeps run in lockstep, so every sample re-runs to the same numbers"}
# Figures of logs.metrics.compute_metrics kept in the table (dotted = nested);
# per-event recovery times are added as events[i].recovery_time_s.
METRIC_COLUMNS: tuple[str, ...] = (
    "position_rmse_m", "position_rmse_ss_m", "position_max_m", "position_max_ss_m", "position_mean_m",
    "position_final_m", "iae", "ise", "itae", "velocity_rmse.v", "velocity_rmse.w", "velocity_rmse_ss.v",
    "velocity_rmse_ss.w", "control_energy", "control_energy_commanded", "torque_total_variation.L",
    "torque_total_variation.R", "torque_saturation_fraction", "fault_fraction", "steps", "sim_time_s")
_SWEEP_KEYS = ("name", "scenario", "controllers", "samples", "seed", "rank_by", "keep_worst", "transient_s")
_TOP_SECTIONS = ("sweep", "fixed", "vary")

__all__ = ["FORMAT", "METRIC_COLUMNS", "Quantity", "Sample", "SweepError", "SweepOutcome", "SweepSpec",
           "add_parser", "load_sweep", "make_samples", "parse_sweep", "run", "run_sample", "run_sweep"]


class SweepError(UserError, ValueError):
    """A sweep file (or output folder) that cannot run: names the file, the key and the value."""

    def __init__(self, file: str | Path | None, key: str, value: Any, reason: str):
        file = str(file) if file else "<sweep>"
        self.reason = reason
        super().__init__(f"{file}: {key} = {value!r}: {reason}", file=file, key=key, value=value)


@dataclass(frozen=True)
class Quantity:
    """One varied scenario key and its distribution."""

    key: str
    dist: str
    params: Mapping[str, Any]

    @property
    def is_random(self) -> bool:
        return self.dist in RANDOM

    def nominal(self) -> Any:
        """A representative value, to validate the key against the scenario loader."""
        p = self.params
        if self.dist == "uniform":
            return (p["low"] + p["high"]) / 2.0
        if self.dist == "normal":
            return p["mean"]
        if self.dist == "integers":
            return p["low"]
        return p["values"][0]

    def draw(self, seed: int, n: int) -> list[Any]:
        """n values; the generator is seeded by (seed, crc32(key)): independent of the other keys."""
        import numpy as np

        rng = np.random.default_rng([seed, zlib.crc32(self.key.encode())])
        p = self.params
        if self.dist == "uniform":
            return [float(v) for v in rng.uniform(p["low"], p["high"], n)]
        if self.dist == "normal":
            return [float(v) for v in rng.normal(p["mean"], p["std"], n)]
        if self.dist == "integers":
            return [int(v) for v in rng.integers(p["low"], p["high"], n, endpoint=True)]
        raise ValueError(f"{self.key}: a {self.dist} quantity is a grid, not drawn")

    def describe(self) -> str:
        p = self.params
        if self.dist == "uniform":
            return f"uniform on [{p['low']:g}, {p['high']:g}]"
        if self.dist == "normal":
            return f"normal, mean {p['mean']:g}, std {p['std']:g}"
        if self.dist == "integers":
            return f"integers {p['low']} to {p['high']}"
        return "grid: " + ", ".join(str(v) for v in p["values"])


@dataclass(frozen=True)
class SweepSpec:
    path: str
    name: str
    scenario_path: str
    base_text: str
    base_controller: str
    controllers: tuple[str, ...]
    samples: int
    seed: int
    quantities: tuple[Quantity, ...]
    fixed: Mapping[str, Any]
    rank_by: str
    keep_worst: int
    transient_s: float

    def describe(self) -> dict[str, Any]:
        """The definition as plain JSON (sweep.json, read by logs.sweep_report)."""
        return {"format": FORMAT, "name": self.name, "sweep_file": self.path, "scenario": self.scenario_path,
                "controllers": list(self.controllers), "samples": self.samples, "seed": self.seed,
                "rank_by": self.rank_by, "keep_worst": self.keep_worst, "transient_s": self.transient_s,
                "quantities": [{"key": q.key, "dist": q.dist, **dict(q.params), "describe": q.describe()}
                               for q in self.quantities],
                "fixed": dict(self.fixed), "controller_keys_reach": self.base_controller}


@dataclass(frozen=True)
class Sample:
    id: str
    inputs: Mapping[str, Any]
    text: str  # the concrete scenario TOML

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()


# -- the sweep file ---------------------------------------------------------------------------------

def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file; SweepError names the file, the key and the value."""
    p = Path(path)
    _, data = read_toml(p, SweepError)
    return parse_sweep(data, path=str(p))


def _flatten(table: Mapping[str, Any], prefix: str, is_leaf) -> Iterator[tuple[str, Any]]:
    # both `"plant.m" = ...` and TOML dotted keys `plant.m = ...` name the key plant.m
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, Mapping) and not is_leaf(v):
            yield from _flatten(v, key, is_leaf)
        else:
            yield key, v


def _number(key: str, value: Any, err, *, whole: bool = False) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise err(key, value, "must be a number")
    if not math.isfinite(value):
        raise err(key, value, "must be a finite number")
    if whole and not isinstance(value, int):
        raise err(key, value, "must be a whole number")
    return value


def _check_key(where: str, key: str, value: Any, err) -> tuple[str, str]:
    parts = key.split(".")
    if len(parts) != 2 or not all(parts):
        raise err(where, value, "name a scenario key as section.key, e.g. plant.m (events cannot be varied)")
    if parts[0] not in VARIABLE_SECTIONS:
        raise err(where, value, f"unknown scenario section {parts[0]!r}; known: {', '.join(VARIABLE_SECTIONS)}")
    if key in RESERVED_KEYS:
        raise err(where, value, RESERVED_KEYS[key])
    return parts[0], parts[1]


def _quantity(key: str, spec: Any, err) -> Quantity:
    where = f"vary.{key}"
    _check_key(where, key, spec, err)
    if not isinstance(spec, Mapping):
        raise err(where, spec, 'must be a table, e.g. { dist = "uniform", low = 1.0, high = 2.0 }')
    dist = spec.get("dist")
    if dist not in DISTRIBUTIONS:
        raise err(f"{where}.dist", dist, f"must be one of {', '.join(DISTRIBUTIONS)}")
    needed = DISTRIBUTIONS[dist]
    for k in spec:
        if k != "dist" and k not in needed:
            raise err(f"{where}.{k}", spec[k], f"unknown key for {dist}; known: dist, {', '.join(needed)}")
    for k in needed:
        if k not in spec:
            raise err(f"{where}.{k}", None, f"missing: a {dist} quantity needs {', '.join(needed)}")
    params: dict[str, Any] = {}
    if dist == "list":
        values = spec["values"]
        if not isinstance(values, list) or not values:
            raise err(f"{where}.values", values, "must be a non-empty list")
        for i, v in enumerate(values):
            if isinstance(v, (list, dict)):
                raise err(f"{where}.values[{i}]", v, "must be a number, a string or true/false")
            if isinstance(v, float) and not math.isfinite(v):
                raise err(f"{where}.values[{i}]", v, "must be a finite number")
        params["values"] = list(values)
    elif dist == "normal":
        params["mean"] = float(_number(f"{where}.mean", spec["mean"], err))
        std = float(_number(f"{where}.std", spec["std"], err))
        if std < 0:
            raise err(f"{where}.std", std, "a standard deviation cannot be negative")
        params["std"] = std
    else:
        whole = dist == "integers"
        low = _number(f"{where}.low", spec["low"], err, whole=whole)
        high = _number(f"{where}.high", spec["high"], err, whole=whole)
        if (high < low) if whole else not (high > low):
            raise err(f"{where}.high", high, f"must be {'>=' if whole else '>'} low = {low}")
        params["low"], params["high"] = (low, high) if whole else (float(low), float(high))
    return Quantity(key, dist, params)


def parse_sweep(data: Mapping[str, Any], *, path: str = "<sweep>") -> SweepSpec:
    """Validate a parsed sweep file: its own keys, then the base scenario with nominal values."""
    from hil.scenario import load_scenario

    def err(key: str, value: Any, reason: str) -> SweepError:
        return SweepError(path, key, value, reason)

    for sec in data:
        if sec not in _TOP_SECTIONS:
            raise err(sec, data[sec], f"unknown section; known: {', '.join(_TOP_SECTIONS)}")
        if not isinstance(data[sec], Mapping):
            raise err(sec, data[sec], "must be a table")
    sw = dict(data.get("sweep", {}))
    for k in sw:
        if k not in _SWEEP_KEYS:
            raise err(f"sweep.{k}", sw[k], f"unknown key; known: {', '.join(_SWEEP_KEYS)}")
    if "scenario" not in sw:
        raise err("sweep.scenario", None, "missing: name the base scenario file")
    if not isinstance(sw["scenario"], str) or not sw["scenario"]:
        raise err("sweep.scenario", sw["scenario"], "must be a path (relative to the sweep file)")
    scenario_path = Path(sw["scenario"])
    if not scenario_path.is_absolute():
        scenario_path = Path(os.path.normpath(Path(path).parent / scenario_path))
    if not scenario_path.is_file():
        raise err("sweep.scenario", sw["scenario"], f"no such file ({scenario_path})")
    base = load_scenario(scenario_path)  # its own errors name the scenario file

    name = sw.get("name", Path(path).stem)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\\0"):
        raise err("sweep.name", name, "must be a non-empty string without slashes")
    seed = _number("sweep.seed", sw.get("seed", 0), err, whole=True)
    if seed < 0:
        raise err("sweep.seed", seed, "must be >= 0")
    keep_worst = _number("sweep.keep_worst", sw.get("keep_worst", 3), err, whole=True)
    if keep_worst < 0:
        raise err("sweep.keep_worst", keep_worst, "must be >= 0")
    transient_s = float(_number("sweep.transient_s", sw.get("transient_s", 10.0), err))
    if transient_s < 0:
        raise err("sweep.transient_s", transient_s, "must be >= 0")
    rank_by = sw.get("rank_by", "position_rmse_m")
    if rank_by not in METRIC_COLUMNS:
        raise err("sweep.rank_by", rank_by, f"unknown figure; known: {', '.join(METRIC_COLUMNS)}")

    controllers = sw.get("controllers", [base.controller_name])
    if isinstance(controllers, str):
        controllers = [controllers]
    if not isinstance(controllers, list) or not controllers or not all(isinstance(c, str) for c in controllers):
        raise err("sweep.controllers", controllers, "must be a non-empty list of controller names")
    if len(set(controllers)) != len(controllers):
        raise err("sweep.controllers", controllers, "lists a controller twice")

    quantities = tuple(_quantity(k, v, err) for k, v in
                       _flatten(data.get("vary", {}), "", lambda t: "dist" in t))
    if not quantities:
        raise err("vary", data.get("vary", {}), "nothing varied: give at least one section.key = { dist = ... }")
    fixed: dict[str, Any] = {}
    for k, v in _flatten(data.get("fixed", {}), "", lambda t: False):
        _check_key(f"fixed.{k}", k, v, err)
        fixed[k] = v
    for q in quantities:
        if q.key in fixed:
            raise err(f"fixed.{q.key}", fixed[q.key], "is also varied in [vary]")

    random_qs = [q for q in quantities if q.is_random]
    if "samples" in sw:
        samples = _number("sweep.samples", sw["samples"], err, whole=True)
        if samples < 1:
            raise err("sweep.samples", samples, "must be >= 1")
        if not random_qs and samples != 1:
            raise err("sweep.samples", samples, "only grid (list) quantities: every draw would be the same run; "
                      "leave samples out or set it to 1")
    elif random_qs:
        raise err("sweep.samples", None, f"missing: how many draws of {', '.join(q.key for q in random_qs)}")
    else:
        samples = 1

    spec = SweepSpec(path=str(path), name=name, scenario_path=str(scenario_path), base_text=base.text,
                     base_controller=base.controller_name, controllers=tuple(controllers), samples=int(samples),
                     seed=int(seed), quantities=quantities, fixed=fixed, rank_by=rank_by,
                     keep_worst=int(keep_worst), transient_s=transient_s)
    _check_nominal(spec, err)
    return spec


def _check_nominal(spec: SweepSpec, err) -> None:
    """The base with nominal values must pass the scenario loader, for every controller."""
    from hil.scenario import parse_scenario

    nominal = {q.key: q.nominal() for q in spec.quantities}
    data = _sample_data(spec, nominal, "nominal")
    try:
        sc = parse_scenario(data, path=spec.path)
    except ScenarioError as e:
        where = f"fixed.{e.key}" if e.key in spec.fixed else f"vary.{e.key}" if e.key in nominal else e.key
        raise err(where, e.value, e.reason) from None
    for c in spec.controllers:
        try:
            sc.with_overrides(controller=c)
        except ScenarioError as e:
            raise err("sweep.controllers", c, e.reason if e.key == "controller.name" else f"{e.key}: {e.reason}") \
                from None


def _sample_data(spec: SweepSpec, inputs: Mapping[str, Any], sample_id: str) -> dict[str, Any]:
    data = tomllib.loads(spec.base_text)
    for key, value in itertools.chain(spec.fixed.items(), inputs.items()):
        section, name = key.split(".")
        table = data.setdefault(section, {})
        table[name] = value
    data.setdefault("run", {})["mode"] = "lockstep"
    meta = data.setdefault("scenario", {})
    meta["name"] = f"{spec.name}-{sample_id}"
    return data


def make_samples(spec: SweepSpec) -> list[Sample]:
    """Every sample of the sweep, in order: grid cells outer, random draws inner."""
    import tomli_w

    grid_qs = [q for q in spec.quantities if not q.is_random]
    draws = {q.key: q.draw(spec.seed, spec.samples) for q in spec.quantities if q.is_random}
    cells = list(itertools.product(*(q.params["values"] for q in grid_qs)))
    total = len(cells) * spec.samples
    width = max(4, len(str(total - 1)))
    out = []
    for c, cell in enumerate(cells):
        grid_values = dict(zip((q.key for q in grid_qs), cell))
        for j in range(spec.samples):
            sid = f"{c * spec.samples + j:0{width}d}"
            inputs = {q.key: grid_values[q.key] if not q.is_random else draws[q.key][j] for q in spec.quantities}
            header = (f"# Sample {sid} of sweep {spec.name!r} (seed {spec.seed}): "
                      + ", ".join(f"{k} = {v!r}" for k, v in inputs.items()) + "\n"
                      "# Re-run over the full stack: ddmr-hil run THIS_FILE --controller NAME\n\n")
            text = header + tomli_w.dumps(_sample_data(spec, inputs, sid))
            out.append(Sample(sid, inputs, text))
    return out


# -- one run (in a worker) --------------------------------------------------------------------------


def table_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The figures of one run that go into the sweep table (METRIC_COLUMNS and event recovery times)."""
    row = {name: metric_value(metrics, name) for name in METRIC_COLUMNS}
    for i, ev in enumerate(metrics.get("events") or []):
        row[f"events[{i}].recovery_time_s"] = ev.get("recovery_time_s")
    return row


def run_sample(task: Mapping[str, Any]) -> dict[str, Any]:
    """Run one sample with one controller; never raises for a failing run (status "failed").

    task: id, controller, scenario_path, scenario_text, out_dir, transient_s.
    The scenario is parsed from its text exactly as ``load_scenario`` reads the
    file, then ``with_overrides(controller=...)`` as ``ddmr-hil run --controller``.
    """
    from hil.runner import run_scenario
    from hil.scenario import parse_scenario
    from logs.metrics import compute_metrics
    from logs.reader import load_run

    started = time.time()
    out: dict[str, Any] = {"id": task["id"], "controller": task["controller"], "status": "ok", "error": None,
                           "exit_reason": None, "metrics": {}, "started": started, "pid": os.getpid(),
                           "host": socket.gethostname()}
    try:
        text = task["scenario_text"]
        sc = parse_scenario(tomllib.loads(text), path=task["scenario_path"], text=text)
        sc = sc.with_overrides(controller=task["controller"])
        res = run_scenario(sc, out_dir=task["out_dir"], in_process=True, record=True)
        out["exit_reason"] = res.exit_reason
        if res.exit_reason == "interrupted":
            out["status"] = "interrupted"
        elif not res.ok:
            out["status"], out["error"] = "failed", res.error
        else:
            out["metrics"] = table_metrics(compute_metrics(load_run(res.mcap_path), transient_s=task["transient_s"]))
    except Exception as e:  # any failure of one sample is its result, not the sweep's end
        out["status"], out["error"] = "failed", f"{type(e).__name__}: {e}"
    out["finished"] = time.time()
    out["wall_s"] = out["finished"] - started
    return out


# -- where runs execute -----------------------------------------------------------------------------

def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: the parent alone decides, and
    # lets the runs under way finish so that they are recorded
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _InProcess:
    label = "this process"

    def results(self, tasks: list[dict]) -> Iterator[dict]:
        for t in tasks:
            yield run_sample(t)

    def drain(self) -> Iterator[dict]:
        return iter(())

    def close(self) -> None:
        pass


class _LocalWorkers:
    def __init__(self, workers: int):
        self.workers = workers
        self.label = f"{workers} local worker process{'es' if workers != 1 else ''}"
        self.pool = None
        self.futures: list = []
        self.handed: set = set()  # results already given to the caller

    def results(self, tasks: list[dict]) -> Iterator[dict]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: workers start clean, without this process's threads (progress display, Dask)
        self.pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_worker_init)
        self.futures = [self.pool.submit(run_sample, t) for t in tasks]
        for f in as_completed(self.futures):
            self.handed.add(f)
            yield f.result()

    def drain(self) -> Iterator[dict]:
        """After Ctrl-C: drop the queued runs, wait for those under way (a second Ctrl-C stops them)."""
        from concurrent.futures import as_completed

        for f in self.futures:
            f.cancel()
        running = [f for f in self.futures if not f.cancelled() and f not in self.handed]
        try:
            for f in as_completed(running):
                if f.exception() is None:
                    yield f.result()
        except KeyboardInterrupt:
            self._terminate()

    def _terminate(self) -> None:
        # concurrent.futures has no public way to stop a running task; end our own workers
        for p in list(getattr(self.pool, "_processes", {}).values()):
            p.terminate()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


class DaskConnectError(UserError, ValueError):
    """The Dask scheduler given with --dask cannot be reached."""


class _DaskCluster:
    connect_timeout = 10.0

    def __init__(self, address: Any):
        self.address = address
        self.client = None
        self.own_client = False
        self.futures: list = []
        self.label = f"the Dask cluster at {address}" if isinstance(address, str) else "a Dask cluster"

    def results(self, tasks: list[dict]) -> Iterator[dict]:
        from distributed import Client, as_completed

        if isinstance(self.address, Client):
            self.client = self.address
        else:
            try:
                self.client = Client(self.address, timeout=self.connect_timeout, set_as_default=False)
            except (OSError, ValueError) as e:  # unreachable (TimeoutError is an OSError) or a bad address
                raise DaskConnectError(f"--dask {self.address}: cannot reach a Dask scheduler there: {e}") from None
            self.own_client = True
        run_id = os.urandom(4).hex()
        self.futures = [self.client.submit(run_sample, t, key=f"ddmr-sweep-{run_id}-{t['id']}-{t['controller']}",
                                           pure=False) for t in tasks]
        for f in as_completed(self.futures, loop=self.client.loop):
            if f.status == "error":
                # the task itself never raises: this is a lost worker (e.g. KilledWorker)
                t = tasks[self.futures.index(f)]
                yield {"id": t["id"], "controller": t["controller"], "status": "failed",
                       "error": f"dask: {type(f.exception()).__name__}: {f.exception()}", "metrics": {},
                       "exit_reason": None, "started": time.time(), "finished": time.time(), "wall_s": 0.0}
            else:
                yield f.result()

    def drain(self) -> Iterator[dict]:
        if self.client is not None:
            self.client.cancel([f for f in self.futures if not f.done()])
        return iter(())

    def close(self) -> None:
        if self.client is not None and self.own_client:
            self.client.close()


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


class _Ledger:
    """DIR/ledger.jsonl: one JSON line per finished run, appended and flushed as it finishes."""

    def __init__(self, path: Path):
        self.path = path

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            # a line cut by an interruption: drop it so the next line starts clean
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        rows = []
        for n, line in enumerate(data.splitlines(), 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise SweepError(self.path, f"line {n}", line[:80].decode(errors="replace"),
                                 f"not a ledger line ({e.msg}); move the file away to start over") from None
        return rows

    def append(self, row: Mapping[str, Any]) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row, allow_nan=False, default=_json_default) + "\n")
            f.flush()
            os.fsync(f.fileno())


def _json_default(v: Any) -> Any:
    if hasattr(v, "item"):  # numpy scalars
        return v.item()
    raise TypeError(f"not JSON serialisable: {v!r}")


def rerun_command(out_dir: Path, sample_id: str, controller: str) -> str:
    """The command that re-runs one row over the full stack (separate controller process, real bus)."""
    sample_dir = out_dir / "samples" / sample_id
    return shlex.join(["ddmr-hil", "run", str(sample_dir / "scenario.toml"), "--controller", controller,
                       "--out", str(sample_dir / f"{controller}-rerun")])


def _rank_value(row: Mapping[str, Any], rank_by: str) -> float:
    v = row.get("metrics", {}).get(rank_by)
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else -math.inf


class _Logs:
    """Keeps the MCAPs of the keep_worst worst ok runs per controller (and of failed runs)."""

    def __init__(self, out_dir: Path, spec: SweepSpec, keep_all: bool):
        self.out_dir, self.spec, self.keep_all = out_dir, spec, keep_all
        self.ok: dict[str, dict[str, float]] = {c: {} for c in spec.controllers}  # controller -> id -> rank

    def path(self, sample_id: str, controller: str) -> Path:
        return self.out_dir / "samples" / sample_id / controller / "run.mcap"

    def add(self, row: Mapping[str, Any]) -> None:
        if row["status"] != "ok" or row["controller"] not in self.ok:
            return
        self.ok[row["controller"]][row["id"]] = _rank_value(row, self.spec.rank_by)
        self.prune(row["controller"])

    def worst(self, controller: str) -> list[str]:
        ranks = self.ok[controller]
        return sorted(ranks, key=lambda i: (-ranks[i], i))[:self.spec.keep_worst]

    def prune(self, controller: str) -> None:
        if self.keep_all or len(self.ok[controller]) <= self.spec.keep_worst:
            return
        keep = set(self.worst(controller))
        for sid in self.ok[controller]:
            if sid not in keep:
                log = self.path(sid, controller)
                log.unlink(missing_ok=True)
                try:
                    log.parent.rmdir()
                except OSError:  # not empty (a re-run's files), or already gone
                    pass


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
    (out_dir / "sweep.json").write_text(json.dumps(manifest, indent=2, default=_json_default) + "\n")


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
    ledger = _Ledger(out / "ledger.jsonl")
    current, stale = _current_rows(ledger.read(), by_id, spec)
    logs = _Logs(out, spec, keep_logs)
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

    if dask is not None:
        backend: Any = _DaskCluster(dask)
    elif workers == 0:
        backend = _InProcess()
    else:
        n = workers if workers is not None else (os.cpu_count() or 1)
        backend = _LocalWorkers(max(1, min(n, len(tasks) or 1)))
    todo_keys = set(todo)
    kept = {k: r for k, r in current.items() if k not in todo_keys}
    display = _Progress(progress, spec.name, total, len(kept), sum(1 for r in kept.values() if r["status"] != "ok"))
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
        display.start(backend.label, len(tasks))
        try:
            for result in backend.results(tasks):
                record(result)
                if interrupted:
                    break
        except BrokenExecutor as e:
            # a worker died outside any run's own error handling (killed, out of memory, a crash in C)
            worker_error = f"a worker process died ({type(e).__name__}: {e}); the finished runs are recorded"
        except KeyboardInterrupt:
            interrupted = True
            display.note("interrupted: finishing the runs under way (Ctrl-C again to stop them)")
            try:
                for result in backend.drain():
                    record(result)
            except KeyboardInterrupt:
                pass
        finally:
            display.stop()
            try:
                backend.close()
            except KeyboardInterrupt:
                pass
    # the ledger is the truth: a Ctrl-C may have landed between its write and the lines above
    current, stale = _current_rows(ledger.read(), by_id, spec)
    logs = _Logs(out, spec, keep_logs)
    for row in current.values():
        logs.add(row)
    rows = _table_rows(out, spec, samples, current, logs)
    outcome = SweepOutcome(out, total, rows, executed, interrupted, stale=stale, error=worker_error)
    outcome.table_path, outcome.parquet_path = write_table(rows, out, _columns(spec, rows))
    if report and rows:
        from logs.sweep_report import write_sweep_report

        outcome.report_path = write_sweep_report(outcome.table_path, out / "report.html",
                                                 manifest=out / "sweep.json")
    return outcome


def _current_rows(rows: Iterable[dict], by_id: Mapping[str, Sample], spec: SweepSpec) -> tuple[dict, int]:
    """The last ledger line of each run whose sample and settings are those of this definition."""
    current: dict[tuple[str, str], dict] = {}
    stale = 0
    for r in rows:
        s = by_id.get(r.get("id"))
        if (s is None or r.get("sha256") != s.sha256 or r.get("transient_s") != spec.transient_s
                or r.get("controller") not in spec.controllers):
            stale += 1
            continue
        current[(r["id"], r["controller"])] = r
    return current, stale


def _columns(spec: SweepSpec, rows: list[dict]) -> list[str]:
    extra = sorted({k for r in rows for k in r if k.startswith("events[")},
                   key=lambda k: int(k[len("events["):k.index("]")]))
    return (["sample", "controller", "status", *(q.key for q in spec.quantities), *METRIC_COLUMNS, *extra,
             "exit_reason", "error", "wall_s", "log", "rerun"])


def _table_rows(out: Path, spec: SweepSpec, samples: list[Sample], current: Mapping, logs: _Logs) -> list[dict]:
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


def write_table(rows: list[dict], out: Path, columns: Sequence[str]) -> tuple[Path, Path | None]:
    """results.csv (floats as repr: they read back exactly), and results.parquet if pyarrow is there."""
    import csv

    path = out / "results.csv"
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow(["" if r.get(c) is None else ("true" if r[c] is True else "false" if r[c] is False
                                                       else repr(r[c]) if isinstance(r[c], float) else r[c])
                        for c in columns])
    tmp.replace(path)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return path, None
    ppath = out / "results.parquet"
    pq.write_table(pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows]), ppath)
    return path, ppath


class _Progress:
    """rich progress on a terminal: runs done, failures, time left; a line per tenth otherwise."""

    def __init__(self, enabled: bool, name: str, total: int, done: int, failed: int):
        self.enabled, self.name, self.total = enabled, name, total
        self.done, self.failed = done, failed
        self.bar = None
        self.task = None
        self.t0 = 0.0
        self.todo = 0
        self.this_call = 0

    def start(self, where: str, todo: int) -> None:
        self.t0, self.todo = time.monotonic(), todo
        if not self.enabled:
            return
        print(f"sweep {self.name}: {todo} runs to do on {where} ({self.done} of {self.total} already done)",
              file=sys.stderr)
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(),
                                TextColumn("left"), TimeRemainingColumn(), console=Console(stderr=True))
            self.task = self.bar.add_task(f"sweep {self.name}", total=self.total, completed=self.done,
                                          failed=self.failed)
            self.bar.start()

    def advance(self, failed: bool) -> None:
        self.done += 1
        self.this_call += 1
        self.failed += int(failed)
        if self.bar is not None:
            self.bar.update(self.task, advance=1, failed=self.failed)
        elif self.enabled and (self.this_call % max(1, self.todo // 10) == 0 or self.this_call == self.todo):
            rate = self.this_call / max(1e-9, time.monotonic() - self.t0)
            left = (self.todo - self.this_call) / rate if rate > 0 else float("nan")
            print(f"sweep {self.name}: {self.done}/{self.total} done, {self.failed} failed, "
                  f"about {left:.0f} s left", file=sys.stderr)

    def note(self, text: str) -> None:
        if self.bar is not None:
            self.bar.console.print(text)
        elif self.enabled:
            print(text, file=sys.stderr)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


# -- command line -----------------------------------------------------------------------------------

def add_parser(subparsers) -> None:
    p = subparsers.add_parser("sweep", help="robustness sweep: Monte Carlo over uncertain robots",
                              description="Run every sample of a sweep file (see sweeps/) for each of its "
                                          "controllers, in-process and in parallel; write DIR/results.csv and "
                                          "DIR/report.html. Run the same command again to continue an "
                                          "interrupted sweep.")
    p.add_argument("sweep", help="sweep TOML file (see sweeps/ and hil/sweep.py)")
    p.add_argument("-o", "--out", metavar="DIR", default=None, help="output folder (default out/sweep-<name>)")
    p.add_argument("--workers", type=int, metavar="N", default=None,
                   help="local worker processes (default: the CPU count); 0 runs in this process")
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run on a Dask cluster, e.g. tcp://127.0.0.1:8786 (its workers must see the output folder)")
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
