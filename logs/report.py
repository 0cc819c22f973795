"""One self-contained HTML report (and metrics.json) for one or more runs.

The plots are the paper's (section 6): the XY path against the reference,
the position error and its running mean square (the paper's "MSE" curves),
the wheel torques, v and w against their references, the adaptive
estimates; scenario events are vertical lines. Several runs are overlaid
and compared in one table. PNGs are embedded as base64, so the file can be
mailed or attached to CI results as it is.

matplotlib is used through its object API (Figure + Agg canvas), not
pyplot: no global backend switch, no GUI, safe in a headless process.
Long runs are decimated for plotting only (min/max per bucket, so spikes
stay visible); the metrics always use every sample.
"""
from __future__ import annotations

import base64
import html
import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .metrics import (METRIC_DOCS, _float, _time, compute_metrics, metric_value, position_error, used_table,
                      write_metrics_json)
from .reader import Run, load_run
from .topics import CONTROLLER_STATE, EVENTS, META_RUN, META_SCENARIO, PLANT_STATE, REFERENCE

__all__ = ["format_number", "write_report", "COMPARED_METRICS"]

MAX_PLOT_POINTS = 4000

# Figures in the comparison table; for those marked True, lower is better
# and the best run is shown in bold.
COMPARED_METRICS: list[tuple[str, bool]] = [
    ("position_rmse_m", True), ("position_rmse_ss_m", True), ("position_max_m", True),
    ("position_max_ss_m", True), ("position_final_m", True), ("iae", True), ("ise", True), ("itae", True),
    ("velocity_rmse.v", True), ("velocity_rmse.w", True), ("velocity_rmse_ss.v", True),
    ("velocity_rmse_ss.w", True), ("control_energy", True), ("control_energy_commanded", True),
    ("torque_total_variation.L", True), ("torque_total_variation.R", True),
    ("torque_saturation_fraction", True), ("fault_fraction", True),
    ("real_time_factor", False), ("steps", False), ("sim_time_s", False),
    ("bus.crc_failures", False), ("bus.counter_gaps", False), ("bus.timeouts", False),
]


def format_number(value: Any) -> str:
    """How the report prints a figure (6 significant digits; '-' for None)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else "-"
    return str(value)



def _unit(dotted: str) -> str:
    prefix = dotted.rsplit(".", 1)[0] + "." if "." in dotted else ""
    for name, unit, _ in METRIC_DOCS:
        # grouped rows of METRIC_DOCS: "bus.crc_failures, counter_gaps, ..."
        names = [n.strip() for n in name.split(",")]
        names = names[:1] + [prefix + n if prefix and not n.startswith(prefix) else n for n in names[1:]]
        if dotted in names:
            return unit
    return ""


def _decimate_index(n: int, max_points: int = MAX_PLOT_POINTS) -> np.ndarray:
    """Indices to plot: all if few, else evenly spaced ones (for the XY path, where spikes do not matter)."""
    return np.arange(n) if n <= max_points else np.linspace(0, n - 1, max_points).astype(int)


def _minmax(t: np.ndarray, y: np.ndarray, max_points: int = MAX_PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    n = y.size
    if n <= max_points:
        return t, y
    bucket = int(math.ceil(n / (max_points / 2)))
    whole = (n // bucket) * bucket
    blocks = y[:whole].reshape(-1, bucket)
    filled = np.where(np.isfinite(blocks), blocks, np.nanmean(blocks) if np.isfinite(blocks).any() else 0.0)
    base = np.arange(blocks.shape[0]) * bucket
    idx = np.concatenate([base + np.argmin(filled, axis=1), base + np.argmax(filled, axis=1),
                          np.arange(whole, n), [0, n - 1]])
    idx = np.unique(idx)
    return t[idx], y[idx]


def _png(fig) -> str:
    # every figure here is one column of axes; a figure title needs room above the first one
    if fig.get_layout_engine() is None:  # a caller's own layout (the sweep report's) stays
        _fixed_margins(fig, len(fig.axes), top=0.7 if fig.get_suptitle() else 0.4)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _fixed_margins(fig, rows: int, *, left: float = 0.85, right: float = 0.2, top: float = 0.4,
                   bottom: float = 0.5, gap: float = 0.75) -> None:
    """Margins in inches, set once: matplotlib's constrained layout measures every text
    again at each draw and costs about half the report's plotting time (the report is
    part of `ddmr-hil run`'s exit)."""
    w, h = fig.get_size_inches()
    axes_h = (h - top - bottom - gap * (rows - 1)) / rows
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        hspace=gap / axes_h)


def _new_figure(rows: int, height: float = 2.6):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.5, 0.6 + height * rows))
    axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
    return fig, axes


def _event_lines(ax, events: list[tuple[float, str]], label: bool) -> None:
    for t, kind in events:
        ax.axvline(t, color="0.45", linestyle=":", linewidth=1.0)
        if label:
            ax.annotate(kind, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -10),
                        textcoords="offset points", fontsize=7, color="0.3", rotation=0)


class _RunData:
    """What the plots need from one run, read once."""

    def __init__(self, run: Run, label: str):
        self.run, self.label = run, label
        self.plant = used_table(run, PLANT_STATE)
        self.ctrl = used_table(run, CONTROLLER_STATE) if run.has(CONTROLLER_STATE) else None
        self.t_plant = _time(self.plant)
        self.t_err, self.err = position_error(run)
        self.events: list[tuple[float, str]] = []
        if run.has(EVENTS):
            ev = used_table(run, EVENTS)
            kinds = ev.get("kind", np.array([""] * len(ev["log_time"]), dtype=object))
            self.events = [(float(t), str(k)) for t, k in zip(_time(ev), kinds)]
        self.t_ctrl = _time(self.ctrl) if self.ctrl is not None else None

    def ref_xy(self) -> tuple[np.ndarray, np.ndarray] | None:
        for topic in (REFERENCE, CONTROLLER_STATE):
            if self.run.has(topic):
                table = used_table(self.run, topic)
                if "x_ref" in table and "y_ref" in table:
                    return _float(table, "x_ref"), _float(table, "y_ref")
        return None


def _plot_xy(data: list[_RunData]) -> str:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    drawn: list[tuple[np.ndarray, np.ndarray]] = []
    for i, d in enumerate(data):
        ref = d.ref_xy()
        same = any(r[0].shape == ref[0].shape and np.allclose(r[0], ref[0], equal_nan=True)
                   and np.allclose(r[1], ref[1], equal_nan=True) for r in drawn) if ref is not None else True
        if not same:  # one line per distinct reference
            idx = _decimate_index(ref[0].size)
            ax.plot(ref[0][idx], ref[1][idx], color="k" if not drawn else f"C{i}", linestyle="--",
                    linewidth=1.0, alpha=0.8, label="reference" if not drawn else f"reference ({d.label})")
            drawn.append(ref)
        x, y = _float(d.plant, "x"), _float(d.plant, "y")
        idx = _decimate_index(x.size)
        ax.plot(x[idx], y[idx], color=f"C{i}", linewidth=1.3, label=d.label)
        ax.plot(x[:1], y[:1], "o", color=f"C{i}", markersize=4)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Path in the plane (dot: start)")
    return _png(fig)


def _plot_error(data: list[_RunData]) -> str:
    fig, (ax_e, ax_mse) = _new_figure(2)
    for i, d in enumerate(data):
        t, e = d.t_err, d.err
        running = np.cumsum(e * e) / np.arange(1, e.size + 1) if e.size else e
        ax_e.plot(*_minmax(t, e), color=f"C{i}", linewidth=1.0, label=d.label)
        ax_mse.plot(*_minmax(t, running), color=f"C{i}", linewidth=1.2, label=d.label)
    for ax in (ax_e, ax_mse):
        _event_lines(ax, data[0].events, ax is ax_e)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    ax_e.set_ylabel("e [m]")
    ax_e.set_title("Position error |(x, y) - (x_ref, y_ref)|")
    ax_mse.set_ylabel("MSE [m^2]")
    ax_mse.set_title("Running mean square error (1/k) sum e_i^2")
    ax_mse.set_xlabel("sim time [s]")
    return _png(fig)


def _plot_pairs(data: list[_RunData], specs: list[tuple[str, str, str, str]], kinds: tuple[str, str],
                title: str) -> str | None:
    """One subplot per (plant field, controller field, ylabel, subplot title);
    kinds names the two series (e.g. "applied", "commanded")."""
    if not any(name in d.plant for d in data for name, _, _, _ in specs):
        return None
    fig, axes = _new_figure(len(specs))
    for ax, (name, ref_name, ylabel, sub) in zip(axes, specs):
        for i, d in enumerate(data):
            prefix = f"{d.label} " if len(data) > 1 else ""
            y = _float(d.plant, name)
            if y is not None:
                ax.plot(*_minmax(d.t_plant, y), color=f"C{i}", linewidth=1.0, label=f"{prefix}{name} {kinds[0]}")
            ref = _float(d.ctrl, ref_name) if d.ctrl is not None else None
            if ref is not None:
                ax.plot(*_minmax(d.t_ctrl, ref), color=f"C{i}", linestyle="--", linewidth=1.0, alpha=0.8,
                        label=f"{prefix}{ref_name} {kinds[1]}")
        _event_lines(ax, data[0].events, ax is axes[0])
        ax.set_ylabel(ylabel)
        ax.set_title(sub, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("sim time [s]")
    fig.suptitle(title)
    return _png(fig)


def _plot_estimates(data: list[_RunData]) -> str | None:
    groups = [("KA_hat_", "KA_hat (adaptive estimate)"), ("KB_hat_", "KB_hat (adaptive estimate)")]
    if not any(d.ctrl is not None and any(k.startswith(p) for k in d.ctrl for p, _ in groups) for d in data):
        return None
    fig, axes = _new_figure(2)
    styles = ["-", "--", "-.", ":"]
    for ax, (prefix, sub) in zip(axes, groups):
        for i, d in enumerate(data):
            if d.ctrl is None:
                continue
            names = sorted(k for k in d.ctrl if k.startswith(prefix) and d.ctrl[k].dtype != object)
            for s, name in enumerate(names):
                y = _float(d.ctrl, name)
                ax.plot(*_minmax(d.t_ctrl, y), color=f"C{i}", linestyle=styles[s % 4], linewidth=1.0,
                        label=f"{name} {d.label}" if len(data) > 1 else name)
        _event_lines(ax, data[0].events, ax is axes[0])
        ax.set_title(sub, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1].set_xlabel("sim time [s]")
    return _png(fig)


def _draw(plots: list, jobs: int) -> list[str | None]:
    """Each plot's PNG (base64), drawn by ``jobs`` processes: this one and forked children, each
    taking every jobs-th plot (the data is read already and shared by the fork). A child that
    fails leaves its plots to this process, so an error shows as it would have."""
    jobs = max(1, min(int(jobs), len(plots)))
    if jobs == 1 or not hasattr(os, "fork"):
        return [f() for f in plots]
    import pickle

    children = []
    for j in range(1, jobs):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: draw its share, hand it over, and end without any cleanup of the parent's
            status = 1
            try:
                os.close(r)
                with os.fdopen(w, "wb") as pipe:
                    pickle.dump([plots[i]() for i in range(j, len(plots), jobs)], pipe)
                status = 0
            finally:
                os._exit(status)
        os.close(w)
        children.append((j, pid, r))
    out: list[str | None] = [None] * len(plots)
    for i in range(0, len(plots), jobs):
        out[i] = plots[i]()
    for j, pid, r in children:
        with os.fdopen(r, "rb") as pipe:
            raw = pipe.read()
        _, status = os.waitpid(pid, 0)
        share = range(j, len(plots), jobs)
        got = pickle.loads(raw) if status == 0 and raw else None
        if not (isinstance(got, list) and len(got) == len(share)):
            got = [plots[i]() for i in share]
        for i, png in zip(share, got):
            out[i] = png
    return out


def _img(title: str, png: str | None) -> str:
    if png is None:
        return ""
    return (f'<figure><img alt="{html.escape(title)}" src="data:image/png;base64,{png}">'
            f"<figcaption>{html.escape(title)}</figcaption></figure>\n")


def _comparison_table(labels: list[str], metrics: list[Mapping[str, Any]]) -> str:
    head = "".join(f"<th>{html.escape(lb)}</th>" for lb in labels)
    rows = ["<tr><th>controller</th><td class=u></td>"
            + "".join(f"<td>{html.escape(format_number(m.get('controller')))}</td>" for m in metrics) + "</tr>"]
    if any(m.get("fractional_operator") not in (None, "none") for m in metrics):
        rows.append("<tr><th>D^alpha operator</th><td class=u></td>"
                    + "".join(f"<td>{html.escape(str(m.get('fractional_operator') or '-'))}</td>" for m in metrics)
                    + "</tr>")
    for name, lower_is_better in COMPARED_METRICS:
        values = [metric_value(m, name) for m in metrics]
        if all(v is None for v in values):
            continue
        best = None
        numeric = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if lower_is_better and len(metrics) > 1 and len(numeric) > 1:
            best = min(numeric)
        cells = []
        for v in values:
            text = html.escape(format_number(v))
            cells.append(f"<td><b>{text}</b></td>" if best is not None and v == best else f"<td>{text}</td>")
        rows.append(f"<tr><th>{html.escape(name)}</th><td class=u>{html.escape(_unit(name))}</td>{''.join(cells)}</tr>")
    return (f"<table><thead><tr><th>figure</th><th>unit</th>{head}</tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>\n")


def _events_table(label: str, metrics: Mapping[str, Any]) -> str:
    events = metrics.get("events") or []
    if not events:
        return ""
    rows = []
    for ev in events:
        b, a = ev["before"], ev["after"]
        rows.append("<tr>" + "".join(f"<td>{html.escape(format_number(v))}</td>" for v in (
            ev["t"], ev["kind"], ev["detail"], ev["recovery_time_s"], b["rmse_m"], a["rmse_m"], a["max_m"])) + "</tr>")
    return (f"<h3>Events: {html.escape(label)}</h3><table><thead><tr><th>t [s]</th><th>kind</th><th>detail</th>"
            f"<th>recovery [s] (band {format_number(metrics.get('recovery_band_m'))} m)</th>"
            "<th>rmse before [m]</th><th>rmse after [m]</th><th>max after [m]</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>\n")


def _run_section(label: str, run: Run, metrics: Mapping[str, Any]) -> str:
    info = run.metadata.get(META_RUN, {})
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in sorted(info.items()))
    bus = metrics.get("bus", {})
    bus_rows = "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(format_number(v) if not isinstance(v, dict) else ', '.join(f'{a}: {b}' for a, b in v.items()) or '-')}</td></tr>"
        for k, v in bus.items())
    scenario = run.metadata.get(META_SCENARIO, {})
    toml = scenario.get("toml")
    warn = ("<p class=warn>Partial recording: the writer was stopped before closing the file; "
            "figures cover the complete chunks only.</p>") if run.partial else ""
    parts = [f"<h3>Run: {html.escape(label)}</h3>{warn}<p><code>{html.escape(str(run.path))}</code>",
             f" ({'exit: ' + html.escape(str(metrics.get('exit_reason'))) if metrics.get('exit_reason') else 'no run summary'})</p>",
             f"<table>{rows}</table>" if rows else "",
             f"<h4>Bus</h4><table>{bus_rows}</table>" if bus_rows else "",
             _events_table(label, metrics)]
    if toml:
        parts.append(f"<details><summary>Scenario {html.escape(scenario.get('path', ''))}</summary>"
                     f"<pre>{html.escape(toml)}</pre></details>")
    return "\n".join(parts)


_CSS = """body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1000px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1em}th,td{border:1px solid #ccc;padding:2px 8px;text-align:left;font-size:13px}
td.u{color:#666}figure{margin:1em 0}img{max-width:100%}figcaption{font-size:12px;color:#555}
.warn{color:#a40;font-weight:bold}pre{background:#f6f6f6;padding:.5em;font-size:12px}"""


def write_report(runs: Sequence[str | Path], out_dir: str | Path, *, labels: Sequence[str] | None = None,
                 transient_s: float = 10.0, recovery_band_m: float = 0.05, jobs: int = 1) -> Path:
    """Write out_dir/metrics.json and out_dir/report.html for ``runs``; return the HTML path.

    labels: one per run (default: file names without extension, numbered
    when they repeat). jobs: processes drawing the figures (forked once the
    data is read; the same PNGs). Raises logs.reader.LogError for an
    unreadable run.
    """
    paths = [Path(p) for p in runs]
    if not paths:
        raise ValueError("write_report needs at least one run")
    if labels is None:
        stems = [p.stem for p in paths]
        labels = [s if stems.count(s) == 1 else f"{s} ({i + 1})" for i, s in enumerate(stems)]
    labels = [str(lb) for lb in labels]
    if len(labels) != len(paths):
        raise ValueError(f"labels: {len(labels)} given for {len(paths)} runs")
    if len(set(labels)) != len(labels):
        raise ValueError(f"labels must be distinct, got {labels}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    loaded = [load_run(p) for p in paths]
    metrics = [compute_metrics(r, transient_s=transient_s, recovery_band_m=recovery_band_m) for r in loaded]
    write_metrics_json(dict(zip(labels, metrics)), out / "metrics.json")

    data = [_RunData(r, lb) for r, lb in zip(loaded, labels)]
    plots = [
        ("Path in the plane against the reference", lambda: _plot_xy(data)),
        ("Position error and running MSE", lambda: _plot_error(data)),
        ("Wheel torques (solid: applied, dashed: commanded)", lambda: _plot_pairs(
            data, [("tau_L", "tau_L", "tau_L [N m]", "left wheel"), ("tau_R", "tau_R", "tau_R [N m]", "right wheel")],
            ("applied", "commanded"), "Wheel torques")),
        ("Linear and angular velocity against their references", lambda: _plot_pairs(
            data, [("v", "v_ref", "v [m/s]", "linear velocity"), ("w", "w_ref", "w [rad/s]", "angular velocity")],
            ("(plant)", "(controller)"), "Velocities")),
        ("Adaptive estimates", lambda: _plot_estimates(data)),
    ]
    figures = list(zip([t for t, _ in plots], _draw([f for _, f in plots], jobs)))
    title = "ddmr-hil report: " + ", ".join(labels)
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>Steady-state figures (_ss) leave out the first {format_number(float(transient_s))} s. "
            "Definitions: <code>logs/metrics.py</code> (METRIC_DOCS).</p>",
            "<h2>Figures</h2>", _comparison_table(labels, metrics),
            "<h2>Plots</h2>", *(_img(t, p) for t, p in figures),
            "<h2>Runs</h2>", *(_run_section(lb, r, m) for lb, r, m in zip(labels, loaded, metrics))]
    doc = (f"<!DOCTYPE html>\n<html><head><meta charset=utf-8><title>{html.escape(title)}</title>"
           f"<style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path
