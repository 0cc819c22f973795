"""The seed paper's five studies (section 6): verdict rule, summary.json, report.html.

This module reads MCAP files and metrics; it never sees a live plant or
controller. ``hil.paper`` runs the studies and hands over the paths of the
recordings (and, for the sensitivity studies, metrics computed from theirs).

Verdict rule
------------
Each study names, in its TOML's ``[scenario.verdict]`` table, the checks its
claim consists of; the *subject* is the first controller of ``compare``
(FO-STA-AC). Every figure comes from ``logs.metrics.compute_metrics`` of the
run's MCAP file (plus the few windowed figures of :func:`paper_figures`, from
the same file). The thresholds are DEFAULT_THRESHOLDS, overridable per study
in the same table.

- ``lower_error_than = "<baseline>"``: *holds* when the subject's
  steady-state position RMSE (``position_rmse_ss_m``: samples at least
  ``transient_s`` after the start and after each jump of the reference) is lower than the baseline's by more than ``rmse_margin``
  (10 %) AND its steady-state max error (``position_max_ss_m``) is not worse
  by more than ``max_tolerance`` (25 %); *partly* when the RMSE is lower by
  the margin but the max error is worse by more than the tolerance; *does
  not hold* otherwise (an RMSE within the margin is not "lower").
- ``recovers = true``: for every scenario event, (a) "comes back": the
  event's ``recovery_time_s`` (error back inside ``recovery_band_m``, 1 cm,
  and staying there) is finite and at most ``recovery_bound_s`` (20 s);
  (b) "back to its accuracy before the event": the RMS error over the last
  ``settle_window_s`` (10 s) of the post-event window is at most
  ``settle_factor`` (1.5) x the RMSE of the window before the event, plus
  ``settle_floor_m`` (0.1 mm). Both for every event: *holds*; (a) for every
  event but (b) not: *partly*; (a) fails for an event: *does not hold*.
  An event inside the start-up transient leaves the check undetermined.
- ``bounded = true``: *does not hold* when a plant state is not finite or
  the steady-state max error exceeds ``bounded_m`` (5 cm); *partly* when
  bounded but growing: the RMSE of the last third of the steady-state
  window exceeds ``growth_factor`` (2) x that of the first third plus
  ``settle_floor_m``; *holds* otherwise.
- A check whose figures are missing (failed run, figure None) is
  *undetermined*, naming what is missing.

A study's verdict combines its checks: all hold: *holds*; all do not hold:
*does not hold*; any undetermined: *undetermined*; otherwise *partly*.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .metrics import _float, _time, compute_metrics, metric_value, position_error, steady_mask
from .reader import load_run
from .report import (
    _CSS,
    _comparison_table,
    _events_table,
    _img,
    _plot_error,
    _plot_estimates,
    _plot_pairs,
    _plot_xy,
    _RunData,
    format_number,
)
from .topics import PLANT_STATE

__all__ = [
    "DEFAULT_THRESHOLDS",
    "HOLDS",
    "NOT_HOLD",
    "PARTLY",
    "RULE_TEXT",
    "SUMMARY_FORMAT",
    "UNDETERMINED",
    "check_bounded",
    "check_lower_error",
    "check_recovers",
    "combine",
    "judge_study",
    "paper_figures",
    "study_metrics",
    "write_paper_report",
]

HOLDS, PARTLY, NOT_HOLD, UNDETERMINED = "holds", "partly", "does not hold", "undetermined"
SUMMARY_FORMAT = "ddmr-hil-paper/1"

DEFAULT_THRESHOLDS: dict[str, float] = {
    "transient_s": 10.0,        # s left out of every steady-state figure
    "rmse_margin": 0.10,        # "lower error": steady-state RMSE lower by more than 10 %
    "max_tolerance": 0.25,      # ... and steady-state max error not worse by more than 25 %
    "recovery_band_m": 0.01,    # "comes back": error back within 1 cm ...
    "recovery_bound_s": 20.0,   # ... within 20 s of the event, and staying there
    "settle_window_s": 10.0,    # "back to its accuracy": RMS over the last 10 s after the event ...
    "settle_factor": 1.5,       # ... at most 1.5 x the RMSE before the event ...
    "settle_floor_m": 1e-4,     # ... plus 0.1 mm (an error of 0 before the event has no ratio)
    "bounded_m": 0.05,          # "bounded": steady-state max error below 5 cm ...
    "growth_factor": 2.0,       # ... and not growing: last third's RMSE <= 2 x first third's (+ floor)
}

RULE_TEXT = (__doc__ or "").split("Verdict rule\n------------\n", 1)[-1].strip()

CHECK_KEYS = ("subject", "lower_error_than", "recovers", "bounded")


# ------------------------------------------------------------------ figures from one file

def paper_figures(run, metrics: Mapping[str, Any], *, settle_window_s: float) -> dict[str, Any]:
    """The windowed figures the rule needs beyond compute_metrics, from the same run.

    finite_states: every /plant/state x, y, psi, v, w and every position error
    is finite. rmse_first_third_ss_m / rmse_last_third_ss_m: RMSE of e over the
    first and last third of the steady-state samples. events[i].settle_rmse_m:
    RMS of e over the last settle_window_s of event i's post-event window.
    """
    t, e = position_error(run)
    plant = run.table(PLANT_STATE)
    states = [_float(plant, k) for k in ("x", "y", "psi", "v", "w")]
    finite = bool(e.size) and bool(np.isfinite(e).all()) and all(s is not None and np.isfinite(s).all()
                                                                  for s in states)
    t_plant = _time(plant)
    t0 = float(t_plant[0]) if t_plant.size else 0.0
    es = e[steady_mask(t, t0, float(metrics["transient_s"]), metrics.get("reference_jumps") or [])]
    third = es.size // 3

    def rms(x: np.ndarray) -> float | None:
        if x.size == 0:
            return None
        v = float(np.sqrt(np.mean(x * x)))
        return v if math.isfinite(v) else None

    events = []
    for ev in metrics.get("events") or []:
        end = ev["after"]["end_s"]
        if end is None or ev["t"] is None:
            events.append({"t": ev["t"], "settle_rmse_m": None, "settle_start_s": None})
            continue
        start = max(float(ev["t"]), float(end) - settle_window_s)
        sel = (t >= start) & (t < end)
        events.append({"t": ev["t"], "settle_start_s": start, "settle_end_s": end, "settle_rmse_m": rms(e[sel])})
    return {"finite_states": finite,
            "rmse_first_third_ss_m": rms(es[:third]) if third else None,
            "rmse_last_third_ss_m": rms(es[-third:]) if third else None,
            "events": events}


def study_metrics(mcap_path: str | Path, thresholds: Mapping[str, float] | None = None) -> dict[str, Any]:
    """compute_metrics of one run (transient and recovery band of the rule) plus its "paper" figures."""
    th = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    run = load_run(mcap_path)
    m = compute_metrics(run, transient_s=th["transient_s"], recovery_band_m=th["recovery_band_m"])
    m["paper"] = paper_figures(run, m, settle_window_s=th["settle_window_s"])
    return m


# ------------------------------------------------------------------ the rule

def _check(kind: str, verdict: str, reason: str, **figures: Any) -> dict[str, Any]:
    return {"kind": kind, "verdict": verdict, "reason": reason, "figures": figures}



def _mm(x: float) -> str:
    return f"{x * 1000:.3g} mm"


def _pct(a: float, b: float) -> str:
    return f"{(a / b - 1) * 100:+.0f} %" if b > 0 else "n/a"


def check_lower_error(subject: Mapping[str, Any] | None, baseline: Mapping[str, Any] | None,
                      thresholds: Mapping[str, float] | None = None, *, names: tuple[str, str] = ("subject", "baseline")
                      ) -> dict[str, Any]:
    """The "lower error than <baseline>" check of the rule (module docstring)."""
    th = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    kind = f"lower error than {names[1]}"
    missing = [f"{n}.{k}" for n, m in zip(names, (subject, baseline))
               for k in ("position_rmse_ss_m", "position_max_ss_m") if metric_value(m, k) is None]
    if missing:
        return _check(kind, UNDETERMINED, "missing figures: " + ", ".join(missing))
    rs, rb = float(subject["position_rmse_ss_m"]), float(baseline["position_rmse_ss_m"])
    xs, xb = float(subject["position_max_ss_m"]), float(baseline["position_max_ss_m"])
    rmse_lower = rb > 0 and rs < (1.0 - th["rmse_margin"]) * rb
    max_ok = xs <= (1.0 + th["max_tolerance"]) * xb
    verdict = HOLDS if rmse_lower and max_ok else PARTLY if rmse_lower else NOT_HOLD
    reason = (f"steady-state RMSE {names[0]} {_mm(rs)} vs {names[1]} {_mm(rb)} ({_pct(rs, rb)}; "
              f"lower needs below {-th['rmse_margin'] * 100:.0f} %): {'lower' if rmse_lower else 'not lower'}; "
              f"steady-state max {_mm(xs)} vs {_mm(xb)} ({_pct(xs, xb)}; allowed up to "
              f"+{th['max_tolerance'] * 100:.0f} %): {'within' if max_ok else 'worse'}")
    return _check(kind, verdict, reason, rmse_ss_m=[rs, rb], max_ss_m=[xs, xb])


def check_recovers(subject: Mapping[str, Any] | None, thresholds: Mapping[str, float] | None = None) -> dict[str, Any]:
    """The "recovers after each event" check of the rule (module docstring)."""
    th = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    kind = "recovers after the events"
    if subject is None:
        return _check(kind, UNDETERMINED, "missing figures: no metrics (the run failed)")
    events = subject.get("events")
    extra = metric_value(subject, "paper.events")
    if not events:
        return _check(kind, UNDETERMINED, "missing figures: the run recorded no events")
    if extra is None or len(extra) != len(events):
        return _check(kind, UNDETERMINED, "missing figures: paper.events (settle RMSE per event)")
    band = subject.get("recovery_band_m", th["recovery_band_m"])
    per_event, reasons = [], []
    for i, (ev, ex) in enumerate(zip(events, extra)):
        before, settle, rec = metric_value(ev, "before.rmse_m"), ex.get("settle_rmse_m"), ev.get("recovery_time_s")
        transient = subject.get("transient_s", th["transient_s"])
        if ev.get("t") is not None and ev["t"] < transient:
            per_event.append(UNDETERMINED)
            reasons.append(f"event {i} at {format_number(ev.get('t'))} s falls inside the {transient:g} s start-up "
                           "transient: no accuracy before it to come back to")
            continue
        if before is None or settle is None:
            missing = [n for n, v in (("before.rmse_m", before), ("settle_rmse_m", settle)) if v is None]
            per_event.append(UNDETERMINED)
            reasons.append(f"event {i} at {format_number(ev.get('t'))} s: missing figures: {', '.join(missing)}")
            continue
        returned = rec is not None and rec <= th["recovery_bound_s"]
        limit = th["settle_factor"] * before + th["settle_floor_m"]
        settled = settle <= limit
        per_event.append(HOLDS if returned and settled else PARTLY if returned else NOT_HOLD)
        rec_text = "never back" if rec is None else f"{rec:.3g} s"
        reasons.append(
            f"event {i} at {format_number(ev.get('t'))} s: back within {band * 1000:.3g} mm after {rec_text} "
            f"(bound {th['recovery_bound_s']:g} s): {'yes' if returned else 'no'}; RMS over the last "
            f"{th['settle_window_s']:g} s {_mm(settle)} vs {_mm(before)} before the event "
            f"(x{settle / before:.2f}; allowed x{th['settle_factor']:g} + {_mm(th['settle_floor_m'])}): "
            f"{'back to its accuracy' if settled else 'not back to its accuracy'}" if before > 0 else
            f"event {i}: before-event RMSE is 0")
    if UNDETERMINED in per_event:
        verdict = UNDETERMINED
    elif NOT_HOLD in per_event:
        verdict = NOT_HOLD
    elif all(v == HOLDS for v in per_event):
        verdict = HOLDS
    else:
        verdict = PARTLY
    return _check(kind, verdict, "; ".join(reasons), per_event=per_event)


def check_bounded(subject: Mapping[str, Any] | None, thresholds: Mapping[str, float] | None = None) -> dict[str, Any]:
    """The "bounded error" check of the rule (module docstring)."""
    th = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    kind = "bounded error"
    need = ("position_max_ss_m", "paper.finite_states", "paper.rmse_first_third_ss_m", "paper.rmse_last_third_ss_m")
    missing = [k for k in need if metric_value(subject, k) is None]
    if missing:
        if metric_value(subject, "paper.finite_states") is False:
            return _check(kind, NOT_HOLD, "a plant state or the position error is not finite")
        return _check(kind, UNDETERMINED, "missing figures: " + ", ".join(missing))
    if not subject["paper"]["finite_states"]:
        return _check(kind, NOT_HOLD, "a plant state or the position error is not finite")
    mx = float(subject["position_max_ss_m"])
    first, last = float(subject["paper"]["rmse_first_third_ss_m"]), float(subject["paper"]["rmse_last_third_ss_m"])
    bounded = mx <= th["bounded_m"]
    growing = last > th["growth_factor"] * first + th["settle_floor_m"]
    verdict = NOT_HOLD if not bounded else PARTLY if growing else HOLDS
    reason = (f"steady-state max error {_mm(mx)} (bound {_mm(th['bounded_m'])}): "
              f"{'within' if bounded else 'exceeded'}; RMSE last third {_mm(last)} vs first third {_mm(first)} "
              f"(allowed x{th['growth_factor']:g}): {'growing' if growing else 'not growing'}")
    return _check(kind, verdict, reason, max_ss_m=mx, rmse_thirds_m=[first, last])


def combine(verdicts: Sequence[str]) -> str:
    """A study's verdict from its checks' (rule in the module docstring)."""
    if not verdicts or UNDETERMINED in verdicts:
        return UNDETERMINED
    if all(v == HOLDS for v in verdicts):
        return HOLDS
    if all(v == NOT_HOLD for v in verdicts):
        return NOT_HOLD
    return PARTLY


def study_thresholds(spec: Mapping[str, Any] | None) -> dict[str, float]:
    """DEFAULT_THRESHOLDS with a study's overrides; ValueError naming an unknown key or a bad value."""
    spec = dict(spec or {})
    th = dict(DEFAULT_THRESHOLDS)
    for k, v in spec.items():
        if k in CHECK_KEYS:
            continue
        if k not in DEFAULT_THRESHOLDS:
            raise ValueError(f"scenario.verdict.{k} = {v!r}: unknown key; known: "
                             f"{', '.join(CHECK_KEYS + tuple(DEFAULT_THRESHOLDS))}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"scenario.verdict.{k} = {v!r}: must be a finite number >= 0")
        th[k] = float(v)
    return th


def judge_study(spec: Mapping[str, Any] | None, compare: Sequence[str],
                metrics_by_controller: Mapping[str, Mapping[str, Any] | None]) -> dict[str, Any]:
    """{"verdict", "subject", "checks": [...]} of one study from its [scenario.verdict] table.

    metrics_by_controller: study_metrics() per controller name (None for a
    failed run). Raises ValueError for a verdict table that names no check,
    an unknown key, or a baseline not in compare.
    """
    spec = dict(spec or {})
    th = study_thresholds(spec)
    if not compare:
        raise ValueError("scenario.compare = []: names no controller")
    subject = spec.get("subject", compare[0])
    if subject not in compare:
        raise ValueError(f"scenario.verdict.subject = {subject!r}: not in scenario.compare {list(compare)}")
    ms = metrics_by_controller.get(subject)
    checks = []
    base = spec.get("lower_error_than")
    if base is not None:
        if base not in compare or base == subject:
            raise ValueError(f"scenario.verdict.lower_error_than = {base!r}: must be another controller of "
                             f"scenario.compare {list(compare)}")
        checks.append(check_lower_error(ms, metrics_by_controller.get(base), th, names=(subject, base)))
    if spec.get("recovers"):
        checks.append(check_recovers(ms, th))
    if spec.get("bounded"):
        checks.append(check_bounded(ms, th))
    if not checks:
        raise ValueError(f"scenario.verdict = {spec!r}: names no check (lower_error_than, recovers, bounded)")
    return {"verdict": combine([c["verdict"] for c in checks]), "subject": subject, "checks": checks,
            "thresholds": th}


# ------------------------------------------------------------------ summary.json and report.html

_BADGE = {HOLDS: "#1a7f37", PARTLY: "#9a6700", NOT_HOLD: "#cf222e", UNDETERMINED: "#57606a"}


def _badge(verdict: str) -> str:
    return (f'<span class=badge style="background:{_BADGE.get(verdict, "#57606a")}">'
            f"{html.escape(verdict)}</span>")


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _plot_sweep(sweep: Mapping[str, Any]) -> str | None:
    from matplotlib.figure import Figure

    controllers = list(dict.fromkeys(p["controller"] for p in sweep["points"]))
    fig = Figure(figsize=(9.5, 3.4), layout="constrained")
    axes = [fig.add_subplot(1, 2, i + 1) for i in range(2)]
    drawn = False
    values = list(dict.fromkeys(p["value"] for p in sweep["points"]))
    named = any(isinstance(v, str) for v in values)  # e.g. fractional_method: one tick per name
    position = {v: i for i, v in enumerate(values)}
    for i, c in enumerate(controllers):
        pts = [p for p in sweep["points"] if p["controller"] == c and p.get("metrics")]
        if not pts:
            continue
        xs = [position[p["value"]] if named else p["value"] for p in pts]
        for ax, key in zip(axes, ("position_rmse_ss_m", "position_max_ss_m")):
            ys = [(metric_value(p["metrics"], key) or float("nan")) * 1000 for p in pts]
            ax.plot(xs, ys, "o-", color=f"C{i}", label=c)
            drawn = True
    if not drawn:
        return None
    for ax, title in zip(axes, ("steady-state RMSE [mm]", "steady-state max error [mm]")):
        paper = sweep.get("paper_value")
        if paper is not None and (not named or paper in position):
            ax.axvline(position[paper] if named else paper, color="0.5", linestyle=":", linewidth=1)
        if named:
            ax.set_xticks(range(len(values)), [str(v) for v in values], fontsize=8)
        ax.set_xlabel(" = ".join(k.split(".", 1)[-1] for k in sweep["keys"]))
        ax.set_title(title, fontsize=10)
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize=8)
    return _png(fig)


def _sweep_section(study: Mapping[str, Any], sweep: Mapping[str, Any]) -> str:
    controllers = list(dict.fromkeys(p["controller"] for p in sweep["points"]))
    values = list(dict.fromkeys(p["value"] for p in sweep["points"]))
    head = "".join(f"<th>{html.escape(c)} RMSE_ss</th><th>{html.escape(c)} max_ss</th>" for c in controllers)
    rows = []
    for v in values:
        cells = []
        for c in controllers:
            p = next((p for p in sweep["points"] if p["controller"] == c and p["value"] == v), None)
            if p is None or not p.get("metrics"):
                err = html.escape(p.get("error") or "failed") if p else "-"
                cells.append(f"<td colspan=2>{err}</td>")
                continue
            cells.append(f"<td>{_mm(p['metrics']['position_rmse_ss_m']) if p['metrics'].get('position_rmse_ss_m') is not None else '-'}</td>"
                         f"<td>{_mm(p['metrics']['position_max_ss_m']) if p['metrics'].get('position_max_ss_m') is not None else '-'}</td>")
        verdict = sweep.get("verdicts", {}).get(repr(v))
        mark = (" (default)" if isinstance(v, str) else " (paper)") if sweep.get("paper_value") == v else ""
        rows.append(f"<tr><th>{html.escape(format_number(v))}{mark}</th>{''.join(cells)}"
                    f"<td>{_badge(verdict['verdict']) if verdict else '-'}</td></tr>")
    png = _plot_sweep(sweep)
    fixed = sorted({p["controller"] for p in sweep["points"] if p.get("from_study_run")})
    note = (f" {', '.join(fixed)} {'has' if len(fixed) == 1 else 'have'} no such setting: "
            "its study run stands at every value.") if fixed else ""
    return (f"<h4>Sensitivity: {html.escape(sweep['label'])}</h4>"
            f"<p>{html.escape(sweep.get('why', '') + note)}</p>"
            f"<table><thead><tr><th>{html.escape(sweep['label'])}</th>{head}<th>verdict at this value</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>\n"
            + _img(f"{study['id']}: steady-state error against {sweep['label']} (dotted: the study's value)", png))


def _plot_error_ss(data: list, transient_s: float) -> str | None:
    """The position error after the transient in mm, log scale: the paper-scale plots show only
    the start-up, these errors are millimetres."""
    from matplotlib.figure import Figure

    from .report import _event_lines, _minmax

    fig = Figure(figsize=(9.5, 3.2), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    drawn = False
    for i, d in enumerate(data):
        t0 = float(d.t_plant[0]) if d.t_plant.size else 0.0
        sel = d.t_err >= t0 + transient_s
        if not sel.any():
            continue
        t, e = _minmax(d.t_err[sel], np.maximum(d.err[sel], 1e-7) * 1000)
        ax.plot(t, e, color=f"C{i}", linewidth=1.0, label=d.label)
        drawn = True
    if not drawn:
        return None
    _event_lines(ax, data[0].events, True)
    ax.set_yscale("log")
    ax.set_ylabel("e [mm]")
    ax.set_xlabel("sim time [s]")
    ax.set_title(f"Position error after the first {transient_s:g} s (log scale)", fontsize=10)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper right")
    return _png(fig)


def _relative(path: str | Path | None, base: Path) -> str:
    if path is None:
        return "-"
    p, b = Path(path).resolve(), base.resolve()
    return str(p.relative_to(b)) if p.is_relative_to(b) else str(path)


def _study_section(study: Mapping[str, Any], base: Path) -> str:
    j = study.get("judgement") or {}
    parts = [f"<h2 id=\"s{html.escape(study['id'])}\">{html.escape(study['id'])} {html.escape(study['name'])} "
             f"{_badge(j.get('verdict', UNDETERMINED))}</h2>",
             f"<p class=claim>Claim (paper, section 6): {html.escape(study['claim'])}</p>"]
    if j.get("checks"):
        items = "".join(f"<li>{_badge(c['verdict'])} <b>{html.escape(c['kind'])}</b>: {html.escape(c['reason'])}</li>"
                        for c in j["checks"])
        parts.append(f"<ul>{items}</ul>")
    if j.get("error"):
        parts.append(f"<p class=warn>{html.escape(j['error'])}</p>")
    run_rows = []
    for c, r in study["runs"].items():
        mcap = r.get("mcap")
        rel = html.escape(_relative(mcap, base))
        op = (r.get("metrics") or {}).get("fractional_operator") or "-"
        run_rows.append(f"<tr><th>{html.escape(c)}</th><td>{'ok' if r['ok'] else 'FAILED: ' + html.escape(str(r.get('error')))}</td>"
                        f"<td>{html.escape(r.get('transport', ''))}</td><td>{format_number(r.get('wall_time_s'))}</td>"
                        f"<td>{html.escape(str(op))}</td><td><code>{rel}</code></td></tr>")
    parts.append("<table><thead><tr><th>controller</th><th>run</th><th>transport</th><th>wall time [s]</th>"
                 f"<th>D^alpha operator</th><th>recording</th></tr></thead><tbody>{''.join(run_rows)}</tbody></table>")
    ok = [(c, r) for c, r in study["runs"].items() if r["ok"] and r.get("metrics")]
    if ok:
        metrics = [r["metrics"] for _, r in ok]
        labels = [c for c, _ in ok]
        if len(ok) > 1:
            e = [format_number(m.get("control_energy")) for m in metrics]
            tv = [format_number((metric_value(m, "torque_total_variation.L") or 0) + (metric_value(m, "torque_total_variation.R") or 0))
                  for m in metrics]
            parts.append(f"<p>Control energy (applied) {', '.join(f'{c} {x}' for c, x in zip(labels, e))} N^2 m^2 s; "
                         f"torque total variation L+R (chattering) {', '.join(f'{c} {x}' for c, x in zip(labels, tv))} N m.</p>")
        parts.append(_comparison_table(labels, metrics))
        parts.extend(_events_table(c, r["metrics"]) for c, r in ok)
        data = [_RunData(load_run(r["mcap"]), c) for c, r in ok]
        figures = [
            ("Path in the plane against the reference", _plot_xy(data)),
            ("Position error and running MSE (the paper's MSE curves)", _plot_error(data)),
            ("Position error after the transient, mm on a log scale",
             _plot_error_ss(data, float((j.get("thresholds") or DEFAULT_THRESHOLDS)["transient_s"]))),
            ("Wheel torques (solid: applied, dashed: commanded)", _plot_pairs(
                data, [("tau_L", "tau_L", "tau_L [N m]", "left wheel"), ("tau_R", "tau_R", "tau_R [N m]", "right wheel")],
                ("applied", "commanded"), "Wheel torques")),
            ("Linear and angular velocity against the kinematic loop's references", _plot_pairs(
                data, [("v", "v_ref", "v [m/s]", "linear velocity"), ("w", "w_ref", "w [rad/s]", "angular velocity")],
                ("(plant)", "(controller)"), "Velocities")),
            ("Adaptive estimates", _plot_estimates(data)),
        ]
        parts.extend(_img(f"{study['id']}: {t}", p) for t, p in figures)
    for sweep in study.get("sensitivity") or []:
        parts.append(_sweep_section(study, sweep))
    return "\n".join(parts)


_EXTRA_CSS = """.badge{color:#fff;border-radius:4px;padding:1px 7px;font-size:13px;font-weight:600;white-space:nowrap}
.claim{font-style:italic}li{margin:.3em 0;font-size:14px}"""


def _summary_json(studies: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> dict[str, Any]:
    out_studies = []
    for s in studies:
        j = s.get("judgement") or {}
        out_studies.append({
            "id": s["id"], "name": s["name"], "file": s["file"], "claim": s["claim"], "compare": list(s["compare"]),
            "verdict": j.get("verdict", UNDETERMINED), "checks": j.get("checks", []),
            "thresholds": j.get("thresholds"), "error": j.get("error"),
            "runs": {c: {k: (str(v) if isinstance(v, Path) else v) for k, v in r.items()} for c, r in s["runs"].items()},
            "sensitivity": s.get("sensitivity") or [],
        })
    return {"format": SUMMARY_FORMAT, **meta, "rule": RULE_TEXT, "default_thresholds": DEFAULT_THRESHOLDS,
            "studies": out_studies}


def write_paper_report(studies: Sequence[Mapping[str, Any]], out_dir: str | Path,
                       meta: Mapping[str, Any] | None = None) -> tuple[Path, Path]:
    """Write out_dir/summary.json and out_dir/report.html; return their paths.

    studies: one dict per study with id, name, file, claim, compare,
    runs = {controller: {ok, error, mcap, wall_time_s, transport, metrics}},
    judgement = judge_study(...) (or {"error": ...}), and optional
    sensitivity = [{label, keys, values, paper_value, why, points: [{controller,
    value, metrics|None, error}], verdicts: {repr(value): judgement}}].
    meta: run-wide facts (duration, transport, wall time, ...), copied into
    summary.json and shown at the top of the report.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"), **(meta or {})}
    summary = _summary_json(studies, meta)
    spath = out / "summary.json"
    spath.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")

    rows = []
    for s in studies:
        j = s.get("judgement") or {}
        rows.append(f"<tr><th><a href=\"#s{html.escape(s['id'])}\">{html.escape(s['id'])}</a></th>"
                    f"<td>{html.escape(s['claim'])}</td><td>{html.escape(', '.join(s['compare']))}</td>"
                    f"<td>{_badge(j.get('verdict', UNDETERMINED))}</td></tr>")
    meta_rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(format_number(v))}</td></tr>"
                        for k, v in meta.items() if not isinstance(v, (dict, list)))
    notes = meta.get("notes") or []
    body = [
        "<h1>ddmr-hil: the seed paper's studies (section 6)</h1>",
        "<p>Each study of <code>scenarios/paper/</code> run with each controller it compares, over the stack "
        "described below; every figure is computed from the run's MCAP file (<code>logs.metrics</code>). "
        "Verdicts follow the rule stated at the end of this page, applied to those figures.</p>",
        f"<table>{meta_rows}</table>",
        *(f"<p>{html.escape(n)}</p>" for n in notes),
        "<table><thead><tr><th>study</th><th>claim</th><th>compared</th><th>verdict</th></tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>",
        *(_study_section(s, out) for s in studies),
        *(["<h2>What these figures rest on</h2><p>Approximations and tolerances that the verdicts' figures "
           "depend on, with the values in force:</p><ul>"
           + "".join(f"<li>{html.escape(str(x))}</li>" for x in meta["rests_on"]) + "</ul>"]
          if meta.get("rests_on") else []),
        "<h2>Verdict rule</h2>", f"<pre>{html.escape(RULE_TEXT)}</pre>",
        "<p>Default thresholds: " + ", ".join(f"<code>{k} = {v:g}</code>" for k, v in DEFAULT_THRESHOLDS.items())
        + " (a study may override them in its <code>[scenario.verdict]</code> table; the values used are in "
        "summary.json).</p>",
    ]
    doc = ("<!DOCTYPE html>\n<html><head><meta charset=utf-8><title>ddmr-hil paper studies</title>"
           f"<style>{_CSS}\n{_EXTRA_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
    hpath = out / "report.html"
    hpath.write_text(doc, encoding="utf-8")
    return spath, hpath
