"""plant_fmu.Plant: the Python face of the FMU (parameters, errors, state, lifecycle)."""
from __future__ import annotations

import math
import pickle

import pytest

from plant_fmu import PARAMETERS, Plant, PlantOutputs, PlantParameterError, PlantState, fmu_sha256


def test_parameters_table_matches_the_fmu_start_values():
    """The C start values and the Python table are two places: they must agree."""
    with Plant() as plant:
        for name, info in PARAMETERS.items():
            assert plant.get(name) == info.default, name
    # paper Table 2 and the project defaults of docs/model.md
    expected = {"r": 0.095, "L": 0.330, "m": 9.0, "J_z": 0.35, "I_w": 0.001, "a0": 0.10,
                "c_r": 1.0, "c_w": 0.1, "tau_max": 5.0, "F_c": 1.0, "T_c": 0.05, "v_eps": 0.01,
                "T_m": 0.02, "h_max": 1e-3, "coulomb": False, "motor_lag": False}
    assert {k: PARAMETERS[k].default for k in expected} == expected
    assert {n for n, p in PARAMETERS.items() if p.tunable} == {
        "scale_mass", "scale_inertia", "scale_friction"}
    assert PARAMETERS["J_z"].unit == "kg.m2" and PARAMETERS["J_z"].description


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_parameters_given_reach_the_fmu(fmi_version):
    params = {"m": 12.5, "coulomb": True, "motor_lag": True, "T_m": 0.05, "x0": 1.5, "psi0": 0.3}
    with Plant(params, fmi_version=fmi_version) as plant:
        for name, value in params.items():
            assert plant.get(name) == value
        o = plant.outputs()
        assert (o.t, o.x, o.y, o.psi, o.v) == (0.0, 1.5, 0.0, 0.3, 0.0)


@pytest.mark.parametrize("fmi_version", [2, 3])
@pytest.mark.parametrize("name, value", [("m", 0.0), ("m", -1.0), ("r", 0.0), ("L", 0.0),
                                         ("J_z", -0.35), ("I_w", -1e-3), ("tau_max", -5.0),
                                         ("h_max", 0.0), ("h_max", -1e-3), ("scale_mass", 0.0),
                                         ("scale_inertia", -2.0), ("scale_friction", 0.0),
                                         ("m", math.nan), ("c_w", math.inf), ("y0", -math.inf)])
def test_bad_parameters_raise_plant_parameter_error_naming_variable_and_value(fmi_version, name, value):
    with pytest.raises(PlantParameterError) as exc:
        Plant({name: value}, fmi_version=fmi_version)
    e = exc.value
    assert isinstance(e, ValueError)
    assert str(e).startswith(f"{name} = ")
    assert "nan" in str(e) if math.isnan(value) else float(str(e).split()[2]) == value
    assert e.name == name and (e.value == value or math.isnan(value))
    # the FMU's message, not an fmpy traceback
    assert e.__cause__ is None and e.__suppress_context__
    assert "fmi2" not in str(e) and "fmi3" not in str(e)


@pytest.mark.parametrize("params, fragment", [
    ({"mass": 9.0}, "unknown plant parameter 'mass'"),
    ({"tau_L": 1.0}, "unknown plant parameter 'tau_L'"),  # an input, not a parameter
    ({"m": "9"}, "m = '9' refused: must be a number"),
    ({"m": True}, "m = True refused: must be a number"),
    ({"coulomb": 1}, "coulomb = 1 refused: must be True or False"),
])
def test_unknown_names_and_wrong_types_are_refused_by_name(params, fragment):
    with pytest.raises(PlantParameterError, match=fragment.replace("(", r"\(")) as exc:
        Plant(params)
    assert exc.value.name == next(iter(params))


def test_integer_parameters_are_accepted():
    with Plant({"m": 10, "x0": 1}) as plant:
        assert plant.get("m") == 10.0 and plant.outputs().x == 1.0


def test_set_tunable_refuses_fixed_unknown_and_bad_values_and_keeps_running():
    with Plant() as plant:
        plant.step(0.01, 1.0, 1.0)
        with pytest.raises(PlantParameterError, match="'m' is fixed during a run"):
            plant.set_tunable("m", 10.0)
        with pytest.raises(PlantParameterError, match="unknown plant parameter 'scale_everything'"):
            plant.set_tunable("scale_everything", 2.0)
        with pytest.raises(PlantParameterError, match=r"^scale_mass = -1 refused: must be > 0") as exc:
            plant.set_tunable("scale_mass", -1.0)
        assert (exc.value.name, exc.value.value) == ("scale_mass", -1.0)
        assert plant.get("scale_mass") == 1.0  # the refused value was not taken
        plant.set_tunable("scale_mass", 2.0)
        assert plant.get("scale_mass") == 2.0
        o = plant.step(0.01, 1.0, 1.0)
        assert o.t == pytest.approx(0.02) and o.v > 0


def test_non_finite_inputs_are_refused_by_name():
    with Plant() as plant:
        with pytest.raises(PlantParameterError, match=r"^tau_R = nan refused: must be finite") as exc:
            plant.step(0.01, 0.0, math.nan)
        assert exc.value.name == "tau_R"
        with pytest.raises(PlantParameterError, match=r"^delta_w = inf refused"):
            plant.step(0.01, 0.0, 0.0, delta_w=math.inf)


def test_negative_step_is_refused():
    with Plant() as plant:
        with pytest.raises(PlantParameterError, match="communicationStepSize = -0.01 refused"):
            plant.step(-0.01, 0.0, 0.0)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_get_state_set_state_replays_exactly_also_in_another_instance(fmi_version):
    params = {"coulomb": True, "motor_lag": True}
    with Plant(params, fmi_version=fmi_version) as plant:
        for _ in range(50):
            plant.step(0.01, 1.0, 0.3)
        plant.set_tunable("scale_friction", 1.7)
        saved = plant.get_state()
        assert isinstance(saved, PlantState) and saved.t == pytest.approx(0.5)
        first = [plant.step(0.01, 0.2 * k, -0.1 * k) for k in range(40)]
        plant.set_state(saved)
        assert plant.t == saved.t and plant.get("scale_friction") == 1.7
        second = [plant.step(0.01, 0.2 * k, -0.1 * k) for k in range(40)]
        assert first == second

    restored = pickle.loads(pickle.dumps(saved))  # a state is plain data
    with Plant(fmi_version=fmi_version) as other:  # default parameters: the state brings its own
        other.set_state(restored)
        assert other.get("coulomb") is True and other.get("scale_friction") == 1.7
        third = [other.step(0.01, 0.2 * k, -0.1 * k) for k in range(40)]
    assert third == first


def test_set_state_refuses_a_state_of_the_other_fmi_version():
    with Plant(fmi_version=2) as p2, Plant(fmi_version=3) as p3:
        with pytest.raises(ValueError, match="expected a PlantState of FMI 2"):
            p2.set_state(p3.get_state())


def test_start_time_and_time_bookkeeping():
    with Plant(start_time=10.0) as plant:
        assert plant.outputs().t == 10.0
        o = plant.step(0.25, 0.0, 0.0)
        assert isinstance(o, PlantOutputs) and o.t == 10.25 == plant.t


def test_fmu_path_and_sha256_and_close_is_idempotent():
    plant = Plant()
    assert plant.fmu_path.name == "ddmr_plant.fmu" and plant.fmu_path.is_file()
    assert plant.fmu_sha256 == fmu_sha256(plant.fmu_path)
    assert len(plant.fmu_sha256) == 64
    plant.close()
    plant.close()
    for call in (lambda: plant.step(0.01, 0.0, 0.0), plant.outputs, plant.get_state,
                 lambda: plant.get("coulomb"), lambda: plant.set_tunable("scale_mass", 2.0)):
        with pytest.raises(RuntimeError, match="the plant is closed"):
            call()


def test_outputs_are_frozen():
    with Plant() as plant:
        o = plant.step(0.01, 1.0, 1.0)
        with pytest.raises(AttributeError):
            o.v = 3.0  # type: ignore[misc]


def test_many_instances_coexist_independently():
    plants = [Plant({"m": 5.0 + k}) for k in range(5)]
    try:
        outs = [p.step(0.1, 1.0, 1.0) for p in plants]
        assert all(a.v > b.v for a, b in zip(outs, outs[1:]))  # heavier robots accelerate less
    finally:
        for p in plants:
            p.close()


# ---- the compiled step (plant_fmu/fmi_native.c) against the ctypes path --------------------

def _compiled_step_or_skip(monkeypatch):
    import os
    import shutil

    if not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler: the compiled plant step cannot be built")
    monkeypatch.setenv("DDMR_HIL_NATIVE", "on")


def test_the_compiled_step_is_the_ctypes_step_bit_for_bit(monkeypatch):
    from hypothesis import given, settings, strategies as st

    _compiled_step_or_skip(monkeypatch)
    params = {"coulomb": True, "motor_lag": True}
    with Plant(params, native=True) as fast, Plant(params, native=False) as py:
        assert fast.step_path == "native" and py.step_path == "ctypes"

        @settings(deadline=None, max_examples=300)
        @given(st.floats(1e-4, 0.05), st.lists(st.floats(-8, 8) | st.integers(-3, 3), min_size=6, max_size=6))
        def same(h, u):
            a, b = fast.step(h, *u), py.step(h, *u)
            assert type(a) is PlantOutputs and a == b and fast.t == py.t
            assert [v.hex() for v in vars_of(a)] == [v.hex() for v in vars_of(b)]

        same()
        # the same refusals, with the same messages, and the same time after them
        for bad in ((0.01, 1.0, math.nan), (-0.01, 1.0, 1.0)):
            errs = []
            for p in (fast, py):
                with pytest.raises(PlantParameterError) as exc:
                    p.step(*bad)
                errs.append(str(exc.value))
            assert errs[0] == errs[1] and fast.t == py.t
        with pytest.raises(TypeError):
            fast.step(0.01, "1", 0.0)
    with pytest.raises(RuntimeError, match="closed"):
        fast.step(0.01, 1.0, 1.0)


def vars_of(o: PlantOutputs) -> list[float]:
    return [getattr(o, f) for f in PlantOutputs.__dataclass_fields__]


def test_the_selection_of_the_compiled_step(monkeypatch):
    _compiled_step_or_skip(monkeypatch)
    with Plant() as p:
        assert p.step_path == "native"
    with Plant(fmi_version=3) as p:
        assert p.step_path == "ctypes"  # FMI 3 keeps the ctypes calls
    monkeypatch.setenv("DDMR_HIL_NATIVE", "off")
    with Plant() as p:
        assert p.step_path == "ctypes"
