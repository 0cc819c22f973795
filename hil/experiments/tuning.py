"""``ddmr-hil tune``: every controller tuned with the same budget, by Optuna, on training scenarios.

A tuning file (TOML)::

    [tune]
    name = "fair"                           # [the file's stem]
    controllers = ["fo-sta-ac", "smc-ac"]
    trials = 16                             # per controller: the same budget for all
    batch = 4                               # trials asked of the sampler before any is told [4]
    seed = 1                                # [0]
    sampler = "tpe"                         # "tpe" or "cmaes" [tpe]
    samples = 1                             # robots drawn per trial; every training scenario runs on each [1]
    transient_s = 5.0                       # left out of the _ss figures [5.0]
    start_at_defaults = true                # trial 0 of each controller: its default gains [true]

    [objective]                             # mean over a trial's runs of: metric + sum(weight x figure)
    metric = "position_rmse_ss_m"           # a figure of the sweep table (hil.experiments.table)
    fail_value = 1.0                        # what a failed run scores [1.0]
    weights = { "torque_total_variation.L" = 1e-4, "torque_total_variation.R" = 1e-4 }   # [none]

    [[scenario]]                            # training scenarios: NOT the paper's studies
    file = "../scenarios/training/figure8.toml"   # relative to this file
    set = { "run.duration" = 20.0 }         # section.key = value, as a sweep's [fixed] [none]

    [vary]                                  # drawn per trial, the sweep's distributions (no grids)
    "plant.m" = { dist = "uniform", low = 6.0, high = 13.5 }

    [gains.fo-sta-ac]                       # [every `tunable` setting of controller.settings, default ranges]
    k1 = { low = 0.2, high = 10.0, log = true }
    mu = { low = 0.3, high = 0.9 }
    k_x = "default"                         # the default range of this gain

Every key with its type, default and range: docs/sweep.md, generated from the
declarations below (``TUNE``, ``OBJECTIVE``, ``SCENARIO``, ``GAIN``).

Default ranges: a setting bounded above (mu, alpha in (0, 1)) is uniform on
its range less 5 % at each end; any other is log-uniform on
[default / 10, default x 10] (a gain that spans decades).

Determinism: trial t of every controller faces the same robots (draws
t x samples ... of each [vary] quantity, seeded as the sweep's are: common
random numbers across controllers). Each round asks ``batch`` trials of each
controller's sampler in turn (a new sampler for each trial, seeded by
(seed, controller, trial number)), runs them all on the pool, then tells the
values in trial order; batches start at multiples of ``batch``.
So the trials depend on the file alone, not on --workers or on Dask, and a
resumed tuning continues the same sequence, also after a batch that was cut
(its trials left RUNNING in the storage are run with the gains they were
asked with, and the batch's missing trials are asked). The batch size changes what TPE
sees when it asks (it learns from told trials only): that is why it is fixed
in the file. TPE's first ``batch`` trials are random (n_startup_trials).

DIR holds optuna.db (Optuna's RDB storage, sqlite; one study per controller:
a second call resumes and redoes nothing), tune.json (the definition, the
best trial and the parameter importances per controller), trials.csv (every
trial: gains, value, per-scenario figures), best.toml (per controller, the
tuned gains as [[controller]] tables: each one a scenario's [controller]),
best/<controller>.toml (the same as a scenario fragment, one [controller]
table) and report.html.
"""
from __future__ import annotations

import json
import math
import os
import time
import tomllib
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from controller.params import REQUIRED, Param, Section, unknown_key_reason
from ddmr_errors import FileKeyError
from hil.scenario import ScenarioError, read_toml

from .pool import Pool, make_pool
from .progress import Progress
from .spec import Quantity, check_key, flatten, parse_quantity
from .table import METRIC_COLUMNS, write_csv

FORMAT = "ddmr-hil-tune/1"
SAMPLERS = ("tpe", "cmaes")
_TOP = ("tune", "objective", "scenario", "vary", "gains")
_RESERVED = {"controller": "the gains are what is tuned: name them in [gains.<controller>]",
             "run.mode": "tuning runs in lockstep, so every trial re-runs to the same numbers"}

__all__ = ["FORMAT", "Gain", "TuneError", "TuneOutcome", "TuneSpec", "TrainingScenario", "default_gains",
           "evaluate", "load_gains", "load_tune", "parse_tune", "run_tune"]


class TuneError(FileKeyError):
    """A tuning file (or output folder) that cannot run: names the file, the key and the value."""

    unnamed = "<tune>"


@dataclass(frozen=True)
class Gain:
    name: str
    low: float
    high: float
    log: bool
    default: float

    def distribution(self):
        from optuna.distributions import FloatDistribution

        return FloatDistribution(self.low, self.high, log=self.log)

    def describe(self) -> str:
        return f"{'log-uniform' if self.log else 'uniform'} on [{self.low:g}, {self.high:g}]"


@dataclass(frozen=True)
class TrainingScenario:
    name: str
    file: str
    text: str  # the base scenario's TOML, with `set` applied (and run.mode = lockstep)


@dataclass(frozen=True)
class TuneSpec:
    path: str
    name: str
    controllers: tuple[str, ...]
    trials: int
    batch: int
    seed: int
    sampler: str
    samples: int
    transient_s: float
    start_at_defaults: bool
    metric: str
    fail_value: float
    weights: Mapping[str, float]
    scenarios: tuple[TrainingScenario, ...]
    quantities: tuple[Quantity, ...]
    gains: Mapping[str, tuple[Gain, ...]]

    def describe(self) -> dict[str, Any]:
        return {"format": FORMAT, "name": self.name, "tune_file": self.path, "controllers": list(self.controllers),
                "trials": self.trials, "batch": self.batch, "seed": self.seed, "sampler": self.sampler,
                "samples": self.samples, "transient_s": self.transient_s, "start_at_defaults": self.start_at_defaults,
                "objective": {"metric": self.metric, "fail_value": self.fail_value, "weights": dict(self.weights),
                              "describe": self.objective_text()},
                "scenarios": [{"name": s.name, "file": s.file} for s in self.scenarios],
                "quantities": [{"key": q.key, "dist": q.dist, **dict(q.params), "describe": q.describe()}
                               for q in self.quantities],
                "gains": {c: [{"name": g.name, "low": g.low, "high": g.high, "log": g.log, "default": g.default,
                               "describe": g.describe()} for g in gs] for c, gs in self.gains.items()}}

    def objective_text(self) -> str:
        return " + ".join([self.metric, *(f"{w:g} x {k}" for k, w in self.weights.items())])


def _name_rule(name: str) -> str | None:
    return "must be a non-empty string without slashes or colons" if not name or any(c in name for c in "/\\\0:") \
        else None


def _figure_rule(figure: Any) -> str | None:
    return None if figure in METRIC_COLUMNS else f"unknown figure; known: {', '.join(METRIC_COLUMNS)}"


def _check_controllers(tu: dict[str, Any], err, dot: str) -> None:
    if len(set(tu["controllers"])) != len(tu["controllers"]):
        raise err(f"{dot}controllers", tu["controllers"], "lists a controller twice")


def _check_gain(g: dict[str, Any], err, dot: str) -> None:
    if not g["high"] > g["low"]:
        raise err(f"{dot}high", g["high"], f"must be > low = {g['low']:g}")
    if g["log"] and g["low"] <= 0:
        raise err(f"{dot}low", g["low"], "a log-uniform range must start above 0")


TUNE = Section("tune", (
    Param("name", str, None, "the tuning's name (out/tune-<name>)", rule=_name_rule, doc_default="the file's stem"),
    Param("controllers", list, REQUIRED, "the controllers to tune (or one name)", item=str, min_items=1),
    Param("trials", int, REQUIRED, "trials per controller: the same budget for all", lo=1),
    Param("batch", int, 4, "trials asked of the sampler before any is told", lo=1),
    Param("seed", int, 0, "seed of the samplers and of the [vary] draws", lo=0),
    Param("sampler", str, "tpe", "Optuna's sampler (cmaes needs the cmaes package)", choices=SAMPLERS),
    Param("samples", int, 1, "robots drawn per trial; every training scenario runs on each", lo=1),
    Param("transient_s", float, 5.0, "left out of the _ss (steady-state) figures", "s", lo=0.0),
    Param("start_at_defaults", bool, True, "trial 0 of each controller: its default gains"),
), "the controllers and the budget", (_check_controllers,))
OBJECTIVE = Section("objective", (
    Param("metric", str, "position_rmse_ss_m", "a figure of the sweep table (hil.experiments.table)",
          rule=_figure_rule),
    Param("fail_value", float, 1.0, "what a failed run scores"),
    Param("weights", dict, {}, 'figure = weight (>= 0) added to the metric, e.g. { "control_energy" = 0.001 }',
          doc_default="none"),
), "mean over a trial's runs of metric + sum(weight x figure)")
SCENARIO = Section("scenario", (
    Param("file", str, REQUIRED, "a training scenario file, relative to this file (not a paper study)",
          rule=lambda f: None if f else "must be a scenario file (relative to the tuning file)"),
    Param("name", str, None, "its name in the results", doc_default="its [scenario] name or the file's stem"),
    Param("set", dict, {}, 'section.key = value, as a sweep\'s [fixed], e.g. { "run.duration" = 20.0 }',
          doc_default="none"),
), "the training scenarios (not the paper's studies)")
WEIGHT = Param("weight", float, 0.0, lo=0.0,
               rule=lambda w: "must be >= 0 (a weight rewards nothing)" if w < 0 else None)
GAIN = Section("gains", (
    Param("low", float, REQUIRED, "lower end, within the setting's range", missing="a gain's range needs low and high"),
    Param("high", float, REQUIRED, "upper end (> low)", missing="a gain's range needs low and high"),
    Param("log", bool, False, "log-uniform rather than uniform"),
), "<setting> = { low, high, log } or \"default\": the range a tunable setting is tuned on",
    (_check_gain,))


def default_gains(controller: str) -> tuple[Gain, ...]:
    """Every `tunable` setting of the controller's schema with its default range."""
    from controller.settings import SCHEMAS

    return tuple(_default_gain(p) for p in SCHEMAS[controller].params if p.tunable and p.type is float)


def _default_gain(p) -> Gain:
    if p.hi is not None and p.lo is not None:
        span = p.hi - p.lo
        return Gain(p.name, p.lo + 0.05 * span, p.hi - 0.05 * span, False, float(p.default))
    return Gain(p.name, p.default / 10.0, p.default * 10.0, True, float(p.default))


# -- the tuning file --------------------------------------------------------------------------------

def load_tune(path: str | Path) -> TuneSpec:
    """Read and validate a tuning file; TuneError names the file, the key and the value."""
    p = Path(path)
    _, data = read_toml(p, TuneError)
    return parse_tune(data, path=str(p))


def _gain(controller: str, name: str, spec: Any, err) -> Gain:
    from controller.errors import SettingsError
    from controller.settings import SCHEMAS

    where = f"gains.{controller}.{name}"
    schema = SCHEMAS[controller]
    if name not in schema.names():
        raise err(where, spec, f"{controller} has no such setting; tunable: {', '.join(schema.tunable())}")
    p = schema.param(name)
    if not p.tunable or p.type is not float:
        raise err(where, spec, f"not a tunable gain of {controller}; tunable: {', '.join(schema.tunable())}")
    if spec == "default":
        return _default_gain(p)
    if not isinstance(spec, Mapping):
        raise err(where, spec, 'must be "default" or a table, e.g. { low = 0.1, high = 10.0, log = true }')
    g = GAIN.validate(spec, err, where)
    low, high, log = g["low"], g["high"], g["log"]
    for k, v in (("low", low), ("high", high)):
        try:
            p.validate(v)
        except SettingsError as e:
            raise err(f"{where}.{k}", v, f"outside {name}'s range {p.range_text()}: {e.reason}") from None
    return Gain(name, low, high, log, float(p.default))


def parse_tune(data: Mapping[str, Any], *, path: str = "<tune>") -> TuneSpec:
    """Validate a parsed tuning file: its own keys, then each training scenario with each controller."""
    from controller.settings import SCHEMAS

    def err(key: str, value: Any, reason: str) -> TuneError:
        return TuneError(path, key, value, reason)

    for sec in data:
        if sec not in _TOP:
            raise err(sec, data[sec], unknown_key_reason(sec, _TOP, "section"))
    for sec in ("tune", "objective", "vary", "gains"):
        if sec in data and not isinstance(data[sec], Mapping):
            raise err(sec, data[sec], "must be a table")
    tu = dict(data.get("tune", {}))
    if isinstance(tu.get("controllers"), str):
        tu["controllers"] = [tu["controllers"]]
    tu = TUNE.validate(tu, err)
    name = tu["name"] if tu["name"] is not None else Path(path).stem
    controllers = tu["controllers"]
    for c in controllers:
        if c not in SCHEMAS:
            raise err("tune.controllers", c, f"unknown controller; known: {', '.join(SCHEMAS)}")
    trials, batch, seed, samples = tu["trials"], tu["batch"], tu["seed"], tu["samples"]
    sampler, transient_s, start = tu["sampler"], tu["transient_s"], tu["start_at_defaults"]
    if sampler == "cmaes":
        try:
            import cmaes  # noqa: F401  (Optuna's CmaEsSampler needs it)
        except ImportError:
            raise err("tune.sampler", sampler, "needs the cmaes package: pip install cmaes (or use tpe)") from None

    ob = OBJECTIVE.validate(data.get("objective", {}), err)
    metric, fail_value = ob["metric"], ob["fail_value"]
    weights: dict[str, float] = {}
    for k, w in flatten(ob["weights"], "", lambda t: False):
        if k not in METRIC_COLUMNS:
            raise err(f"objective.weights.{k}", w, f"unknown figure; known: {', '.join(METRIC_COLUMNS)}")
        weights[k] = WEIGHT.check(w, f"objective.weights.{k}", err)

    quantities = tuple(parse_quantity(k, v, err) for k, v in flatten(data.get("vary", {}), "", lambda t: "dist" in t))
    for q in quantities:
        if not q.is_random:
            raise err(f"vary.{q.key}", q.dist, "a tuning draws its robots per trial: uniform, normal or integers "
                                              "(a grid belongs in a sweep)")
        if q.key.startswith("controller."):
            raise err(f"vary.{q.key}", q.dist, _RESERVED["controller"])

    scen = data.get("scenario")
    if not isinstance(scen, list) or not scen:
        raise err("scenario", scen, "give at least one training scenario: [[scenario]] file = ...")
    scenarios = []
    for i, s in enumerate(scen):
        where = f"scenario[{i}]"
        scenarios.append(_training_scenario(SCENARIO.validate(s, err, where), where, path, quantities, err))
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise err("scenario", names, "two training scenarios have the same name: give each a name")

    gains_in = data.get("gains", {})
    gains: dict[str, tuple[Gain, ...]] = {}
    for c in gains_in:
        if c not in controllers:
            raise err(f"gains.{c}", gains_in[c], "not in tune.controllers")
        if not isinstance(gains_in[c], Mapping) or not gains_in[c]:
            raise err(f"gains.{c}", gains_in[c], "must be a table of gain = { low, high[, log] } (or \"default\")")
    for c in controllers:
        if c in gains_in:
            gains[c] = tuple(_gain(c, k, v, err) for k, v in gains_in[c].items())
        else:
            gains[c] = default_gains(c)
        if not gains[c]:
            raise err("tune.controllers", c, "has no tunable gain")

    spec = TuneSpec(path=str(path), name=name, controllers=tuple(controllers), trials=trials, batch=batch, seed=seed,
                    sampler=sampler, samples=samples, transient_s=transient_s, start_at_defaults=start, metric=metric,
                    fail_value=fail_value, weights=weights, scenarios=tuple(scenarios), quantities=quantities,
                    gains=gains)
    _check_nominal(spec, err)
    return spec


def _training_scenario(s: Mapping[str, Any], where: str, path: str, quantities, err) -> TrainingScenario:
    import tomli_w

    f = s["file"]
    p = Path(f)
    if not p.is_absolute():
        p = Path(os.path.normpath(Path(path).parent / p))
    if not p.is_file():
        raise err(f"{where}.file", f, f"no such file ({p})")
    if p.resolve().parent.name == "paper" and p.resolve().parent.parent.name == "scenarios":
        raise err(f"{where}.file", f, "a paper study: the studies are held out to judge the tuned gains")
    text, base = read_toml(p)
    sets = s["set"]
    data = tomllib.loads(text)
    for k, v in flatten(sets, "", lambda t: False):
        if k.startswith("controller.") or k == "run.mode":
            raise err(f"{where}.set.{k}", v, _RESERVED["controller" if k.startswith("controller.") else k])
        check_key(f"{where}.set.{k}", k, v, err)
        if any(q.key == k for q in quantities):
            raise err(f"{where}.set.{k}", v, "is also varied in [vary]")
        sec, key = k.split(".")
        data.setdefault(sec, {})[key] = v
    data.setdefault("run", {})["mode"] = "lockstep"
    name = s["name"] if s["name"] is not None else data.get("scenario", {}).get("name", p.stem)
    if not isinstance(name, str) or not name or any(c in name for c in "/\\\0"):
        raise err(f"{where}.name", name, "must be a non-empty string without slashes")
    return TrainingScenario(name=name, file=str(p), text=tomli_w.dumps(data))


def _check_nominal(spec: TuneSpec, err) -> None:
    """Every training scenario, with nominal draws, must load for every controller at both ends of its ranges."""
    nominal = {q.key: q.nominal() for q in spec.quantities}
    for i, ts in enumerate(spec.scenarios):
        for c in spec.controllers:
            for end in ("low", "high"):
                gains = {g.name: getattr(g, end) for g in spec.gains[c]}
                try:
                    _scenario(ts, c, gains, nominal)
                except ScenarioError as e:
                    where = f"vary.{e.key}" if e.key in nominal else f"scenario[{i}]"
                    raise err(where, e.value, f"{ts.name} with {c}: {e.key}: {e.reason}") from None


def _scenario_data(ts: TrainingScenario, controller: str, gains: Mapping[str, float],
                   inputs: Mapping[str, Any]) -> dict[str, Any]:
    from hil.scenario import switch_controller

    data = tomllib.loads(ts.text)
    for key, value in inputs.items():
        sec, name = key.split(".")
        data.setdefault(sec, {})[name] = value
    data["controller"] = {**switch_controller(data.get("controller", {}), controller), **dict(gains)}
    return data


def _scenario(ts: TrainingScenario, controller: str, gains: Mapping[str, float], inputs: Mapping[str, Any]):
    from hil.scenario import parse_scenario

    return parse_scenario(_scenario_data(ts, controller, gains, inputs), path=ts.file)


# -- one trial's runs -------------------------------------------------------------------------------

def draws(spec: TuneSpec, trial: int) -> list[dict[str, Any]]:
    """The robots of trial ``trial`` (the same for every controller): samples draws of each quantity."""
    n = (trial + 1) * spec.samples
    cols = {q.key: q.draw(spec.seed, n)[trial * spec.samples:] for q in spec.quantities}
    return [{k: cols[k][j] for k in cols} for j in range(spec.samples)]


def trial_tasks(spec: TuneSpec, controller: str, trial: int, gains: Mapping[str, float],
                out_dir: Path) -> list[dict[str, Any]]:
    """The shared worker's tasks of one trial: every training scenario on every robot of the trial."""
    tasks = []
    for j, inputs in enumerate(draws(spec, trial)):
        for ts in spec.scenarios:
            tasks.append({"key": {"controller": controller, "trial": trial, "scenario": ts.name, "sample": j,
                                  "inputs": inputs},
                          "scenario": _scenario_data(ts, controller, gains, inputs), "path": ts.file,
                          "out_dir": str(out_dir / "runs" / controller / f"{trial:04d}" / f"{ts.name}-{j}"),
                          "in_process": True, "measure": "hil.experiments.table:measure",
                          "measure_args": {"transient_s": spec.transient_s}, "drop_log": True})
    return tasks


def run_objective(spec: TuneSpec, rec: Mapping[str, Any]) -> float:
    """One run's objective: metric + sum(weight x figure); fail_value when it failed or a figure is missing."""
    m = rec.get("metrics") or {}
    if rec.get("status") != "ok":
        return spec.fail_value
    total = 0.0
    for k, w in [(spec.metric, 1.0), *spec.weights.items()]:
        v = m.get(k)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            return spec.fail_value
        total += w * float(v)
    return total


def trial_value(spec: TuneSpec, records: Sequence[Mapping[str, Any]]) -> float:
    return sum(run_objective(spec, r) for r in records) / len(records)


def evaluate(spec: TuneSpec, controller: str, gains: Mapping[str, float], trial: int, out_dir: str | Path, *,
             pool: Pool | None = None) -> float:
    """The objective of ``gains`` on trial ``trial``'s robots (e.g. to compare tuned and default gains)."""
    from .pool import InProcess

    tasks = trial_tasks(spec, controller, trial, gains, Path(out_dir))
    recs = [r for _, r in (pool or InProcess()).results(tasks)]
    return trial_value(spec, recs)


# -- the tuning -------------------------------------------------------------------------------------

@dataclass
class TuneOutcome:
    out_dir: Path
    spec: TuneSpec
    executed_trials: int = 0  # trials evaluated by this call
    best: dict[str, dict[str, Any]] = field(default_factory=dict)  # controller -> {value, trial, gains}
    table_path: Path | None = None
    best_path: Path | None = None
    report_path: Path | None = None
    interrupted: bool = False
    wall_s: float = 0.0


def storage_url(out_dir: Path) -> str:
    return f"sqlite:///{(out_dir / 'optuna.db').resolve()}"


def _quiet_optuna() -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


def _sampler(spec: TuneSpec, controller: str, trial: int):
    import optuna

    seed = zlib.crc32(f"{spec.seed}:{controller}:{trial}".encode())
    if spec.sampler == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, n_startup_trials=0, warn_independent_sampling=False)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=spec.batch)


def _study(spec: TuneSpec, controller: str, storage) :
    import optuna

    study = optuna.create_study(study_name=f"{spec.name}:{controller}", storage=storage, direction="minimize",
                                load_if_exists=True, sampler=_sampler(spec, controller, 0))
    if not study.trials and spec.start_at_defaults:
        start = {g.name: g.default for g in spec.gains[controller]}
        if all(g.low <= g.default <= g.high for g in spec.gains[controller]):
            study.enqueue_trial(start, user_attrs={"start": "defaults"})
    return study


def _storage(out_dir: Path):
    import optuna

    return optuna.storages.RDBStorage(storage_url(out_dir), engine_kwargs={"connect_args": {"timeout": 60}})


def run_tune(spec: TuneSpec, out_dir: str | Path, *, workers: int | None = None, dask: Any = None,
             progress: bool = False, report: bool = True) -> TuneOutcome:
    """Tune every controller of the file to its budget (continuing what DIR's storage holds); write the outputs."""
    import optuna
    from optuna.trial import Trial, TrialState

    _quiet_optuna()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    _check_definition(spec, out)
    storage = _storage(out)
    studies = {c: _study(spec, c, storage) for c in spec.controllers}
    dists = {c: {g.name: g.distribution() for g in spec.gains[c]} for c in spec.controllers}
    runs_per_trial = spec.samples * len(spec.scenarios)
    done = sum(len(_complete(s)) for s in studies.values())
    total = spec.trials * len(spec.controllers)
    outcome = TuneOutcome(out, spec)
    display = Progress(f"tune {spec.name}", total, done=done, enabled=progress, best=True)
    best: dict[str, float] = {c: _best_value(s) for c, s in studies.items()}
    pool: Pool | None = None
    try:
        while True:
            # the round: each controller's unfinished trials (of an interrupted call), else its next batch
            pending: dict[str, list[Trial]] = {}
            for c, study in studies.items():
                known = [t for t in study.get_trials(deepcopy=False) if t.state != TrialState.WAITING]
                running = sorted((t for t in known if t.state == TrialState.RUNNING), key=lambda t: t.number)
                n = len(known)
                if running:  # a batch cut by an interruption: finish it, asking what it still lacks
                    start = running[0].number // spec.batch * spec.batch
                elif n < spec.trials:
                    start = n
                else:
                    continue
                trials = [Trial(study, t._trial_id) for t in running]
                for number in range(n, min(start + spec.batch, spec.trials)):
                    # a sampler per trial, seeded by its number: what it asks depends on the told
                    # trials (the batches before) alone, not on what this process asked before
                    study.sampler = _sampler(spec, c, number)
                    trials.append(study.ask(dists[c]))
                pending[c] = trials
            if not pending:
                break
            tasks, owner = [], []
            for c, trials in pending.items():
                for tr in trials:
                    for task in trial_tasks(spec, c, tr.number, tr.params, out):
                        tasks.append(task)
                        owner.append((c, tr.number))
            if pool is None:
                pool = make_pool(workers=workers, dask=dask, tasks=len(tasks), prefix="ddmr-tune")
                display.start(total - done, f"tune {spec.name}: {total - done} trials to do "
                                            f"({runs_per_trial} runs each) on {pool.label} "
                                            f"({done} of {total} already done)")
            recs: dict[tuple[str, int], list[dict]] = {k: [] for k in owner}
            for i, rec in pool.results(tasks):
                key = owner[i]
                recs[key].append(rec)
                if len(recs[key]) == runs_per_trial:
                    v = trial_value(spec, recs[key])
                    best[key[0]] = min(best[key[0]], v)
                    display.advance(any(r["status"] != "ok" for r in recs[key]), best=_best_text(best))
            for c, trials in pending.items():  # told in trial order: the next batch sees the same history
                for tr in trials:
                    rs = sorted(recs[(c, tr.number)], key=lambda r: (r["key"]["sample"], r["key"]["scenario"]))
                    tr.set_user_attr("runs", [_run_summary(spec, r) for r in rs])
                    studies[c].tell(tr.number, trial_value(spec, rs))
                    outcome.executed_trials += 1
    except KeyboardInterrupt:
        outcome.interrupted = True
        display.note("interrupted: the trials told so far are kept; run the same command to continue")
    finally:
        display.stop()
        if pool is not None:
            pool.close()
    outcome.wall_s = time.monotonic() - t0
    _write_outputs(spec, out, studies, outcome, report)
    return outcome


def _check_definition(spec: TuneSpec, out: Path) -> None:
    """A folder tuned by another definition is refused: its trials would not be this file's."""
    p = out / "tune.json"
    if not p.exists():
        return
    try:
        old = json.loads(p.read_text()).get("definition")
    except (OSError, json.JSONDecodeError):
        return
    new = json.loads(json.dumps(spec.describe()))
    if old is not None and {k: v for k, v in old.items() if k != "tune_file"} != \
            {k: v for k, v in new.items() if k != "tune_file"}:
        raise TuneError(out, "-o", str(out), "holds a tuning of another definition: give another folder "
                                            "(or remove it to start over)")


def _complete(study) -> list:
    from optuna.trial import TrialState

    return [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]


def _best_value(study) -> float:
    vals = [t.value for t in _complete(study)]
    return min(vals) if vals else math.inf


def _best_text(best: Mapping[str, float]) -> str:
    return ", ".join(f"{c} {v:.4g}" for c, v in best.items() if math.isfinite(v)) or "-"


def _run_summary(spec: TuneSpec, rec: Mapping[str, Any]) -> dict[str, Any]:
    m = rec.get("metrics") or {}
    return {"scenario": rec["key"]["scenario"], "sample": rec["key"]["sample"], "inputs": rec["key"]["inputs"],
            "status": rec["status"], "error": rec["error"], "objective": run_objective(spec, rec),
            "figures": {k: m.get(k) for k in (spec.metric, *spec.weights)}, "wall_s": rec.get("wall_s")}


# -- outputs ----------------------------------------------------------------------------------------

def _importances(study) -> dict[str, float] | None:
    import optuna

    if len(_complete(study)) < 3:
        return None
    try:
        imp = optuna.importance.get_param_importances(
            study, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
    except Exception:  # too few or too alike trials for the evaluator
        return None
    return {k: float(v) for k, v in imp.items()}


def _write_outputs(spec: TuneSpec, out: Path, studies: Mapping[str, Any], outcome: TuneOutcome,
                   report: bool) -> None:
    import tomli_w

    rows: list[dict[str, Any]] = []
    per: dict[str, Any] = {}
    for c, study in studies.items():
        complete = _complete(study)
        start = next((t for t in complete if t.user_attrs.get("start") == "defaults"), None)
        if complete:
            b = min(complete, key=lambda t: (t.value, t.number))
            outcome.best[c] = {"value": b.value, "trial": b.number, "gains": dict(b.params)}
        per[c] = {"trials": len(complete), "best": outcome.best.get(c),
                  "start": {"value": start.value, "trial": start.number} if start else None,
                  "defaults": {g.name: g.default for g in spec.gains[c]}, "importances": _importances(study),
                  "values": [t.value for t in sorted(complete, key=lambda t: t.number)]}
        for t in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
            row: dict[str, Any] = {"controller": c, "trial": t.number, "state": t.state.name, "value": t.value,
                                   "start": t.user_attrs.get("start") == "defaults"}
            for g in spec.gains[c]:
                row[f"gain.{g.name}"] = t.params.get(g.name)
            runs = t.user_attrs.get("runs") or []
            for ts in spec.scenarios:
                rs = [r for r in runs if r["scenario"] == ts.name]
                vals = [r["figures"].get(spec.metric) for r in rs if r["status"] == "ok"]
                row[f"{ts.name}.{spec.metric}"] = sum(vals) / len(vals) if vals and all(
                    isinstance(v, (int, float)) for v in vals) else None
            row["failed_runs"] = sum(1 for r in runs if r["status"] != "ok")
            row["wall_s"] = sum(r.get("wall_s") or 0.0 for r in runs)
            rows.append(row)
    gain_cols = [f"gain.{n}" for n in dict.fromkeys(g.name for c in spec.controllers for g in spec.gains[c])]
    cols = ["controller", "trial", "state", "value", "start", *gain_cols,
            *(f"{ts.name}.{spec.metric}" for ts in spec.scenarios), "failed_runs", "wall_s"]
    outcome.table_path = write_csv(out / "trials.csv", rows, cols)

    header = (f"# ddmr-hil tune {spec.path}: the tuned gains, {spec.trials} trials per controller "
              f"(sampler {spec.sampler}, seed {spec.seed}, batch {spec.batch})\n"
              f"# objective, mean over {', '.join(s.name for s in spec.scenarios)} x {spec.samples} robot(s) "
              f"per trial: {spec.objective_text()}\n"
              "# Each [[controller]] table is a scenario's [controller]; judge them on the held-out paper studies:\n"
              f"#   ddmr-hil paper --gains {out / 'best.toml'}\n\n")
    entries = [{"name": c, **outcome.best[c]["gains"]} for c in spec.controllers if c in outcome.best]
    best_path = out / "best.toml"
    best_path.write_text(header + "\n".join("[[controller]]\n" + tomli_w.dumps(e) for e in entries))
    (out / "best").mkdir(exist_ok=True)
    for e in entries:
        (out / "best" / f"{e['name']}.toml").write_text(
            f"# {e['name']} tuned by ddmr-hil tune (see ../best.toml): a scenario fragment\n\n"
            + tomli_w.dumps({"controller": e}))
    outcome.best_path = best_path
    manifest = {"format": FORMAT, "definition": spec.describe(), "out_dir": str(out), "storage": storage_url(out),
                "controllers": per, "wall_s_last_call": round(outcome.wall_s, 2),
                "executed_trials_last_call": outcome.executed_trials}
    (out / "tune.json").write_text(json.dumps(manifest, indent=2, allow_nan=False,
                                              default=lambda v: None) + "\n")
    if report and rows:
        from logs.tune_report import write_tune_report

        outcome.report_path = write_tune_report(out / "tune.json", outcome.table_path, out / "report.html")


def load_gains(path: str | Path, error: Callable[..., Exception] | None = None) -> dict[str, dict[str, Any]]:
    """A best.toml (or a scenario fragment with one [controller] table): {controller: {gain: value}}."""
    from controller.settings import SCHEMAS

    p = Path(path)
    _, data = read_toml(p, TuneError)

    def err(key: str, value: Any, reason: str) -> TuneError:
        return TuneError(p, key, value, reason)

    tables = data.get("controller")
    if isinstance(tables, Mapping):
        tables = [tables]
    if not isinstance(tables, list) or not tables:
        raise err("controller", tables, "no tuned gains: expected [[controller]] tables (DIR/best.toml of "
                                       "ddmr-hil tune) or one [controller] table")
    out: dict[str, dict[str, Any]] = {}
    for i, t in enumerate(tables):
        where = f"controller[{i}]"
        if not isinstance(t, Mapping) or not isinstance(t.get("name"), str):
            raise err(f"{where}.name", t.get("name") if isinstance(t, Mapping) else t, "each table names its controller")
        name = t["name"]
        if name not in SCHEMAS:
            raise err(f"{where}.name", name, f"unknown controller; known: {', '.join(SCHEMAS)}")
        try:
            SCHEMAS[name].parse(t)
        except Exception as e:
            raise err(f"{where}.{getattr(e, 'key', '?')}", getattr(e, "value", None), getattr(e, "reason", str(e))) \
                from None
        out[name] = {k: v for k, v in t.items() if k != "name"}
    return out
