"""The plant FMU as tool vendors check it (issue 15 part 5): every declared start
value is settable, outputs declare their true dependencies, refusals the standard
asks for (eventModeUsed, undeclared value references), and a guid /
instantiationToken derived from the model description."""
from __future__ import annotations

import io
import contextlib
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from fmpy import dump, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.simulation import simulate_fmu
from fmpy.validation import validate_fmu

from plant_fmu import build
from plant_fmu.variables import INPUTS, OUTPUTS, STATES

OUTPUT_DEPENDENCIES = {  # measured: only the applied torques feed an input through directly
    "x": {"x"}, "y": {"y"}, "psi": {"psi"}, "v": {"v"}, "w": {"w"},
    "omega_L": {"v", "w"}, "omega_R": {"v", "w"},
    "tau_L_applied": {"tau_L", "tau_L_lag"}, "tau_R_applied": {"tau_R", "tau_R_lag"},
}


def _start_values(md) -> dict:
    """Every variable the model description gives a start value, at that value."""
    values = {}
    for v in md.modelVariables:
        if v.start is None or v.causality == "independent":
            continue
        values[v.name] = v.start in ("true", True) if v.type == "Boolean" else float(v.start)
    return values


@pytest.mark.parametrize("fmi_version", [2, 3])
@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_an_importer_that_sets_every_start_value_runs_and_gets_the_default_run(fmi_version, fmi_type):
    fmu = str(build.compiled_fmu(fmi_version))
    md = read_model_description(fmu)
    starts = _start_values(md)
    assert {"tau_L", "m", "coulomb", "scale_mass"} <= starts.keys()
    for name in STATES:  # the states start from the x0 .. w0 parameters, or at 0 (the lags)
        v = next(v for v in md.modelVariables if v.name == name)
        assert v.start is None and v.initial == "calculated", name
    kwargs = dict(fmi_type=fmi_type, stop_time=1.0, output_interval=0.1, output=list(OUTPUTS))
    pushed = simulate_fmu(fmu, start_values=starts, **kwargs)
    default = simulate_fmu(fmu, **kwargs)
    for name in OUTPUTS:
        np.testing.assert_array_equal(pushed[name], default[name], err_msg=name)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_outputs_declare_the_true_dependencies(fmi_version):
    fmu = str(build.compiled_fmu(fmi_version))
    md = read_model_description(fmu)
    declared = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    assert declared == OUTPUT_DEPENDENCIES
    feedthrough = {name for name, deps in declared.items() if deps & set(INPUTS)}
    assert feedthrough == {"tau_L_applied", "tau_R_applied"}
    assert validate_fmu(fmu) == []
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        dump(fmu)
    assert "tau_L_applied" in text.getvalue()


def test_fmu_dependencies_are_what_the_model_computes():
    """Perturb each input: only the applied torques move at once (Co-Simulation, step 0)."""
    from plant_fmu import Plant

    with Plant({}) as plant:
        base = plant.step(0.0, 0.0, 0.0)
    for name in INPUTS:
        with Plant({}) as plant:
            kwargs = {"tau_L": 0.0, "tau_R": 0.0, name: 0.5}
            out = plant.step(0.0, kwargs.pop("tau_L"), kwargs.pop("tau_R"), **kwargs)
        moved = {n for n in OUTPUTS if getattr(out, n) != getattr(base, n)}
        assert moved <= {o for o, deps in OUTPUT_DEPENDENCIES.items() if name in deps}, name


def test_fmi3_co_simulation_refuses_event_mode():
    from fmpy.fmi3 import FMU3Slave

    fmu_dir = build.compiled_fmu_dir(3)
    md = read_model_description(str(fmu_dir / "modelDescription.xml"))
    messages = []
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=str(fmu_dir), modelIdentifier="ddmr_plant")
    with pytest.raises(Exception, match="nstantiat"):
        fmu.instantiate(eventModeUsed=True,
                        logMessage=lambda env, status, cat, msg: messages.append(msg.decode()))
    fmu.freeLibrary()
    assert "eventModeUsed = true refused" in messages[-1]
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=str(fmu_dir), modelIdentifier="ddmr_plant")
    fmu.instantiate(eventModeUsed=False)
    fmu.freeInstance()


def test_fmi2_get_real_of_an_undeclared_value_reference_is_an_error():
    from fmpy.fmi2 import FMU2Slave

    fmu_dir = build.compiled_fmu_dir(2)
    md = read_model_description(str(fmu_dir / "modelDescription.xml"))
    declared = {v.valueReference for v in md.modelVariables if v.type == "Real"}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(fmu_dir), modelIdentifier="ddmr_plant")
    fmu.instantiate()
    try:
        assert 0 not in declared  # FMI 2 has no time variable
        for vr in (0, 34, 49, 1000):  # time (FMI 3 only), a Boolean, past the end
            assert vr not in declared
            with pytest.raises(FMICallException) as exc:
                fmu.getReal([vr])
            assert exc.value.status == 3
        assert len(fmu.getReal(sorted(declared))) == len(declared)
    finally:
        fmu.freeInstance()


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_token_is_derived_from_the_model_description(fmi_version):
    attr = "guid" if fmi_version == 2 else "instantiationToken"
    with zipfile.ZipFile(build.compiled_fmu(fmi_version)) as z:
        xml = z.read("modelDescription.xml").decode()
        header = z.read(f"sources/{build.TOKEN_HEADER}").decode()
    token = ET.fromstring(xml).get(attr)
    blank = xml.replace(f'{attr}="{token}"', f'{attr}="{build._TOKEN_PLACEHOLDER}"')
    assert token == build.instantiation_token(blank)
    assert f'#define INSTANTIATION_TOKEN "{token}"' in header
    other = build.model_description(5 - fmi_version)
    assert token not in other  # FMI 2 and FMI 3 descriptions differ, so do their tokens
