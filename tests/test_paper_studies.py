"""Shortened paper studies (30 s of sim time, events scaled inside), and `ddmr-hil paper` end to end.

What must hold whatever the verdicts: every state finite, the position error
bounded after the transient, the error back inside 1 cm after each event.
Most runs are in-process (the same numbers as the full stack, shown below by
comparing one study run both ways); study 6.3 also runs over the full stack
through the command line, and its summary.json and report.html are checked
against the figures of the MCAP files they came from.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.paper import (
    STUDIES_DIR,
    controller_variant,
    load_studies,
    run_studies,
    shorten,
    with_value,
)
from hil.runner import run_scenario
from hil.scenario import ScenarioError, parse_scenario
from logs.metrics import position_error
from logs.paper_report import judge_study, study_metrics
from logs.reader import load_run

REPO = Path(__file__).resolve().parents[1]
SHORT = 30.0
TRANSIENT = 10.0
BOUND_M = 0.02       # position error after the transient, circle studies (6.4a's disturbance: ~33 mm at 120 s, FO)
BOUND_6_4A_M = 0.05
BAND_M = 0.01        # back within 1 cm after an event ...
RECOVERY_S = 10.0    # ... within 10 s


def _quick(study, controller):
    data = shorten(controller_variant(study.data, controller), SHORT)
    return parse_scenario(data, path=str(study.path))


@pytest.fixture(scope="module")
def studies():
    return {s.id: s for s in load_studies()}


def _quick_run(args):
    path, controller, out_dir = args
    (st,) = [s for s in load_studies() if str(s.path) == path]
    res = run_scenario(_quick(st, controller), out_dir=out_dir, in_process=True)
    assert res.ok, f"{st.id} {controller}: {res.error}"
    return res.mcap_path, study_metrics(res.mcap_path)


@pytest.fixture(scope="module")
def quick_run_files(studies, tmp_path_factory):
    """Every study with each of its controllers, shortened, in-process, two at a time:
    {(id, controller): (run.mcap, study_metrics)}."""
    from concurrent.futures import ProcessPoolExecutor

    root = tmp_path_factory.mktemp("paper_quick")
    keys = [(sid, c) for sid, st in studies.items() for c in st.compare]
    with ProcessPoolExecutor(2) as pool:
        done = list(pool.map(_quick_run, [(str(studies[sid].path), c, root / sid / c) for sid, c in keys]))
    return dict(zip(keys, done))


@pytest.fixture(scope="module")
def quick_runs(quick_run_files):
    return {k: met for k, (_, met) in quick_run_files.items()}


def test_the_five_studies_and_what_they_compare(studies):
    assert sorted(studies) == ["6.1", "6.2", "6.3", "6.4a", "6.4b"]
    for st in studies.values():
        assert st.compare[0] == "fo-sta-ac" and st.claim.endswith(".")
        judge_study(st.verdict, st.compare, {})  # a valid verdict table (raises otherwise)


def test_shorten_scales_event_times_and_the_concentric_switch_period(studies):
    d = shorten(studies["6.2"].data, 30.0)
    assert d["run"]["duration"] == 30.0 and d["events"][0]["t"] == pytest.approx(12.5)
    assert studies["6.2"].data["events"][0]["t"] == 50.0  # the original is left as it was
    sc = parse_scenario(shorten(studies["6.3"].data, 30.0), path="x")
    assert [e.t for e in sc.events] == [pytest.approx(15.0)]
    assert shorten(studies["6.1"].data, 60.0)["trajectory"]["switch_period"] == pytest.approx(20.0)  # 40 s default


def test_controller_variant_keeps_the_settings_the_other_controller_knows(studies):
    data = dict(studies["6.1"].data, controller={"name": "fo-sta-ac", "model_scale": 0.7, "lambda1": 0.2})
    smc = controller_variant(data, "smc-ac")
    assert smc["controller"] == {"name": "smc-ac", "model_scale": 0.7}
    assert with_value(smc, ["controller.k2"], 2.0, path="x").controller["k2"] == 2.0
    with pytest.raises(ScenarioError, match="k2"):
        with_value(smc, ["controller.k2"], -1.0, path="x")


@pytest.mark.parametrize("sid", ["6.1", "6.2", "6.3", "6.4a", "6.4b"])
def test_shortened_study_is_stable_and_bounded(quick_runs, studies, sid):
    for c in studies[sid].compare:
        met = quick_runs[sid, c]
        assert met["paper"]["finite_states"], (sid, c)
        assert met["steps"] == round(SHORT / 0.01)
        bound = BOUND_6_4A_M if sid == "6.4a" else BOUND_M
        # 6.1's steady state leaves out the re-approach after each 1 m jump of the reference
        assert met["position_max_ss_m"] < bound, (sid, c, met["position_max_ss_m"])
        assert len(met["reference_jumps"]) == (2 if sid == "6.1" else 0), (sid, met["reference_jumps"])


def test_shortened_6_1_tracks_between_the_jumps(studies, quick_run_files):
    """Concentric circles: the reference jumps 1 m every 10 s (scaled); 5 s after each jump the
    error is back below 2 cm, and at the jump it is the jump itself (1 m), not more."""
    for c in studies["6.1"].compare:
        t, e = position_error(load_run(quick_run_files["6.1", c][0]))
        for start in (5.0, 15.0, 25.0):
            sel = (t >= start) & (t < start + 5.0)
            assert e[sel].max() < BOUND_M, (c, start, e[sel].max())
        assert 0.95 < e[t >= TRANSIENT].max() < 1.05


@pytest.mark.parametrize("sid, t_event", [("6.2", 12.5), ("6.3", 15.0)])
def test_shortened_study_recovers_after_its_event(quick_runs, studies, sid, t_event):
    for c in studies[sid].compare:
        met = quick_runs[sid, c]
        (ev,) = met["events"]
        assert ev["t"] == pytest.approx(t_event) and ev["kind"] == "param_change"
        assert met["recovery_band_m"] == BAND_M
        assert ev["recovery_time_s"] is not None and ev["recovery_time_s"] <= RECOVERY_S, (sid, c, ev)
        assert ev["after"]["max_m"] < BAND_M
        # the event is felt: the error after it peaks above its peak before. (Not the RMSE: with
        # full fractional memory (gl-soe) FO-STA-AC's error in a 30 s study still falls with the
        # t^-alpha memory of e(0), so 6.2's RMSE after its event at 12.5 s came out 0.4 % below
        # the RMSE over the 2.5 s before it: 1.257 vs 1.262 mm; peaks 1.58 vs 1.46 mm.)
        assert ev["after"]["max_m"] > ev["before"]["max_m"]


def test_paper_figures_against_an_independent_computation(quick_run_files):
    """settle_rmse_m and the thirds, recomputed from the plant and reference tables by hand."""
    mcap, met = quick_run_files["6.3", "fo-sta-ac"]
    run = load_run(mcap)
    plant, ref = run.table("/plant/state"), run.table("/reference")
    assert np.array_equal(plant["t"], ref["t"])
    e = np.hypot(plant["x"] - ref["x_ref"], plant["y"] - ref["y_ref"])
    t = plant["t"]
    end = met["events"][0]["after"]["end_s"]
    last = e[(t >= end - 10.0) & (t < end)]
    assert last.size in (1000, 1001)
    assert met["paper"]["events"][0]["settle_rmse_m"] == pytest.approx(math.sqrt(np.mean(last ** 2)), rel=1e-12)
    ss = e[t >= TRANSIENT]
    n = ss.size // 3
    assert met["paper"]["rmse_first_third_ss_m"] == pytest.approx(math.sqrt(np.mean(ss[:n] ** 2)), rel=1e-12)
    assert met["paper"]["rmse_last_third_ss_m"] == pytest.approx(math.sqrt(np.mean(ss[-n:] ** 2)), rel=1e-12)


def test_cli_paper_6_3_over_the_full_stack(tmp_path, quick_runs):
    """`ddmr-hil paper --only 6.3 --quick` as a subprocess: controllers as their own processes, and
    summary.json / report.html saying what the MCAP files say."""
    out = tmp_path / "paper"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "paper", "--only", "6.3", "--quick", "--sensitivity",
                           "none", "--jobs", "2", "-o", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["format"] == "ddmr-hil-paper/1" and summary["shortened"] and summary["failed_runs"] == []
    assert summary["transport"].startswith("full stack")
    (study,) = summary["studies"]
    assert study["id"] == "6.3" and set(study["runs"]) == {"fo-sta-ac", "smc-ac"}
    by_ctrl = {}
    for c, r in study["runs"].items():
        assert r["ok"] and r["transport"] == "process"
        run = load_run(r["mcap"])
        assert run.metadata["run"]["transport"].startswith("process on socket:ddmr-")
        assert run.metadata["run"]["controller"] == c
        met = study_metrics(r["mcap"])
        by_ctrl[c] = met
        for key in ("position_rmse_ss_m", "position_max_ss_m", "iae", "control_energy"):
            assert r["metrics"][key] == met[key], (c, key)
        assert r["metrics"]["events"][0]["recovery_time_s"] == met["events"][0]["recovery_time_s"]
        # lockstep: the full stack gives the in-process run's numbers
        assert met["position_rmse_ss_m"] == pytest.approx(quick_runs["6.3", c]["position_rmse_ss_m"], rel=1e-9)
    judged = judge_study(tomllib.loads((STUDIES_DIR / "6_3_friction_change.toml").read_text())["scenario"]["verdict"],
                         ["fo-sta-ac", "smc-ac"], by_ctrl)
    assert study["verdict"] == judged["verdict"]
    assert [c["reason"] for c in study["checks"]] == [c["reason"] for c in judged["checks"]]
    page = (out / "report.html").read_text()
    assert study["claim"] in page and judged["verdict"] in page
    for c in judged["checks"]:
        assert c["reason"].split(":")[0] in page
    assert page.count("data:image/png;base64,") >= 5  # path, error/MSE, torques, velocities, estimates
    assert "Verdict rule" in page and "rmse_margin" in page
    assert f"6.3   {judged['verdict']}" in proc.stdout


def _one_sweep(tmp_path, study_file: str, edit):
    """Run one study file, 15 s, with edit(data) applied and all its sweeps: (study, its one sweep)."""
    import tomli_w

    d = tomllib.loads((STUDIES_DIR / study_file).read_text())
    edit(d)
    d["run"]["duration"] = 15.0
    sdir = tmp_path / "studies"
    sdir.mkdir()
    (sdir / study_file).write_text(tomli_w.dumps(d))
    evaluated, failed = run_studies(load_studies(sdir), tmp_path / "out", jobs=2, in_process=True,
                                    sensitivity="all", log=lambda s: None)
    assert failed == []
    (study,) = evaluated
    (sweep,) = study["sensitivity"]
    return study, sweep


def test_sensitivity_runs_in_process_and_repeats_the_study_at_its_own_value(tmp_path):
    """A noise sweep of 6.4b (15 s): the point at the study's own sigma gives the main run's figures
    exactly, no noise gives less error, and the sweep's logs are not kept."""
    def edit(d):
        d["scenario"]["sensitivity"] = [dict(next(sw for sw in d["scenario"]["sensitivity"]
                                                 if sw["keys"] == ["noise.sigma_v", "noise.sigma_w"]),
                                             values=[0.0, 0.05])]

    study, sweep = _one_sweep(tmp_path, "6_4b_sensor_noise.toml", edit)
    assert sweep["paper_value"] == 0.05
    pts = {p["value"]: p["metrics"] for p in sweep["points"]}
    main = study["runs"]["fo-sta-ac"]["metrics"]
    assert pts[0.05]["position_rmse_ss_m"] == main["position_rmse_ss_m"]
    assert pts[0.0]["position_rmse_ss_m"] < pts[0.05]["position_rmse_ss_m"]
    assert set(sweep["verdicts"]) == {"0.0", "0.05"}
    assert not (tmp_path / "out" / study["name"] / "sensitivity").exists()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["studies"][0]["sensitivity"][0]["points"]


def test_a_gain_only_the_subject_has_keeps_the_baselines_study_run_at_every_value(tmp_path):
    """6.1's alpha sweep (15 s): SMC-AC has no alpha, so its study run stands at each value and
    every value still gets a verdict; FO-STA-AC's point at the paper's alpha is its study run."""
    def edit(d):
        d["scenario"]["sensitivity"] = [dict(next(sw for sw in d["scenario"]["sensitivity"]
                                                 if sw["keys"] == ["controller.alpha"]), values=[0.81, 0.95])]

    study, sweep = _one_sweep(tmp_path, "6_1_model_uncertainty.toml", edit)
    assert [(p["controller"], p["value"]) for p in sweep["points"]] == [
        ("fo-sta-ac", 0.81), ("fo-sta-ac", 0.95), ("smc-ac", 0.81), ("smc-ac", 0.95)]  # the subject first
    smc = [p for p in sweep["points"] if p["controller"] == "smc-ac"]
    assert all(p["from_study_run"] for p in smc)
    assert all(p["metrics"] == study["runs"]["smc-ac"]["metrics"] for p in smc)
    fo = {p["value"]: p["metrics"] for p in sweep["points"] if p["controller"] == "fo-sta-ac"}
    assert fo[0.81]["position_rmse_ss_m"] == study["runs"]["fo-sta-ac"]["metrics"]["position_rmse_ss_m"]
    assert fo[0.95]["position_rmse_ss_m"] != fo[0.81]["position_rmse_ss_m"]
    assert set(sweep["verdicts"]) == {"0.81", "0.95"}
    assert "smc-ac has no such setting" in (tmp_path / "out" / "report.html").read_text()


def test_a_failed_run_gives_exit_status_1_naming_it(tmp_path, capsys):
    """A controller that cannot answer within 1 us is declared hung: the command says which run."""
    from hil.cli import main

    d = tomllib.loads((STUDIES_DIR / "6_4b_sensor_noise.toml").read_text())
    d["run"].update(duration=0.5, answer_timeout=1e-6)
    import tomli_w

    (tmp_path / "6_4b_sensor_noise.toml").write_text(tomli_w.dumps(d))
    rc = main(["paper", "--studies", str(tmp_path), "-o", str(tmp_path / "out"), "--jobs", "1",
               "--sensitivity", "none"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "run failed: 6.4b fo-sta-ac: controller process" in err  # hung: silent or not answering
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["studies"][0]["verdict"] == "undetermined" and summary["failed_runs"]


def test_bad_input_names_the_key(tmp_path):
    from hil.cli import main

    assert main(["paper", "--only", "9.9", "-o", str(tmp_path)]) == 2
    (tmp_path / "6_9_x.toml").write_text('[scenario]\nclaim = "x."\ncompare = ["nope"]\n')
    with pytest.raises(ScenarioError, match="scenario.compare"):
        load_studies(tmp_path)


def test_operator_sensitivity_names_its_values_and_runs_whatever_the_verdict(tmp_path):
    """6.1's operator sweep (15 s) with gl-full and gl-soe: named values, the default marked as the
    study's own value, both operators within a few micrometres of each other (gl-soe is within 1e-7
    of gl-full on D^alpha), and each run's metrics name the operator it used."""
    def edit(d):
        (sw,) = [sw for sw in d["scenario"]["sensitivity"] if sw["keys"] == ["controller.fractional_method"]]
        assert sw["always"] is True
        d["scenario"]["sensitivity"] = [dict(sw, values=["gl-full", "gl-soe"])]

    study, sweep = _one_sweep(tmp_path, "6_1_model_uncertainty.toml", edit)
    assert sweep["paper_value"] == "gl-soe"
    fo = {p["value"]: p["metrics"] for p in sweep["points"] if p["controller"] == "fo-sta-ac"}
    assert fo["gl-full"]["fractional_operator"] == "gl-full"
    assert fo["gl-soe"]["fractional_operator"].startswith("gl-soe (exact window 64 samples")
    assert study["runs"]["fo-sta-ac"]["metrics"]["fractional_operator"] == fo["gl-soe"]["fractional_operator"]
    assert abs(fo["gl-full"]["position_rmse_ss_m"] - fo["gl-soe"]["position_rmse_ss_m"]) < 5e-6
    assert set(sweep["verdicts"]) == {"'gl-full'", "'gl-soe'"}
    page = (tmp_path / "out" / "report.html").read_text()
    assert "gl-soe (default)" in page and "What these figures rest on" in page
