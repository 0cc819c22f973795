"""ddmr-hil tune: a small tuning (two controllers, three trials each, 1.5 s runs) is the same on local
workers and on Dask, resumes without redoing anything, improves on the starting gains, and its
best.toml loads as a scenario fragment; the tuning file's errors name the key."""
from __future__ import annotations

import csv
import tomllib
from pathlib import Path

import pytest

from hil.cli import main
from hil.experiments.tuning import TuneError, draws, evaluate, load_gains, load_tune, parse_tune, run_tune
from hil.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parent.parent
CIRCLE = ROOT / "scenarios" / "training" / "circle_3m.toml"
SMALL = f"""
[tune]
name = "small"
controllers = ["fo-sta-ac", "smc-ac"]
trials = 3
batch = 2
seed = 4
transient_s = 0.5
[objective]
metric = "position_rmse_ss_m"
weights = {{ "torque_total_variation.L" = 1e-4 }}
[[scenario]]
file = "{CIRCLE}"
set = {{ "run.duration" = 1.5 }}
[vary]
"plant.m" = {{ dist = "uniform", low = 8.0, high = 10.0 }}
[gains.fo-sta-ac]
k1 = {{ low = 0.3, high = 8.0, log = true }}
k_x = "default"
[gains.smc-ac]
k1 = {{ low = 0.3, high = 8.0, log = true }}
"""


def trials(out: Path) -> list[dict]:
    with open(out / "trials.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tune")
    path = tmp / "small.toml"
    path.write_text(SMALL)
    out = tmp / "local"
    assert main(["tune", str(path), "-o", str(out), "--workers", "2"]) == 0
    return path, out


def test_every_trial_is_in_the_table_and_trial_0_is_at_the_defaults(local):
    _, out = local
    rows = trials(out)
    assert [(r["controller"], r["trial"], r["state"]) for r in rows] == [
        (c, str(i), "COMPLETE") for c in ("fo-sta-ac", "smc-ac") for i in range(3)]
    assert rows[0]["start"] == "true" and float(rows[0]["gain.k1"]) == 1.5 and float(rows[0]["gain.k_x"]) == 1.0
    assert all(0 < float(r["value"]) < 1 for r in rows)
    assert (out / "report.html").read_text().count("data:image/png;base64,") >= 3  # convergence, importances, gains


def test_dask_cluster_gives_the_same_trials(local, tmp_path):
    distributed = pytest.importorskip("distributed")
    path, out = local
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=1, host="127.0.0.1",
                                  protocol="tcp", dashboard_address=None) as cluster:
        res = run_tune(load_tune(path), tmp_path / "dask", dask=cluster.scheduler_address, report=False)
    assert res.executed_trials == 6
    assert trials(tmp_path / "dask") == trials(out)


def test_resume_redoes_nothing(local):
    path, out = local
    before = trials(out)
    res = run_tune(load_tune(path), out, workers=2, report=False)
    assert res.executed_trials == 0 and trials(out) == before


def test_tuned_gains_beat_the_starting_gains_on_the_training_scenario(local, tmp_path):
    path, out = local
    spec = load_tune(path)
    best = load_gains(out / "best.toml")
    start = {"k1": 1.5, "k_x": 1.0}
    # the same robots for both (trial 0's draws): the improvement is the gains'
    assert evaluate(spec, "fo-sta-ac", best["fo-sta-ac"], 0, tmp_path) < evaluate(spec, "fo-sta-ac", start, 0, tmp_path)


def test_best_toml_loads_as_a_scenario_fragment(local):
    _, out = local
    data = tomllib.loads((out / "best.toml").read_text())
    base = tomllib.loads(CIRCLE.read_text())
    for table in data["controller"]:
        sc = parse_scenario({**base, "controller": table}, path="x")
        assert sc.controller_name == table["name"]
        assert all(sc.controller[k] == v for k, v in table.items() if k != "name")
    frag = tomllib.loads((out / "best" / "smc-ac.toml").read_text())
    assert parse_scenario({**base, **frag}, path="x").controller_name == "smc-ac"


def test_draws_are_per_trial_and_common_to_the_controllers(local):
    path, _ = local
    spec = load_tune(path)
    assert draws(spec, 0) != draws(spec, 1)
    assert draws(spec, 2) == draws(load_tune(path), 2)  # by trial number alone (not by the budget or workers)
    assert 8.0 <= draws(spec, 1)[0]["plant.m"] <= 10.0


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["tune"].pop("trials"), "tune.trials"),
    (lambda d: d["tune"].update(sampler="grid"), "tune.sampler"),
    (lambda d: d["objective"].update(metric="nope"), "objective.metric"),
    (lambda d: d["gains"]["smc-ac"].update(alpha={"low": 0.1, "high": 0.9}), "gains.smc-ac.alpha"),
    (lambda d: d["gains"]["smc-ac"].update(k1={"low": 0.0, "high": 1.0, "log": True}), "gains.smc-ac.k1.low"),
    (lambda d: d["gains"]["smc-ac"].update(k1={"low": 2.0, "high": 1.0}), "gains.smc-ac.k1.high"),
    (lambda d: d["vary"].update({"plant.c_r": {"dist": "list", "values": [1.0]}}), "vary.plant.c_r"),
    (lambda d: d["scenario"][0].update(file=str(ROOT / "scenarios" / "paper" / "6_3_friction_change.toml")),
     "scenario[0].file"),
    (lambda d: d["scenario"][0]["set"].update({"controller.k1": 2.0}), "scenario[0].set.controller.k1"),
])
def test_bad_tuning_file_names_the_key(edit, key):
    data = tomllib.loads(SMALL)
    edit(data)
    with pytest.raises(TuneError) as e:
        parse_tune(data, path="t.toml")
    assert e.value.key == key and str(e.value).startswith(f"t.toml: {key} = ")


def test_shipped_tuning_file_is_valid():
    from hil.resources import packaged

    spec = load_tune(packaged("tuning", "fair.toml"))
    assert spec.controllers == ("fo-sta-ac", "smc-ac") and len(spec.scenarios) == 2
    assert {g.name for g in spec.gains["fo-sta-ac"]} >= {"k1", "k2", "mu", "lambda1", "alpha"}
    assert all(load_scenario(s.file).name != "paper" for s in spec.scenarios)


def test_paper_with_tuned_gains_judges_every_claim_twice(local, tmp_path, capsys):
    import json

    _, out = local
    rc = main(["paper", "--only", "6.3", "--duration", "3", "--in-process", "--sensitivity", "none", "--jobs", "2",
               "--gains", str(out / "best.toml"), "-o", str(tmp_path / "paper")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "paper gains" in printed and "tuned gains" in printed
    (study,) = json.loads((tmp_path / "paper" / "summary.json").read_text())["studies"]
    assert study["tuned"]["gains"]["fo-sta-ac"] == load_gains(out / "best.toml")["fo-sta-ac"]
    assert study["tuned"]["runs"]["fo-sta-ac"]["metrics"] != study["runs"]["fo-sta-ac"]["metrics"]
    page = (tmp_path / "paper" / "report.html").read_text()
    assert "verdict after equal tuning" in page and "After equal tuning" in page


def test_a_batch_cut_by_an_interruption_is_finished_with_its_asked_gains(local, tmp_path):
    """A call that asked trial 0 and stopped before telling it (Ctrl-C, a killed machine) leaves it
    RUNNING in the storage: the next call runs it with the gains it was asked with and goes on to the
    same trials as an uninterrupted tuning."""
    from optuna.trial import TrialState

    from hil.experiments import tuning

    path, out = local
    spec = load_tune(path)
    tuning._quiet_optuna()
    study = tuning._study(spec, "fo-sta-ac", tuning._storage(tmp_path))
    study.ask({g.name: g.distribution() for g in spec.gains["fo-sta-ac"]})
    assert [t.state for t in study.trials] == [TrialState.RUNNING]
    res = run_tune(spec, tmp_path, workers=0, report=False)
    assert res.executed_trials == 6
    assert trials(tmp_path) == trials(out)
