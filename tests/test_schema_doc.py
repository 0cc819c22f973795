"""One declared-schema machinery (controller.params) for every input file, and the docs generated from it."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from controller.params import REQUIRED, Param, Section, markdown_table, validate
from hil.cli import main
from hil.schema_doc import PAGES, page

ROOT = Path(__file__).resolve().parent.parent


class Bad(ValueError):
    def __init__(self, key, value, reason):
        super().__init__(f"{key} = {value!r}: {reason}")
        self.key, self.value, self.reason = key, value, reason


SEC = Section("run", (
    Param("duration", float, 120.0, "how long", "s", lo=0.0, lo_open=True),
    Param("steps", int, REQUIRED, "how many", lo=1, missing="give the step count"),
    Param("mode", str, "lockstep", "pacing", choices=("lockstep", "realtime")),
    Param("ratio", float, 0.5, "a fraction", lo=0.0, hi=1.0, hi_open=True),
    Param("names", list, ["a"], "names", item=str, min_items=1),
))


@pytest.mark.parametrize("given, key, value, words", [
    ({"steps": 3, "duraton": 5.0}, "run.duraton", 5.0, "did you mean 'duration'?"),
    ({"steps": 3, "colour": 1}, "run.colour", 1, "unknown key; known: duration, steps, mode, ratio, names"),
    ({}, "run.steps", None, "missing: give the step count"),
    ({"steps": 3.0}, "run.steps", 3.0, "must be a whole number"),
    ({"steps": True}, "run.steps", True, "must be a number"),
    ({"steps": 0}, "run.steps", 0, "must be >= 1"),
    ({"steps": 3, "duration": 0}, "run.duration", 0, "must be > 0"),
    ({"steps": 3, "duration": math.inf}, "run.duration", math.inf, "must be a finite number"),
    ({"steps": 3, "ratio": 1.0}, "run.ratio", 1.0, "must be in [0, 1)"),
    ({"steps": 3, "mode": "fast"}, "run.mode", "fast", "must be one of lockstep, realtime"),
    ({"steps": 3, "names": []}, "run.names", [], "non-empty"),
    ({"steps": 3, "names": ["a", 2]}, "run.names", 2, "must be a string"),
])
def test_a_bad_table_is_named_by_key_value_and_reason(given, key, value, words):
    with pytest.raises(Bad) as e:
        SEC.validate(given, Bad)
    assert (e.value.key, e.value.reason) == (key, e.value.reason) and words in e.value.reason
    assert e.value.value == value or (isinstance(value, float) and math.isinf(e.value.value))


def test_defaults_are_filled_in_and_numbers_made_canonical():
    out = SEC.validate({"steps": 3, "duration": 2}, Bad)
    assert out == {"steps": 3, "duration": 2.0, "mode": "lockstep", "ratio": 0.5, "names": ["a"]}
    assert type(out["duration"]) is float
    out["names"].append("b")  # a mutable default is a fresh copy each time
    assert SEC.validate({"steps": 1}, Bad)["names"] == ["a"]


def test_nested_arrays_of_tables_name_the_index():
    outer = [Param("rows", list, [], "rows", item=SEC)]
    with pytest.raises(Bad) as e:
        validate(outer, {"rows": [{"steps": 1}, {"steps": 2, "ratio": -1.0}]}, Bad, "top")
    assert e.value.key == "top.rows[1].ratio"
    with pytest.raises(Bad, match=r"must be an array of tables \(\[\[top.rows\]\]\)"):
        validate(outer, {"rows": {"steps": 1}}, Bad, "top")


def test_the_table_of_the_docs_is_the_declaration():
    rows = markdown_table(SEC.params).splitlines()
    assert rows[0] == "| key | type | default | range | unit | meaning |"
    assert rows[2] == "| `duration` | float | 120 | > 0 | s | how long |"
    assert rows[3] == "| `steps` | int | required | >= 1 |  | how many |"
    assert rows[5] == "| `ratio` | float | 0.5 | [0, 1) |  | a fraction |"


# -- the files of the project on the same machinery ------------------------------------------------

def test_scenario_faults_sweep_and_tune_files_suggest_the_key_meant(tmp_path):
    from hil.experiments.spec import SweepError, parse_sweep
    from hil.experiments.tuning import TuneError, parse_tune
    from hil.scenario import ScenarioError, parse_scenario

    cases = [
        (parse_scenario, ScenarioError, {"run": {"duraton": 3.0}}, "run.duraton", "'duration'"),
        (parse_scenario, ScenarioError, {"nosie": {"sigma_v": 0.1}}, "nosie", "'noise'"),
        (parse_scenario, ScenarioError, {"faults": {"frames": [{"drop": 0.1, "dealy_steps": 2}]}},
         "faults.frames[0].dealy_steps", "'delay_steps'"),
        (parse_sweep, SweepError, {"sweep": {"scenario": "x.toml", "sample": 3}}, "sweep.sample", "'samples'"),
        (parse_tune, TuneError, {"tune": {"controllers": ["pi"], "trials": 1, "sampeler": "tpe"}},
         "tune.sampeler", "'sampler'"),
    ]
    for parse, error, data, key, meant in cases:
        with pytest.raises(error) as e:
            parse(data, path=str(tmp_path / "f.toml"))
        assert e.value.key == key and f"did you mean {meant}?" in e.value.reason
        assert str(e.value).startswith(f"{tmp_path / 'f.toml'}: {key} = ")


def test_controller_settings_use_the_same_params():
    from controller import SettingsError, make_trajectory
    from controller.settings import FO_STA_AC

    with pytest.raises(SettingsError) as e:
        FO_STA_AC.parse({"aplha": 0.5})
    assert e.value.key == "aplha" and "did you mean 'alpha'?" in e.value.reason
    assert "unknown setting for fo-sta-ac" in e.value.reason
    with pytest.raises(SettingsError, match="must be a whole number"):
        FO_STA_AC.parse({"oustaloup_order": 5.0})  # an int setting, as an int key of any file
    assert make_trajectory("circle", {"radius": 3}).settings.radius == 3.0


def test_the_scenario_defaults_are_the_declared_ones(tmp_path):
    from hil.scenario import DRIVES, NOISE, RUN, START, parse_scenario

    sc = parse_scenario({"run": {"duration": 1.0}}, path="s.toml")
    assert sc.control_period == RUN.param("control_period").default == 0.01
    assert sc.start == START.defaults() and sc.noise == NOISE.defaults()
    assert sc.drive_timeout == DRIVES.param("timeout").default
    # the page tells the same defaults
    assert "| `control_period` | float | 0.01 |" in page("scenario")
    assert "| `psi` | float | pi/2 |" in page("scenario")


# -- the committed pages cannot drift ----------------------------------------------------------------

@pytest.mark.parametrize("name", list(PAGES))
def test_committed_docs_page_is_the_generated_one(name):
    filename = PAGES[name][0]
    committed = (ROOT / "docs" / filename).read_text()
    assert committed == page(name), f"docs/{filename} is stale: run `ddmr-hil schema --write docs`"


def test_schema_command_writes_the_pages(tmp_path, capsys):
    assert main(["schema", "--write", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f for f, _ in PAGES.values())
    assert main(["schema", "settings"]) == 0
    assert capsys.readouterr().out.endswith(page("settings"))


def test_every_key_of_the_shipped_files_is_documented():
    """Each key a shipped scenario, sweep or tuning file uses is in a page's table."""
    docs = "".join(page(n) for n in PAGES)
    files = [*(ROOT / "scenarios").rglob("*.toml"), *(ROOT / "sweeps").glob("*.toml"), *(ROOT / "tuning").glob("*.toml")]
    assert files
    open_tables = {"scenario", "fixed", "vary", "gains", "set", "weights"}

    def keys(table, parent=""):
        for k, v in table.items():
            if parent in open_tables or k in open_tables and isinstance(v, dict):
                continue
            if isinstance(v, dict):
                yield from keys(v, k)
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                for x in v:
                    yield from keys(x, k)
            else:
                yield k

    for f in files:
        for k in keys(tomllib.loads(f.read_text())):
            assert f"| `{k}` |" in docs, f"{f.name}: {k} is in no table of docs/"
