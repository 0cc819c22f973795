"""``ddmr-hil paper``: the seed paper's five studies (section 6), run and judged.

Every study of scenarios/paper/ runs with each controller of its
``[scenario] compare`` list, by default over the full stack (the controller
as its own process on a fresh channel of the default bus, recorded), in
parallel on a process pool. The verdict of each claim comes from the
recorded figures by the rule of ``logs.paper_report`` (stated in its
docstring and in the report). Where a claim does not hold, the sensitivity
studies the TOML lists (``[[scenario.sensitivity]]``) run in-process (and a
sweep marked ``always = true`` runs whatever the verdict: the operator
sensitivity, values named rather than numbers, which says whether a verdict
rests on the approximation of D^alpha): the
in-process transport calls the same controller node through the same CAN
frame and MAVLink encodings in lockstep, so it gives bit-identical torques
and states (hil.runner), only faster.

Writes DIR/<study>/<controller>/run.mcap, DIR/summary.json and
DIR/report.html. Exit status 0 when every run completed (whatever the
verdicts), 1 when a run failed (named on stderr), 2 for bad input.

A shortened study (--duration, --quick) keeps its structure: event times
and the concentric trajectory's switch period scale with
duration / original duration, so every event still falls inside the run.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import sys
import time
import tomllib
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ddmr_errors as _errors
from hil.resources import packaged
from hil.scenario import Scenario, ScenarioError, parse_scenario

STUDIES_DIR = packaged("scenarios", "paper")  # shipped with the package (hil.resources)
QUICK_DURATION = 30.0
EXIT_RUN_FAILED = _errors.EXIT_RUN_FAILED

__all__ = ["Study", "add_parser", "controller_variant", "load_studies", "run", "run_studies", "shorten", "with_value"]


@dataclass
class Study:
    id: str              # "6.1", "6.4a": from the file name 6_1_..., 6_4a_...
    path: Path
    data: dict[str, Any]  # the TOML, as parsed
    scenario: Scenario
    claim: str
    compare: list[str]
    verdict: dict[str, Any]
    sensitivity: list[dict[str, Any]] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.scenario.name


def _study_id(path: Path) -> str:
    m = re.match(r"^(\d+)_(\d+[a-z]?)_", path.name)
    return f"{m.group(1)}.{m.group(2)}" if m else path.stem


def _err(path: Path, key: str, value: Any, reason: str) -> ScenarioError:
    return ScenarioError(path, key, value, reason)


def load_study(path: str | Path) -> Study:
    """One study file: the scenario plus its claim, compare list, verdict and sensitivity tables."""
    from controller.settings import SCHEMAS
    from logs.paper_report import study_thresholds

    p = Path(path)
    try:
        text = p.read_text()
        data = tomllib.loads(text)
    except FileNotFoundError:
        raise _err(p, "<file>", str(p), "no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise _err(p, "<toml>", None, f"not valid TOML: {e}") from None
    sc = parse_scenario(data, path=str(p), text=text)
    meta = data.get("scenario", {})
    claim = meta.get("claim")
    if not isinstance(claim, str) or not claim.strip():
        raise _err(p, "scenario.claim", claim, "every paper study states its claim in one sentence")
    compare = meta.get("compare")
    if not isinstance(compare, list) or not compare or not all(isinstance(c, str) for c in compare):
        raise _err(p, "scenario.compare", compare, "must be a non-empty list of controller names")
    for c in compare:
        if c not in SCHEMAS:
            raise _err(p, "scenario.compare", c, f"unknown controller; known: {', '.join(SCHEMAS)}")
    verdict = meta.get("verdict", {})
    if not isinstance(verdict, dict):
        raise _err(p, "scenario.verdict", verdict, "must be a table")
    try:
        study_thresholds(verdict)
    except ValueError as e:
        raise _err(p, "scenario.verdict", verdict, str(e)) from None
    sens = meta.get("sensitivity", [])
    if not isinstance(sens, list):
        raise _err(p, "scenario.sensitivity", sens, "must be an array of tables ([[scenario.sensitivity]])")
    for i, sw in enumerate(sens):
        where = f"scenario.sensitivity[{i}]"
        if not isinstance(sw, dict):
            raise _err(p, where, sw, "must be a table")
        keys, values = sw.get("keys"), sw.get("values")
        if not isinstance(keys, list) or not keys or not all(isinstance(k, str) and k.count(".") == 1 for k in keys):
            raise _err(p, f"{where}.keys", keys, 'must be a list of "section.key" names, e.g. ["controller.k2"]')
        if not isinstance(values, list) or not values or not (
                all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
                or all(isinstance(v, str) and v for v in values)):
            raise _err(p, f"{where}.values", values,
                       "must be a non-empty list of numbers, or of names (e.g. fractional_method)")
        if "always" in sw and not isinstance(sw["always"], bool):
            raise _err(p, f"{where}.always", sw["always"], "must be true or false")
        for v in values:  # each value must make a valid scenario for the subject
            try:
                with_value(controller_variant(data, compare[0]), keys, v, path=str(p))
            except ScenarioError as e:
                raise _err(p, f"{where}.values", v, f"makes an invalid scenario: {e.key} = {e.value!r}: {e.reason}") from None
    return Study(id=_study_id(p), path=p, data=data, scenario=sc, claim=claim.strip(), compare=list(compare),
                 verdict=verdict, sensitivity=sens)


def load_studies(directory: str | Path = STUDIES_DIR, only: list[str] | None = None) -> list[Study]:
    """Every *.toml of ``directory`` in file-name order; ``only``: ids ("6.3") or names to keep."""
    d = Path(directory)
    files = sorted(d.glob("*.toml"))
    if not files:
        raise _err(d, "<directory>", str(d), "holds no study (*.toml)")
    studies = [load_study(f) for f in files]
    if only:
        known = {s.id for s in studies} | {s.name for s in studies}
        for o in only:
            if o not in known:
                raise _err(d, "--only", o, f"no such study; known: {', '.join(s.id for s in studies)}")
        studies = [s for s in studies if s.id in only or s.name in only]
    return studies


def controller_variant(data: dict[str, Any], controller: str) -> dict[str, Any]:
    """The study's TOML data with another controller, keeping the settings that controller knows
    (as Scenario.with_overrides does)."""
    from hil.scenario import switch_controller

    out = tomllib.loads(_dumps(data))  # a deep copy
    out["controller"] = switch_controller(out.get("controller", {}), controller)
    return out


def shorten(data: dict[str, Any], duration: float) -> dict[str, Any]:
    """The study's data shortened to ``duration`` s, with its event times and the concentric
    trajectory's switch period scaled by duration / original duration."""
    from controller import make_trajectory

    out = tomllib.loads(_dumps(data))
    run = out.setdefault("run", {})
    original = float(run.get("duration", 120.0))
    factor = duration / original
    run["duration"] = float(duration)
    for ev in out.get("events", []):
        ev["t"] = float(ev["t"]) * factor
    traj = out.get("trajectory", {})
    if traj.get("kind") == "concentric":
        params = {k: v for k, v in traj.items() if k != "kind"}
        traj["switch_period"] = float(make_trajectory("concentric", params).settings["switch_period"]) * factor
    return out


def with_value(data: dict[str, Any], keys: list[str], value: float, *, path: str) -> Scenario:
    """The scenario with each "section.key" of ``keys`` set to ``value`` (ScenarioError if invalid)."""
    out = tomllib.loads(_dumps(data))
    for key in keys:
        sec, name = key.split(".")
        out.setdefault(sec, {})[name] = value
    return parse_scenario(out, path=path, text=_dumps(out))


def _fmt(value: Any) -> str:
    """A sweep value in names and progress lines: numbers as %g, names as they are."""
    return f"{value:g}" if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def _dumps(data: dict[str, Any]) -> str:
    import tomli_w

    return tomli_w.dumps(data)


def _value_in(sc: Scenario, key: str) -> float | None:
    """The value ``key`` has in the scenario (the controller's default when the file leaves it out)."""
    from controller.settings import SCHEMAS

    sec, name = key.split(".")
    table = {"controller": sc.controller, "noise": sc.noise, "disturbance": sc.disturbance, "plant": sc.plant,
             "trajectory": sc.trajectory, "run": {"duration": sc.duration, "control_period": sc.control_period},
             "start": sc.start}.get(sec, {})
    if name in table:
        return table[name]
    if sec == "controller":
        try:
            return SCHEMAS[sc.controller_name].param(name).default
        except Exception:
            return None
    return None


# ------------------------------------------------------------------ one run, in a worker process

def _run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Run one scenario and compute its metrics (in a pool worker). Never raises."""
    from hil.runner import run_scenario
    from logs.paper_report import study_metrics

    t0 = time.perf_counter()
    out = {"study": task["study"], "controller": task["controller"], "value": task.get("value"),
           "sweep": task.get("sweep"), "sweep_keys": task.get("sweep_keys"), "ok": False, "error": None, "mcap": None,
           "transport": "in-process" if task["in_process"] else "process", "wall_time_s": None, "metrics": None}
    try:
        sc = parse_scenario(task["data"], path=task["path"], text=_dumps(task["data"]))
        res = run_scenario(sc, out_dir=task["out_dir"], in_process=task["in_process"], gcs="none", report=False)
        out["wall_time_s"] = res.wall_time
        out["mcap"] = str(res.mcap_path) if res.mcap_path else None
        if not res.ok:
            out["error"] = res.error
        elif res.mcap_path is None:
            out["error"] = "no recording"
        else:
            out["metrics"] = study_metrics(res.mcap_path, task["thresholds"])
            out["ok"] = True
        if task.get("drop_log") and res.mcap_path is not None:
            shutil.rmtree(task["out_dir"], ignore_errors=True)
            out["mcap"] = None
    except Exception as e:  # a worker reports, the parent decides
        out["error"] = f"{type(e).__name__}: {e}"
    if out["wall_time_s"] is None:
        out["wall_time_s"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------ the pool and its progress display

class _Progress:
    """rich.progress on a terminal; one line per finished run otherwise."""

    def __init__(self, total: int, label: str):
        self.total, self.done, self.label = total, 0, label
        self.t0 = time.monotonic()
        self.live = sys.stderr.isatty()
        self.bar = None
        if self.live:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("runs"), TimeElapsedColumn(), console=Console(stderr=True))
            self.task = self.bar.add_task(label, total=total)
            self.bar.start()

    def advance(self, text: str) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done)
            self.bar.console.print(text, markup=False, highlight=False)
        else:
            print(f"[{self.done}/{self.total} {time.monotonic() - self.t0:6.1f} s] {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _preload() -> None:
    """Import what the workers run before forking them: every worker then runs the same code,
    even if the files change on disk during a long run."""
    import hil.canbus.spec
    import hil.mavlink
    import hil.runner  # noqa: F401
    import logs.paper_report
    import logs.recorder  # noqa: F401


def _pool_map(tasks: list[dict[str, Any]], jobs: int, label: str) -> list[dict[str, Any]]:
    if not tasks:
        return []
    _preload()
    progress = _Progress(len(tasks), label)
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    try:
        with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(tasks)))) as pool:
            futures: dict[Future, int] = {pool.submit(_run_one, t): i for i, t in enumerate(tasks)}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    i = futures[f]
                    try:
                        r = f.result()
                    except Exception as e:  # the worker itself died
                        t = tasks[i]
                        r = {"study": t["study"], "controller": t["controller"], "value": t.get("value"),
                             "sweep": t.get("sweep"), "sweep_keys": t.get("sweep_keys"), "ok": False, "error": f"worker failed: {e}", "mcap": None,
                             "transport": "in-process" if t["in_process"] else "process",
                             "wall_time_s": None, "metrics": None}
                    results[i] = r
                    what = f"{r['study']} {r['controller']}" + (
                        f" {r['sweep_keys']}={_fmt(r['value'])}" if r.get("sweep") is not None else "")
                    status = "ok" if r["ok"] else f"FAILED: {r['error']}"
                    progress.advance(f"{what}: {status} ({r['wall_time_s']:.1f} s)" if r["wall_time_s"] else f"{what}: {status}")
    finally:
        progress.close()
    return [r for r in results if r is not None]


# ------------------------------------------------------------------ what the figures rest on

def rests_on(control_period: float = 0.01) -> list[str]:
    """The approximations and tolerances a verdict's figures rest on, with the values in force
    (controller defaults, the DBC's scalings, the rule's thresholds), for the report."""
    from controller.fractional import operator_summary
    from controller.settings import SCHEMAS
    from hil.frames import FrameCodec
    from logs.paper_report import DEFAULT_THRESHOLDS as TH

    d = SCHEMAS["fo-sta-ac"].defaults()
    db = FrameCodec().db
    tq = db.get_message_by_name("TorqueCommand").get_signal_by_name("tau_L").scale
    om = db.get_message_by_name("WheelFeedback").get_signal_by_name("omega_L").scale
    r, track = d["r"], d["L"]
    return [
        f"D^alpha: {operator_summary(d, control_period)}; the Grunwald-Letnikov sum itself is first order in h "
        f"(h = {control_period:g} s). Each fractional study's operator sensitivity gives the verdict with the exact "
        "sum (gl-full), the default (gl-soe), the 10 s short memory (gl-short) and Oustaloup's filter.",
        f"Switching laws: s_hat = s / max(|s|, eps) with eps = {d['eps']:g} (errata 7), in -k1 |s|^mu s_hat "
        f"(mu = {d['mu']:g}) and the integrator's -k2 s_hat; no sign smoothing by default (boundary_layer = "
        f"{str(d['boundary_layer']).lower()}; with it on, s / max(|s|, {d['boundary_width']:g})). With so small "
        "an eps the law is the discontinuous one: FO-STA-AC settles into a period-2 chattering at the control "
        "rate (controller/inner.py), which the steady-state errors include; the torque total variation "
        "of each study measures it.",
        f"Steady state: every RMSE_ss and max_ss leaves out the first {TH['transient_s']:g} s and, after each jump "
        f"of the reference, min({TH['transient_s']:g} s, half the time to the next jump); \"lower error\" needs "
        f"an RMSE_ss lower by more than {TH['rmse_margin'] * 100:.0f} % and a max_ss not worse by more than "
        f"{TH['max_tolerance'] * 100:.0f} %.",
        f"CAN quantisation: torques are sent in steps of {tq:g} N m and wheel speeds in steps of {om:g} rad/s "
        f"(hil/ddmr.dbc): v and w as the controller sees them move in steps of r {om:g} / 2 = {r * om / 2:.3g} m/s "
        f"and r {om:g} / L = {r * om / track:.3g} rad/s (r = {r:g} m, L = {track:g} m).",
        "Pose: MAVLink ODOMETRY carries positions as float32 (about 2.4e-7 m resolution at 2 m from the origin).",
        "Sensitivity of the chattering loop: a perturbation of D^alpha of 1e-10 (gl-soe against gl-full, equal to "
        "that level for the first 12.8 s of 6.3) grew to 1e-5 m by 6.3's friction change and left 1.05 against "
        "1.08 mm RMSE after it: figures are reproducible bit for bit, but a difference of a few percent between "
        "two operators or fits in a study with events is this sensitivity, not accuracy.",
    ]


# ------------------------------------------------------------------ the whole command

def run_studies(studies: list[Study], out_dir: str | Path, *, jobs: int | None = None, duration: float | None = None,
                in_process: bool = False, sensitivity: str = "auto", keep_sensitivity_logs: bool = False,
                log: Callable[[str], None] | None = None) -> tuple[list[dict[str, Any]], list[str]]:
    """Run, judge and report every study; returns (evaluated studies, names of failed runs).

    sensitivity: "auto" runs a study's sweeps when its verdict is not
    "holds" (and a sweep marked ``always = true`` whatever the verdict: the
    operator sensitivity, which says what a verdict rests on), "all" every
    sweep, "none" none.
    """
    from logs.paper_report import judge_study, study_thresholds, write_paper_report

    if sensitivity not in ("auto", "all", "none"):
        raise ValueError(f"sensitivity = {sensitivity!r}: must be auto, all or none")
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    jobs = jobs or os.cpu_count() or 1
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()

    def base_data(st: Study) -> dict[str, Any]:
        return shorten(st.data, duration) if duration is not None else st.data

    tasks = []
    for st in studies:
        th = study_thresholds(st.verdict)
        for c in st.compare:
            tasks.append({"study": st.id, "controller": c, "data": controller_variant(base_data(st), c),
                          "path": str(st.path), "out_dir": str(out / st.name / c), "in_process": in_process,
                          "thresholds": th})
    log(f"paper: {len(studies)} studies, {len(tasks)} runs "
        f"({'in-process' if in_process else 'controller as its own process on the default bus'}), {jobs} jobs")
    results = _pool_map(tasks, jobs, "paper studies")
    t_main = time.monotonic() - t_start

    evaluated: list[dict[str, Any]] = []
    for st in studies:
        runs = {r["controller"]: r for r in results if r["study"] == st.id}
        entry = {"id": st.id, "name": st.name, "file": str(st.path), "claim": st.claim, "compare": st.compare,
                 "duration_s": float(base_data(st).get("run", {}).get("duration", st.scenario.duration)),
                 "runs": {c: {k: runs[c][k] for k in ("ok", "error", "mcap", "transport", "wall_time_s", "metrics")}
                          for c in st.compare if c in runs}}
        try:
            entry["judgement"] = judge_study(st.verdict, st.compare,
                                             {c: r.get("metrics") for c, r in entry["runs"].items()})
        except ValueError as e:
            raise _err(st.path, "scenario.verdict", st.verdict, str(e)) from None
        evaluated.append(entry)

    # sensitivity studies, in-process
    sweep_tasks = []
    for st, entry in zip(studies, evaluated):
        not_holding = entry["judgement"]["verdict"] != "holds"
        sweeps = [sw for sw in st.sensitivity
                  if sensitivity == "all" or (sensitivity == "auto" and (not_holding or sw.get("always")))]
        if not sweeps:
            continue
        entry["sensitivity"] = []
        th = study_thresholds(st.verdict)
        for i, sw in enumerate(sweeps):
            label = sw.get("label") or ", ".join(sw["keys"])
            entry["sensitivity"].append({"label": label, "keys": sw["keys"], "values": sw["values"],
                                         "why": sw.get("why", ""), "paper_value": _value_in(st.scenario, sw["keys"][0]),
                                         "points": [], "verdicts": {}})
            for c in st.compare:
                from controller.settings import SCHEMAS

                if any(k.startswith("controller.") and k.split(".")[1] not in SCHEMAS[c].names() for k in sw["keys"]):
                    # a gain this controller does not have: the sweep cannot change it, so its
                    # study run stands at every value (the verdicts still compare both)
                    study_run = entry["runs"].get(c) or {}
                    for v in sw["values"]:
                        entry["sensitivity"][-1]["points"].append(
                            {"controller": c, "value": v, "ok": bool(study_run.get("ok")),
                             "error": study_run.get("error"), "wall_time_s": 0.0,
                             "metrics": study_run.get("metrics"), "mcap": study_run.get("mcap"),
                             "from_study_run": True})
                    continue
                for v in sw["values"]:
                    data = controller_variant(base_data(st), c)
                    for key in sw["keys"]:
                        sec, name = key.split(".")
                        data.setdefault(sec, {})[name] = v
                    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{'+'.join(sw['keys'])}={_fmt(v)}")
                    sweep_tasks.append({"study": st.id, "controller": c, "data": data, "path": str(st.path),
                                        "out_dir": str(out / st.name / "sensitivity" / safe / c), "in_process": True,
                                        "thresholds": th, "value": v, "sweep": label, "sweep_index": i,
                                        "sweep_keys": "+".join(sw["keys"]),
                                        "drop_log": not keep_sensitivity_logs})
    if sweep_tasks:
        log(f"paper: {len(sweep_tasks)} sensitivity runs (in-process)")
    sweep_results = _pool_map(sweep_tasks, jobs, "sensitivity")
    for task, r in zip(sweep_tasks, sweep_results):
        entry = next(e for e in evaluated if e["id"] == task["study"])
        entry["sensitivity"][task["sweep_index"]]["points"].append(
            {"controller": r["controller"], "value": r["value"], "ok": r["ok"], "error": r["error"],
             "wall_time_s": r["wall_time_s"], "metrics": r["metrics"], "mcap": r["mcap"]})
    if not keep_sensitivity_logs:  # the run folders went with their logs; drop the empty tree
        for st in studies:
            tree = out / st.name / "sensitivity"
            if tree.is_dir() and not any(p.is_file() for p in tree.rglob("*")):
                shutil.rmtree(tree, ignore_errors=True)
    for st, entry in zip(studies, evaluated):
        for sw in entry.get("sensitivity", []):
            # the subject first, as in the study's compare list (tables and plots follow this order)
            sw["points"].sort(key=lambda p: (st.compare.index(p["controller"]), sw["values"].index(p["value"])))
            for v in sw["values"]:
                by_ctrl = {p["controller"]: p["metrics"] for p in sw["points"] if p["value"] == v}
                if all(c in by_ctrl for c in st.compare):
                    sw["verdicts"][repr(v)] = judge_study(st.verdict, st.compare, by_ctrl)

    failed = [f"{r['study']} {r['controller']}" + (f" ({r['sweep_keys']} = {_fmt(r['value'])})" if r.get("sweep") else "")
              + f": {r['error']}" for r in results + sweep_results if not r["ok"]]
    wall = time.monotonic() - t_start
    main_runs = [r for r in results if r["ok"]]
    meta = {
        "transport": "in-process (controller called through the same frame and pose encodings)" if in_process
        else "full stack: controller as its own OS process on a fresh channel of the default bus (socket:), lockstep",
        "duration_s": duration if duration is not None else "as in each study file (120 s)",
        "shortened": duration is not None,
        "runs": len(tasks), "sensitivity_runs": len(sweep_tasks), "jobs": jobs,
        "wall_time_s": round(wall, 2), "wall_time_studies_s": round(t_main, 2),
        "run_wall_time_sum_s": round(sum(r["wall_time_s"] or 0.0 for r in main_runs), 2),
        "failed_runs": failed,
        "rests_on": rests_on(studies[0].scenario.control_period if studies else 0.01),
        "notes": [
            "Sensitivity runs are in-process: hil.runner's in-process transport calls the same controller node "
            "through the same CAN frame and MAVLink pose encodings, in lockstep, and gives bit-identical torques "
            "and states to the full stack (hil.runner); only the transport's cost differs.",
            *(["Shortened studies: event times and the concentric switch period are scaled by "
               "duration / original duration."] if duration is not None else []),
        ],
    }
    write_paper_report(evaluated, out, meta)
    return evaluated, failed


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "paper", help="reproduce the seed paper's five studies (section 6) and judge each claim",
        description="Run every study of scenarios/paper/ with each controller it compares (full stack by default, "
                    "in parallel), write DIR/summary.json and DIR/report.html with a verdict per claim.")
    p.add_argument("-o", "--out", default="out/paper", help="output folder (default out/paper)")
    p.add_argument("--jobs", type=int, default=os.cpu_count(), help="parallel runs (default: the machine's cores)")
    p.add_argument("--duration", type=float, help="shorten every study to this many s of sim time "
                   "(event times scale with it)")
    p.add_argument("--quick", action="store_true", help=f"shortened studies: --duration {QUICK_DURATION:g}")
    p.add_argument("--in-process", action="store_true", help="call the controllers in-process (same numbers, faster)")
    p.add_argument("--only", action="append", metavar="STUDY", help="run only this study (id like 6.3, or name); repeatable")
    p.add_argument("--sensitivity", choices=("auto", "all", "none"), default="auto",
                   help="sensitivity studies: where a claim does not hold, plus the sweeps marked always (auto, "
                        "default), every sweep (all), or none")
    p.add_argument("--keep-sensitivity-logs", action="store_true", help="keep the sensitivity runs' MCAP files")
    p.add_argument("--studies", default=str(STUDIES_DIR), help=argparse.SUPPRESS)
    p.set_defaults(handler=run)


def run(args) -> int:
    duration = args.duration
    if duration is None and args.quick:
        duration = QUICK_DURATION
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise ScenarioError(None, "--duration", duration, "must be > 0 s")
    if args.jobs is not None and args.jobs < 1:
        raise ScenarioError(None, "--jobs", args.jobs, "must be >= 1")
    studies = load_studies(args.studies, args.only)
    evaluated, failed = run_studies(studies, args.out, jobs=args.jobs, duration=duration, in_process=args.in_process,
                                    sensitivity=args.sensitivity, keep_sensitivity_logs=args.keep_sensitivity_logs)
    for e in evaluated:
        print(f"{e['id']:5s} {e['judgement']['verdict']:14s} {e['claim']}")
    out = Path(args.out)
    print(f"summary: {out / 'summary.json'}")
    print(f"report: {out / 'report.html'}")
    if failed:
        for f in failed:
            print(f"ddmr-hil paper: run failed: {f}", file=sys.stderr)
        return EXIT_RUN_FAILED
    return 0
