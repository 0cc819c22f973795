"""Figures of merit of one recorded run, computed from its MCAP file alone.

Conventions, once for all figures:
- Time is sim time: the "t" field of each topic (its log time if absent),
  measured from the first /plant/state sample (t0).
- Position error e_k = |(x_k, y_k) - (x_ref_k, y_ref_k)|: /plant/state
  against the reference of the same step (same t), from /reference, or from
  /controller/state's x_ref, y_ref when /reference is absent.
- Integrals (iae, ise, itae, control energies) use the trapezoid rule over
  the recorded samples. RMS and mean figures are sample means (the control
  period is constant).
- "_ss" figures (steady state) leave out samples with t - t0 < transient_s
  (default 10 s), and the same transient_s after each jump of the reference
  (``reference_jumps``: a step where the reference point moves more than
  JUMP_MIN_M and more than JUMP_FACTOR times its median step, as between the
  circles of the concentric trajectory), at most half the time to the next
  jump or the end: such a jump restarts the approach through the kinematic
  loop, which says nothing about how well a controller tracks once it is on
  the path. They are None when nothing is left.
- "Applied" torques are /plant/state tau_L, tau_R (what the drives put on
  the wheels after saturation, timeouts and faults); "commanded" torques are
  /controller/state tau_L, tau_R.
- A figure whose inputs are not in the log is None (e.g. velocity errors for
  a baseline controller that records no v_ref). Non-finite values are None
  too, so the result is plain JSON.

The table of figures (name, unit, definition) is METRIC_DOCS, printed below.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .reader import LogError, Run
from .topics import (BUS_DROPS, CAN_PREFIX, CAN_RAW, CONTROLLER_STATE, DRIVE_STATUS, EVENTS, LOG_TIME_COLUMN,
                     MAVLINK_PREFIX, PLANT_STATE, REFERENCE, RUN_SUMMARY)

__all__ = ["METRIC_DOCS", "USED_FIELDS", "compute_metrics", "position_error", "reference_jumps", "steady_mask",
           "read_used_tables", "used_table", "write_metrics_json"]

METRICS_FORMAT = "ddmr-hil-metrics/1"
# A reference jump: one step of the reference point longer than both of these.
JUMP_MIN_M = 0.05
JUMP_FACTOR = 10.0

# name, unit, definition: the single place each figure is described.
METRIC_DOCS: list[tuple[str, str, str]] = [
    ("position_rmse_m", "m", "sqrt(mean(e_k^2)) over the whole run"),
    ("position_max_m", "m", "max e_k over the whole run"),
    ("position_mean_m", "m", "mean e_k over the whole run"),
    ("position_final_m", "m", "e at the last recorded step"),
    ("fractional_operator", "", "the D^alpha implementation the run's controller used (controller.fractional: "
                                "gl-soe, gl-full, gl-short, oustaloup), from the log's metadata; None without one"),
    ("reference_jumps", "s", "sim times at which the reference point jumps (see the steady-state convention)"),
    ("position_rmse_ss_m", "m", "sqrt(mean(e_k^2)) in the steady state: t - t0 >= transient_s, and "
                                "t - t_jump >= min(transient_s, half the time to the next jump) after each "
                                "reference jump"),
    ("position_max_ss_m", "m", "max e_k in the steady state"),
    ("iae", "m s", "integral of |e| dt (trapezoid)"),
    ("ise", "m^2 s", "integral of e^2 dt (trapezoid)"),
    ("itae", "m s^2", "integral of (t - t0) |e| dt (trapezoid)"),
    ("velocity_rmse.v", "m/s", "sqrt(mean((v - v_ref)^2)): /plant/state v against /controller/state v_ref"),
    ("velocity_rmse.w", "rad/s", "sqrt(mean((w - w_ref)^2)): /plant/state w against /controller/state w_ref"),
    ("velocity_rmse_ss.v", "m/s", "as velocity_rmse.v, in the steady state"),
    ("velocity_rmse_ss.w", "rad/s", "as velocity_rmse.w, in the steady state"),
    ("control_energy", "N^2 m^2 s", "integral of tau_L^2 + tau_R^2 dt of the APPLIED torques (trapezoid)"),
    ("control_energy_commanded", "N^2 m^2 s", "the same of the COMMANDED torques"),
    ("torque_total_variation.L", "N m", "sum_k |tau_L[k+1] - tau_L[k]| of the APPLIED left torque (chattering)"),
    ("torque_total_variation.R", "N m", "the same, right wheel"),
    ("torque_total_variation_commanded.L", "N m", "the same of the COMMANDED left torque"),
    ("torque_total_variation_commanded.R", "N m", "the same, right wheel"),
    ("torque_saturation_fraction", "1", "fraction of /controller/state steps with saturated != 0"),
    ("fault_fraction", "1", "fraction of /controller/state steps with fault != 0"),
    ("events[i].recovery_time_s", "s",
     "time from event i until e comes back within recovery_band_m and stays there until the next "
     "later event (or the end); 0 if it never leaves the band, None if it is outside at the window's end"),
    ("events[i].before / after", "m",
     "rmse_m, max_m, mean_m, duration_s of e in [previous event or t0 + transient_s, t_event) and "
     "[t_event, next later event or end)"),
    ("real_time_factor", "1", "sim time / wall time, from /run/summary (estimated from wall_time fields if absent)"),
    ("realtime.lateness_p50_s, lateness_p99_s, lateness_p999_s, lateness_max_s", "s",
     "real-time runs: how late each step went out against its wall-clock slot (wall0 + k period / speed), "
     "measured by the sim side just before the send (hil/pacing.py); exact percentiles over every step; "
     "None in lockstep"),
    ("realtime.missed_deadlines", "1", "real-time runs: steps whose lateness reached a whole slot (period / speed)"),
    ("realtime.steps", "1", "real-time runs: steps the lateness was measured on"),
    ("realtime.window_margin_p50_s, window_margin_max_s", "s",
     "real-time runs: how much before the next step's due time each step's receive window closed (the "
     "measured advance of the recent steps plus a wake-up allowance, at most half the slot: hil/pacing.py "
     "Pacer); a command arriving later is taken in the next step; None for logs without it"),
    ("steps", "1", "control steps, from /run/summary (the /plant/state row count if absent)"),
    ("sim_time_s", "s", "simulated duration, from /run/summary (last - first /plant/state t if absent)"),
    ("wall_time_s", "s", "wall-clock duration, from /run/summary"),
    ("bus.frames_per_id", "1",
     "CAN frames per arbitration id (hex) in /can/raw, counting direction tx only (all rows if no direction field)"),
    ("bus.frames_total", "1", "sum of bus.frames_per_id"),
    ("bus.frames_rx_per_id", "1", "the same counting direction rx (frames as received)"),
    ("bus.crc_failures, counter_gaps, duplicates, timeouts", "1", "last value of the running counts in /drive/status"),
    ("bus.stale_frames, foreign_frames, conflicting_commands, foreign_syncs", "1",
     "the same: frames too old to apply; frames of the controller's ids from another node, second different "
     "commands for one step, Sync/WheelFeedback from another sim side (counted in real time; lockstep stops)"),
    ("bus.timeout_fraction", "1", "fraction of /drive/status steps with timeout != 0"),
    ("bus.cmd_age_max", "s", "max /drive/status cmd_age"),
    ("bus.rx_dropped", "1", "CAN frames the kernel dropped at a SocketCAN receiver (full queue), summed over "
     "/bus/drops (each also a bus_drop event); 0 on the socket: bus, which cannot drop"),
    ("bus.decoded_messages", "1", "messages per decoded CAN topic /can/<Name>"),
    ("mavlink_messages", "1", "messages per /mavlink/<MSGNAME> topic"),
    ("adaptive_final", "-", "last value of every KA_hat_*, KB_hat_* field of /controller/state"),
]


def _doc_table() -> str:
    width = max(len(n) for n, _, _ in METRIC_DOCS)
    uw = max(len(u) for _, u, _ in METRIC_DOCS)
    lines = [f"{'name':<{width}}  {'unit':<{uw}}  definition", f"{'-' * width}  {'-' * uw}  {'-' * 10}"]
    lines += [f"{n:<{width}}  {u:<{uw}}  {d}" for n, u, d in METRIC_DOCS]
    return "\n".join(lines)


__doc__ = (__doc__ or "") + "\n" + _doc_table() + "\n"


# running counts of /drive/status reported as their last value (older logs lack the newer ones: None)
_STATUS_COUNTS = ("crc_failures", "counter_gaps", "duplicates", "timeouts", "stale_frames", "foreign_frames",
                  "conflicting_commands", "foreign_syncs")


# The fields metrics and reports read, per topic (a trailing "*" is a prefix): a table holds only
# these, so memory is what the figures and plots use, not every field of every message.
USED_FIELDS: dict[str, tuple[str, ...]] = {
    PLANT_STATE: ("t", "x", "y", "v", "w", "tau_L", "tau_R", "wall_time"),
    CONTROLLER_STATE: ("t", "x_ref", "y_ref", "v_ref", "w_ref", "tau_L", "tau_R", "saturated", "fault",
                       "KA_hat_*", "KB_hat_*"),
    REFERENCE: ("t", "x_ref", "y_ref"),
    EVENTS: ("t", "kind", "detail"),
    CAN_RAW: ("arbitration_id", "direction"),
    DRIVE_STATUS: (*_STATUS_COUNTS, "timeout", "cmd_age"),
}


def used_table(run: Run, topic: str) -> dict[str, np.ndarray]:
    """run.table(topic) with only the USED_FIELDS of the topic (all fields for other topics)."""
    return run.table(topic, USED_FIELDS.get(topic))


def read_used_tables(run: Run) -> None:
    """Every used_table of the run's USED_FIELDS topics (and /bus/drops) read at once, into the run's
    cache: Run.tables reads each chunk once for all of them, where a table each reads every chunk again."""
    wanted = {topic: USED_FIELDS.get(topic) for topic in (*USED_FIELDS, BUS_DROPS) if run.has(topic)}
    try:
        run.tables(wanted)
    except LogError:
        pass  # the figure that reads the topic raises it again, where it always did


def _num(x: Any) -> float | None:
    """A JSON-safe float: None for missing or non-finite values."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _time(table: Mapping[str, np.ndarray]) -> np.ndarray:
    t = table.get("t")
    if t is None or t.dtype == object:
        t = table[LOG_TIME_COLUMN]
    return np.asarray(t, dtype=np.float64)


def _float(table: Mapping[str, np.ndarray], name: str) -> np.ndarray | None:
    col = table.get(name)
    if col is None:
        return None
    try:
        return np.asarray(col, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _match(t_a: np.ndarray, t_b: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) with |t_a[i] - t_b[j]| <= tol: samples of one step on two topics."""
    if t_a.size == 0 or t_b.size == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    order = np.argsort(t_b, kind="stable")
    tb = t_b[order]
    pos = np.clip(np.searchsorted(tb, t_a), 1, tb.size - 1) if tb.size > 1 else np.zeros(t_a.size, dtype=int)
    if tb.size > 1:
        left = pos - 1
        use_left = np.abs(t_a - tb[left]) <= np.abs(t_a - tb[pos])
        pos = np.where(use_left, left, pos)
    ok = np.abs(t_a - tb[pos]) <= tol
    return np.nonzero(ok)[0], order[pos[ok]]


def position_error(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """(t, e): sim time and position error of every step with a reference.

    Raises LogError if the run lacks /plant/state or any reference.
    """
    t, e, _, _ = _error_and_reference(run)
    return t, e


def reference_jumps(t: np.ndarray, x_ref: np.ndarray, y_ref: np.ndarray) -> list[float]:
    """Sim times at which the reference point jumps (module doc: JUMP_MIN_M, JUMP_FACTOR)."""
    if t.size < 3:
        return []
    step = np.hypot(np.diff(x_ref), np.diff(y_ref))
    typical = float(np.median(step))
    jump = (step > JUMP_MIN_M) & (step > JUMP_FACTOR * typical)
    return [float(x) for x in t[1:][jump]]


def steady_mask(t: np.ndarray, t0: float, transient_s: float, jumps: list[float]) -> np.ndarray:
    """The samples of the steady state: transient_s after the start and after each reference
    jump, but at most half the time from a jump to the next one (or to the last sample), so
    that a shortened run with frequent jumps keeps the second half of each stretch."""
    mask = t >= t0 + transient_s
    end = float(t[-1]) if t.size else 0.0
    for i, tj in enumerate(jumps):
        following = jumps[i + 1] if i + 1 < len(jumps) else end
        mask &= ~((t >= tj) & (t < tj + min(transient_s, 0.5 * (following - tj))))
    return mask


def _error_and_reference(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    run.require(PLANT_STATE)
    plant = used_table(run, PLANT_STATE)
    source = None
    for topic in (REFERENCE, CONTROLLER_STATE):
        if run.has(topic) and {"x_ref", "y_ref"} <= set(used_table(run, topic)):
            source = topic
            break
    if source is None:
        raise LogError(f"{run.path}: no reference to measure the position error against: "
                       f"neither {REFERENCE} nor {CONTROLLER_STATE} has x_ref and y_ref")
    for name in ("x", "y"):
        if name not in plant:
            raise LogError(f"{run.path}: {PLANT_STATE} has no field {name!r}")
    ref = used_table(run, source)
    t = _time(plant)
    i, j = _match(t, _time(ref))
    x, y = _float(plant, "x")[i], _float(plant, "y")[i]
    xr, yr = _float(ref, "x_ref")[j], _float(ref, "y_ref")[j]
    return t[i], np.hypot(x - xr, y - yr), xr, yr


def _trapz(y: np.ndarray, t: np.ndarray) -> float | None:
    if y.size < 2:
        return 0.0 if y.size == 1 else None
    return float(np.sum((y[1:] + y[:-1]) * np.diff(t)) / 2.0)


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def _window_stats(t: np.ndarray, e: np.ndarray, start: float, end: float) -> dict[str, Any]:
    sel = (t >= start) & (t < end)
    es = e[sel]
    return {
        "start_s": _num(start), "end_s": _num(end), "samples": int(es.size),
        "rmse_m": _num(_rms(es)), "max_m": _num(es.max()) if es.size else None,
        "mean_m": _num(es.mean()) if es.size else None,
    }


def _recovery_time(t: np.ndarray, e: np.ndarray, t_event: float, t_end: float, band: float) -> float | None:
    sel = (t >= t_event) & (t < t_end)
    ts, es = t[sel], e[sel]
    if ts.size == 0:
        return None
    outside = np.nonzero(~(es <= band))[0]  # NaN counts as outside
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == ts.size - 1:
        return None  # still outside the band when the window ends
    return float(ts[last + 1] - t_event)


def _events(run: Run, t: np.ndarray, e: np.ndarray, transient_s: float, band: float) -> list[dict]:
    if not run.has(EVENTS) or t.size == 0:
        return []
    table = used_table(run, EVENTS)
    te = _time(table)
    kinds = table.get("kind", np.array([None] * te.size, dtype=object))
    details = table.get("detail", np.array([None] * te.size, dtype=object))
    t0, t_last = float(t[0]), float(t[-1])
    run_end = np.nextafter(t_last, math.inf)  # windows are half-open: keep the last sample
    distinct = np.unique(te)
    out = []
    for k in range(te.size):
        t_event = float(te[k])
        later = distinct[distinct > t_event]
        earlier = distinct[distinct < t_event]
        t_next = float(later[0]) if later.size else run_end
        before_start = float(earlier[-1]) if earlier.size else t0 + transient_s
        if before_start >= t_event:
            before_start = t0
        out.append({
            "t": _num(t_event),
            "kind": None if kinds[k] is None else str(kinds[k]),
            "detail": None if details[k] is None else str(details[k]),
            "recovery_time_s": _num(_recovery_time(t, e, t_event, t_next, band)),
            "before": _window_stats(t, e, before_start, t_event),
            "after": _window_stats(t, e, t_event, t_next),
        })
    return out


def _velocity_rmse(run: Run, plant: Mapping[str, np.ndarray], steady_at) -> tuple[dict, dict]:
    whole: dict[str, float | None] = {"v": None, "w": None}
    steady: dict[str, float | None] = {"v": None, "w": None}
    if not run.has(CONTROLLER_STATE):
        return whole, steady
    ctrl = used_table(run, CONTROLLER_STATE)
    t = _time(plant)
    i, j = _match(t, _time(ctrl))
    for name in ("v", "w"):
        actual, ref = _float(plant, name), _float(ctrl, f"{name}_ref")
        if actual is None or ref is None:
            continue
        err = actual[i] - ref[j]
        whole[name] = _num(_rms(err))
        steady[name] = _num(_rms(err[steady_at(t[i])]))
    return whole, steady


def _torque_figures(table: Mapping[str, np.ndarray] | None) -> tuple[float | None, dict]:
    tv: dict[str, float | None] = {"L": None, "R": None}
    if table is None:
        return None, tv
    t = _time(table)
    tau_l, tau_r = _float(table, "tau_L"), _float(table, "tau_R")
    if tau_l is None or tau_r is None:
        return None, tv
    energy = _trapz(tau_l * tau_l + tau_r * tau_r, t)
    tv["L"] = _num(np.sum(np.abs(np.diff(tau_l))))
    tv["R"] = _num(np.sum(np.abs(np.diff(tau_r))))
    return _num(energy), tv


def _fraction(table: Mapping[str, np.ndarray] | None, name: str) -> float | None:
    if table is None or name not in table:
        return None
    col = _float(table, name)
    if col is None or col.size == 0:
        return None
    return float(np.mean(np.nan_to_num(col) != 0))


def _bus(run: Run) -> dict[str, Any]:
    bus: dict[str, Any] = {"frames_per_id": {}, "frames_rx_per_id": {}, "frames_total": 0}
    if run.has(CAN_RAW):
        raw = used_table(run, CAN_RAW)
        ids = raw.get("arbitration_id")
        if ids is not None and ids.size:
            ids = np.asarray(ids, dtype=np.float64)
            direction = raw.get("direction")
            if direction is None:
                tx = np.ones(ids.size, dtype=bool)
                rx = np.zeros(ids.size, dtype=bool)
            else:
                tx = direction == "tx"
                rx = direction == "rx"
            for key, sel in (("frames_per_id", tx), ("frames_rx_per_id", rx)):
                values, counts = np.unique(ids[sel & np.isfinite(ids)].astype(np.int64), return_counts=True)
                bus[key] = {f"0x{int(v):03X}": int(c) for v, c in zip(values, counts)}
            bus["frames_total"] = int(np.sum(tx))
    for name in _STATUS_COUNTS:
        bus[name] = None
    bus["timeout_fraction"] = None
    bus["cmd_age_max"] = None
    if run.has(DRIVE_STATUS):
        status = used_table(run, DRIVE_STATUS)
        for name in _STATUS_COUNTS:
            col = _float(status, name)
            if col is not None and col.size:
                bus[name] = _num(col[-1])
                if bus[name] is not None and bus[name].is_integer():
                    bus[name] = int(bus[name])
        bus["timeout_fraction"] = _fraction(status, "timeout")
        age = _float(status, "cmd_age")
        if age is not None and age.size and np.isfinite(age).any():
            bus["cmd_age_max"] = _num(np.nanmax(age))
    # frames a SocketCAN receiver's kernel queue dropped (hil.canbus.socketcan_rx): 0 when no
    # node logged a drop (the socket: bus cannot drop: its broker holds a sender back instead)
    drops = run.table(BUS_DROPS).get("dropped") if run.has(BUS_DROPS) else None
    bus["rx_dropped"] = 0 if drops is None else int(np.nansum(np.asarray(drops, dtype=np.float64)))
    counts = run.counts()
    bus["decoded_messages"] = {topic[len(CAN_PREFIX):]: n for topic, n in counts.items()
                               if topic.startswith(CAN_PREFIX) and topic != CAN_RAW}
    return bus


def _summary(run: Run, plant: Mapping[str, np.ndarray]) -> dict[str, Any]:
    t = _time(plant)
    out: dict[str, Any] = {"real_time_factor": None, "steps": int(t.size),
                           "sim_time_s": _num(t[-1] - t[0]) if t.size else None,
                           "wall_time_s": None, "exit_reason": None, "summary_recorded": False, "realtime": None}
    if run.has(RUN_SUMMARY) and run.counts()[RUN_SUMMARY]:
        rows = run.messages(RUN_SUMMARY)
        last = rows[-1]
        out["summary_recorded"] = True
        for name in ("real_time_factor", "sim_time_s", "wall_time_s"):
            if name in last:
                out[name] = _num(last[name])
        if isinstance(last.get("steps"), (int, float)):
            out["steps"] = int(last["steps"])
        if "exit_reason" in last:
            out["exit_reason"] = None if last["exit_reason"] is None else str(last["exit_reason"])
        if last.get("lateness_steps"):
            lateness = {f"lateness_{p}_s": _num(last.get(f"lateness_{p}_s")) for p in ("p50", "p99", "p999", "max")}
            margins = {f"window_margin_{p}_s": _num(last.get(f"window_margin_{p}_s")) for p in ("p50", "max")}
            out["realtime"] = {"steps": int(last["lateness_steps"]), "missed_deadlines": int(last["missed_deadlines"]),
                               **lateness, **margins}
    if out["real_time_factor"] is None:
        wall = _float(plant, "wall_time")
        if wall is not None and wall.size > 1 and np.isfinite(wall[[0, -1]]).all() and wall[-1] > wall[0]:
            out["real_time_factor"] = _num((t[-1] - t[0]) / (wall[-1] - wall[0]))
            out["wall_time_s"] = out["wall_time_s"] or _num(wall[-1] - wall[0])
    return out


def compute_metrics(run: Run, *, transient_s: float = 10.0, recovery_band_m: float = 0.05) -> dict:
    """All figures of METRIC_DOCS for one run, as a JSON-serialisable dict.

    transient_s: seconds after t0 left out of the "_ss" figures and of the
    first event's "before" window. recovery_band_m: the band (m) the
    position error must come back into for an event's recovery time.
    Raises LogError if the run lacks /plant/state or a reference.
    """
    if not (isinstance(transient_s, (int, float)) and math.isfinite(transient_s) and transient_s >= 0):
        raise ValueError(f"transient_s must be a finite number >= 0 (s), got {transient_s!r}")
    if not (isinstance(recovery_band_m, (int, float)) and math.isfinite(recovery_band_m) and recovery_band_m > 0):
        raise ValueError(f"recovery_band_m must be a finite number > 0 (m), got {recovery_band_m!r}")
    read_used_tables(run)
    t, e, x_ref, y_ref = _error_and_reference(run)
    plant = used_table(run, PLANT_STATE)
    ctrl = used_table(run, CONTROLLER_STATE) if run.has(CONTROLLER_STATE) else None
    t_plant = _time(plant)
    t0 = float(t_plant[0]) if t_plant.size else 0.0
    jumps = reference_jumps(t, x_ref, y_ref)

    def steady_at(times: np.ndarray) -> np.ndarray:
        return steady_mask(times, t0, transient_s, jumps)

    steady = e[steady_at(t)]
    abs_e = np.abs(e)
    velocity, velocity_ss = _velocity_rmse(run, plant, steady_at)
    energy, tv = _torque_figures(plant)
    energy_cmd, tv_cmd = _torque_figures(ctrl)
    metrics: dict[str, Any] = {
        "format": METRICS_FORMAT,
        "file": str(run.path),
        "partial": run.partial,
        "transient_s": float(transient_s),
        "recovery_band_m": float(recovery_band_m),
        "controller": run.metadata.get("run", {}).get("controller"),
        # the D^alpha implementation (hil.runner; None in a file recorded before it was written)
        "fractional_operator": run.metadata.get("run", {}).get("fractional_operator"),
        "samples": int(e.size),
        "position_rmse_m": _num(_rms(e)),
        "position_max_m": _num(e.max()) if e.size else None,
        "position_mean_m": _num(e.mean()) if e.size else None,
        "position_final_m": _num(e[-1]) if e.size else None,
        "reference_jumps": jumps,
        "position_rmse_ss_m": _num(_rms(steady)),
        "position_max_ss_m": _num(steady.max()) if steady.size else None,
        "iae": _num(_trapz(abs_e, t)),
        "ise": _num(_trapz(e * e, t)),
        "itae": _num(_trapz((t - t0) * abs_e, t)),
        "velocity_rmse": velocity,
        "velocity_rmse_ss": velocity_ss,
        "control_energy": energy,
        "control_energy_commanded": energy_cmd,
        "torque_total_variation": tv,
        "torque_total_variation_commanded": tv_cmd,
        "torque_saturation_fraction": _fraction(ctrl, "saturated"),
        "fault_fraction": _fraction(ctrl, "fault"),
        "events": _events(run, t, e, transient_s, recovery_band_m),
    }
    metrics.update(_summary(run, plant))
    metrics["bus"] = _bus(run)
    metrics["mavlink_messages"] = {topic[len(MAVLINK_PREFIX):]: n for topic, n in run.counts().items()
                                   if topic.startswith(MAVLINK_PREFIX)}
    metrics["adaptive_final"] = {}
    if ctrl is not None:
        for name, col in ctrl.items():
            if name.startswith(("KA_hat_", "KB_hat_")) and col.size and col.dtype != object:
                metrics["adaptive_final"][name] = _num(col[-1])
    return metrics


def write_metrics_json(metrics_by_run: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """Write {label: metrics} as indented JSON (strict: no NaN). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"format": METRICS_FORMAT, "runs": metrics_by_run}, indent=2, allow_nan=False)
    path.write_text(text + "\n")
    return path


def metric_value(metrics: Mapping[str, Any] | None, dotted: str) -> Any:
    """A figure of compute_metrics' result by dotted name ("bus.crc_failures"); None if absent."""
    value: Any = metrics
    for part in dotted.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    return value
