"""The HTML report of a tuning (``ddmr-hil tune``), from its files alone.

Input: DIR/tune.json (the definition, per controller the best trial, the
start trial at the default gains, the parameter importances Optuna computed
from the trials, and the trial values in order) and DIR/trials.csv (one row
per trial: its gains, value and per-scenario figures).

Output: one self-contained HTML file (PNGs embedded as base64): the budget
and the objective; per controller the convergence (each trial's value and
the best so far), the parameter importances, and the tuned gains against the
defaults (the paper's Table 1 where it gives them).

matplotlib through its object API (Figure + Agg), as logs/report.py.
"""
from __future__ import annotations

import html
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .report import _CSS, _img, _png, format_number

__all__ = ["write_tune_report"]


def _colour(i: int) -> str:
    return f"C{i % 10}"


def _plot_convergence(controllers: Sequence[str], per: Mapping[str, Any]) -> str | None:
    from matplotlib.figure import Figure

    if not any(per[c].get("values") for c in controllers):
        return None
    fig = Figure(figsize=(8, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    for i, c in enumerate(controllers):
        vals = per[c].get("values") or []
        if not vals:
            continue
        best, run = [], math.inf
        for v in vals:
            run = min(run, v)
            best.append(run)
        ax.plot(range(len(vals)), vals, "o", color=_colour(i), alpha=0.4, ms=4)
        ax.plot(range(len(vals)), best, "-", color=_colour(i), label=f"{c}: best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective")
    ax.set_yscale("log" if all(v > 0 for c in controllers for v in per[c].get("values") or [1]) else "linear")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _plot_importances(c: str, imp: Mapping[str, float] | None) -> str | None:
    from matplotlib.figure import Figure

    if not imp:
        return None
    names = list(imp)[::-1]
    fig = Figure(figsize=(6, 0.3 * len(names) + 1.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.barh(names, [imp[n] for n in names], color="C0")
    ax.set_xlabel("importance (PED-ANOVA, optuna.importance)")
    ax.set_title(c, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def _plot_gains(c: str, tuned: Mapping[str, float], defaults: Mapping[str, float]) -> str | None:
    from matplotlib.figure import Figure

    names = [n for n in defaults if n in tuned and defaults[n] > 0]
    if not names:
        return None
    fig = Figure(figsize=(7, 3))
    ax = fig.add_subplot(1, 1, 1)
    ax.bar(names, [tuned[n] / defaults[n] for n in names], color="C1")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_ylabel("tuned / default")
    ax.set_title(f"{c}: tuned gains against the defaults", fontsize=10)
    ax.tick_params(axis="x", labelrotation=45)
    fig.tight_layout()
    return _png(fig)


def write_tune_report(manifest: str | Path, table: str | Path, out: str | Path) -> Path:
    info = json.loads(Path(manifest).read_text())
    import csv

    with open(table, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    d = info["definition"]
    per = info["controllers"]
    controllers = d["controllers"]
    title = f"ddmr-hil tune: {d['name']}"
    meta = [("tuning file", d["tune_file"]), ("sampler", d["sampler"]), ("seed", d["seed"]),
            ("trials per controller", d["trials"]), ("batch", d["batch"]),
            ("robots per trial", d["samples"]), ("objective", d["objective"]["describe"]),
            ("failed run scores", d["objective"]["fail_value"]), ("transient_s", d["transient_s"]),
            ("training scenarios", ", ".join(f"{s['name']} ({s['file']})" for s in d["scenarios"])),
            ("drawn per trial", "; ".join(f"{q['key']}: {q['describe']}" for q in d["quantities"]) or "-")]
    body = [f"<h1>{html.escape(title)}</h1>",
            "<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(format_number(v))}</td></tr>"
                                for k, v in meta) + "</table>"]
    summary = []
    for c in controllers:
        p = per[c]
        b, s = p.get("best") or {}, p.get("start") or {}
        summary.append(f"<tr><th>{html.escape(c)}</th><td>{p['trials']}</td>"
                       f"<td>{format_number(s.get('value'))}</td><td>{format_number(b.get('value'))}</td>"
                       f"<td>{format_number(b.get('trial'))}</td></tr>")
    body.append("<h2>Best per controller</h2><table><thead><tr><th>controller</th><th>trials</th>"
                "<th>objective at the defaults (trial 0)</th><th>best objective</th><th>best trial</th></tr></thead>"
                f"<tbody>{''.join(summary)}</tbody></table>"
                "<p>Each trial draws its own robots (the same for every controller), so values of different "
                "trials differ by their robots as well as their gains.</p>")
    body.append("<h2>Convergence</h2>")
    body.append(_img("Objective of each trial (dots) and the best so far (line)", _plot_convergence(controllers, per)))
    for c in controllers:
        p = per[c]
        tuned = (p.get("best") or {}).get("gains") or {}
        defaults = p.get("defaults") or {}
        gains = {g["name"]: g for g in d["gains"][c]}
        imp = p.get("importances") or {}
        grows = "".join(f"<tr><th>{html.escape(n)}</th><td>{html.escape(gains[n]['describe'])}</td>"
                        f"<td>{format_number(defaults.get(n))}</td><td>{format_number(tuned.get(n))}</td>"
                        f"<td>{format_number(imp.get(n))}</td></tr>" for n in gains)
        body += [f"<h2>{html.escape(c)}</h2>",
                 "<table><thead><tr><th>gain</th><th>range</th><th>default (paper / project)</th><th>tuned</th>"
                 f"<th>importance</th></tr></thead><tbody>{grows}</tbody></table>",
                 _img(f"{c}: parameter importances", _plot_importances(c, imp)) if imp else
                 "<p>Importances: too few completed trials.</p>",
                 _img(f"{c}: tuned gains / defaults", _plot_gains(c, tuned, defaults))]
    body.append(f"<p>{len(rows)} trials in <code>{html.escape(str(table))}</code>.</p>")
    doc = (f"<!DOCTYPE html>\n<html><head><meta charset=utf-8><title>{html.escape(title)}</title>"
           f"<style>{_CSS}</style></head><body>\n" + "\n".join(b for b in body if b) + "\n</body></html>\n")
    out = Path(out)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(doc, encoding="utf-8")
    tmp.replace(out)
    return out
