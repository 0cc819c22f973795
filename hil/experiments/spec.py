"""The sweep file: its keys, its distributions and their validation (``ddmr-hil sweep``'s input).

The format is described in hil/sweep.py; its keys are declared here (``SWEEP``, ``DISTRIBUTION_SECTIONS``)
with controller.params and documented from the declarations in docs/sweep.md. SweepError names the file,
the key and the value.
"""
from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator, Mapping

from controller.params import REQUIRED, Param, Section, unknown_key_reason
from ddmr_errors import FileKeyError
from hil.scenario import TABLES, ScenarioError, read_toml, standard_deviation_rule

from .sampling import sample_data
from .table import METRIC_COLUMNS

FORMAT = "ddmr-hil-sweep/1"
DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "uniform": ("low", "high"), "normal": ("mean", "std"), "integers": ("low", "high"), "list": ("values",)}
RANDOM = ("uniform", "normal", "integers")
VARIABLE_SECTIONS = tuple(t for t in TABLES if t not in ("events", "faults"))  # arrays of tables: not one key
# keys a sweep sets itself: the controller comes from sweep.controllers, and
# lockstep is what makes a sample repeatable over the full stack
RESERVED_KEYS = {"controller.name": "list controllers in sweep.controllers",
                 "run.mode": "sweeps run in lockstep, so every sample re-runs to the same numbers"}
# Figures of logs.metrics.compute_metrics kept in the table (dotted = nested);
# per-event recovery times are added as events[i].recovery_time_s.
_TOP_SECTIONS = ("sweep", "fixed", "vary")

__all__ = ["FORMAT", "METRIC_COLUMNS", "Quantity", "Sample", "SweepError", "SweepOutcome", "SweepSpec",
           "add_parser", "load_sweep", "make_samples", "parse_sweep", "run", "run_sample", "run_sweep"]


class SweepError(FileKeyError):
    """A sweep file (or output folder) that cannot run: names the file, the key and the value."""

    unnamed = "<sweep>"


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



def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file; SweepError names the file, the key and the value."""
    p = Path(path)
    _, data = read_toml(p, SweepError)
    return parse_sweep(data, path=str(p))


def flatten(table: Mapping[str, Any], prefix: str, is_leaf) -> Iterator[tuple[str, Any]]:
    # both `"plant.m" = ...` and TOML dotted keys `plant.m = ...` name the key plant.m
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, Mapping) and not is_leaf(v):
            yield from flatten(v, key, is_leaf)
        else:
            yield key, v


def check_key(where: str, key: str, value: Any, err) -> tuple[str, str]:
    parts = key.split(".")
    if len(parts) != 2 or not all(parts):
        raise err(where, value, "name a scenario key as section.key, e.g. plant.m (events cannot be varied)")
    if parts[0] not in VARIABLE_SECTIONS:
        raise err(where, value, f"unknown scenario section {parts[0]!r}; known: {', '.join(VARIABLE_SECTIONS)}")
    if key in RESERVED_KEYS:
        raise err(where, value, RESERVED_KEYS[key])
    return parts[0], parts[1]


def _check_above_low(tbl: dict[str, Any], err, dot: str) -> None:
    whole = isinstance(tbl["low"], int) and isinstance(tbl["high"], int)
    if (tbl["high"] < tbl["low"]) if whole else not (tbl["high"] > tbl["low"]):
        raise err(f"{dot}high", tbl["high"], f"must be {'>=' if whole else '>'} low = {tbl['low']}")


def _distribution(dist: str, doc: str, *params: Param, checks=()) -> Section:
    needs = ", ".join(p.name for p in params)
    return Section(dist, (Param("dist", str, REQUIRED, "the distribution", choices=tuple(DISTRIBUTIONS)),
                          *(replace(p, missing=f"a {dist} quantity needs {needs}") for p in params)),
                   doc, checks, noun=f"key for {dist}")


DISTRIBUTION_SECTIONS: dict[str, Section] = {
    "uniform": _distribution("uniform", "uniform on [low, high]: drawn `samples` times",
                             Param("low", float, REQUIRED, "lower end"),
                             Param("high", float, REQUIRED, "upper end (> low)"), checks=(_check_above_low,)),
    "normal": _distribution("normal", "normal: drawn `samples` times",
                            Param("mean", float, REQUIRED, "mean"),
                            Param("std", float, REQUIRED, "standard deviation", lo=0.0, rule=standard_deviation_rule)),
    "integers": _distribution("integers", "whole numbers from low to high, both included: drawn `samples` times",
                              Param("low", int, REQUIRED, "lowest"),
                              Param("high", int, REQUIRED, "highest (>= low)"), checks=(_check_above_low,)),
    "list": _distribution("list", "a grid: every value, each with the same random draws (full factorial)",
                          Param("values", list, REQUIRED, "the values: numbers, strings or true/false",
                                min_items=1)),
}
assert tuple(DISTRIBUTION_SECTIONS) == tuple(DISTRIBUTIONS)


def parse_quantity(key: str, spec: Any, err) -> Quantity:
    where = f"vary.{key}"
    check_key(where, key, spec, err)
    if not isinstance(spec, Mapping):
        raise err(where, spec, 'must be a table, e.g. { dist = "uniform", low = 1.0, high = 2.0 }')
    dist = spec.get("dist")
    if dist not in DISTRIBUTIONS:
        raise err(f"{where}.dist", dist, f"must be one of {', '.join(DISTRIBUTIONS)}")
    params = DISTRIBUTION_SECTIONS[dist].validate(spec, err, where)
    del params["dist"]
    for i, v in enumerate(params.get("values", ())):
        if isinstance(v, (list, dict)):
            raise err(f"{where}.values[{i}]", v, "must be a number, a string or true/false")
        if isinstance(v, float) and not math.isfinite(v):
            raise err(f"{where}.values[{i}]", v, "must be a finite number")
    return Quantity(key, dist, params)


def _name_rule(name: str) -> str | None:
    return "must be a non-empty string without slashes" if not name or any(c in name for c in "/\\\0") else None


def _scenario_rule(path: str) -> str | None:
    return None if path else "must be a path (relative to the sweep file)"


def _rank_rule(figure: str) -> str | None:
    return None if figure in METRIC_COLUMNS else f"unknown figure; known: {', '.join(METRIC_COLUMNS)}"


def _check_controllers(sw: dict[str, Any], err, dot: str) -> None:
    c = sw["controllers"]
    if c is not None and len(set(c)) != len(c):
        raise err(f"{dot}controllers", c, "lists a controller twice")


SWEEP = Section("sweep", (
    Param("name", str, None, "the sweep's name (out/sweep-<name>)", rule=_name_rule, doc_default="the file's stem"),
    Param("scenario", str, REQUIRED, "the base scenario file, relative to this file", rule=_scenario_rule,
          missing="name the base scenario file"),
    Param("controllers", list, None, "the controllers to compare (or one name)", item=str, min_items=1,
          doc_default="the base scenario's controller"),
    Param("samples", int, None, "random draws per grid cell: required with a random quantity; 1 with grids only",
          lo=1, doc_default="1 (grids only)"),
    Param("seed", int, 0, "seed of every random quantity's generator, with crc32 of its key", lo=0),
    Param("rank_by", str, "position_rmse_m", "the figure of the results table that ranks the worst runs "
          "(the largest are the worst)", rule=_rank_rule),
    Param("keep_worst", int, 3, "run logs (MCAP) kept per controller, the worst by rank_by", lo=0),
    Param("transient_s", float, 10.0, "left out of the _ss (steady-state) figures", "s", lo=0.0),
), "the base scenario, the controllers and the draws", (_check_controllers,))
OPEN_SECTIONS = {"fixed": "section.key = value: a scenario key set in every sample (events cannot be set)",
                 "vary": "section.key = { dist = ... }: a scenario key and its distribution (tables below)"}


def parse_sweep(data: Mapping[str, Any], *, path: str = "<sweep>") -> SweepSpec:
    """Validate a parsed sweep file: its own keys, then the base scenario with nominal values."""
    from hil.scenario import load_scenario

    def err(key: str, value: Any, reason: str) -> SweepError:
        return SweepError(path, key, value, reason)

    for sec in data:
        if sec not in _TOP_SECTIONS:
            raise err(sec, data[sec], unknown_key_reason(sec, _TOP_SECTIONS, "section"))
        if not isinstance(data[sec], Mapping):
            raise err(sec, data[sec], "must be a table")
    sw = dict(data.get("sweep", {}))
    if isinstance(sw.get("controllers"), str):
        sw["controllers"] = [sw["controllers"]]
    sw = SWEEP.validate(sw, err)
    scenario_path = Path(sw["scenario"])
    if not scenario_path.is_absolute():
        scenario_path = Path(os.path.normpath(Path(path).parent / scenario_path))
    if not scenario_path.is_file():
        raise err("sweep.scenario", sw["scenario"], f"no such file ({scenario_path})")
    base = load_scenario(scenario_path)  # its own errors name the scenario file

    name = sw["name"] if sw["name"] is not None else Path(path).stem
    controllers = sw["controllers"] or [base.controller_name]

    quantities = tuple(parse_quantity(k, v, err) for k, v in
                       flatten(data.get("vary", {}), "", lambda t: "dist" in t))
    if not quantities:
        raise err("vary", data.get("vary", {}), "nothing varied: give at least one section.key = { dist = ... }")
    fixed: dict[str, Any] = {}
    for k, v in flatten(data.get("fixed", {}), "", lambda t: False):
        check_key(f"fixed.{k}", k, v, err)
        fixed[k] = v
    for q in quantities:
        if q.key in fixed:
            raise err(f"fixed.{q.key}", fixed[q.key], "is also varied in [vary]")

    random_qs = [q for q in quantities if q.is_random]
    samples = sw["samples"]
    if samples is not None:
        if not random_qs and samples != 1:
            raise err("sweep.samples", samples, "only grid (list) quantities: every draw would be the same run; "
                      "leave samples out or set it to 1")
    elif random_qs:
        raise err("sweep.samples", None, f"missing: how many draws of {', '.join(q.key for q in random_qs)}")
    else:
        samples = 1

    spec = SweepSpec(path=str(path), name=name, scenario_path=str(scenario_path), base_text=base.text,
                     base_controller=base.controller_name, controllers=tuple(controllers), samples=int(samples),
                     seed=int(sw["seed"]), quantities=quantities, fixed=fixed, rank_by=sw["rank_by"],
                     keep_worst=int(sw["keep_worst"]), transient_s=sw["transient_s"])
    _check_nominal(spec, err)
    return spec


def _check_nominal(spec: SweepSpec, err) -> None:
    """The base with nominal values must pass the scenario loader, for every controller."""
    from hil.scenario import parse_scenario

    nominal = {q.key: q.nominal() for q in spec.quantities}
    data = sample_data(spec, nominal, "nominal")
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


