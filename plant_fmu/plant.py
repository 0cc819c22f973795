"""A thin Python wrapper over the DDMR plant FMU, stepped through fmpy.

    with Plant({"coulomb": True}) as plant:
        out = plant.step(0.01, tau_L=1.0, tau_R=1.2)
        plant.set_tunable("scale_friction", 1.7)

The FMU (plant_fmu/build.py) does the physics and checks every value; this
module only turns its refusals into PlantParameterError. step() is the hot
loop (1 kHz in a run): value references and ctypes buffers are prepared once
and it calls fmi2SetReal/fmi2DoStep/fmi2GetReal (or the FMI 3 equivalents)
directly, without fmpy's per-call wrappers; or, for FMI 2 when DDMR_HIL_NATIVE selects it,
all three in one C call (plant_fmu/fmi_native.py), the same functions on the same doubles.
"""
from __future__ import annotations

import functools
import numbers
import re
import weakref
from collections import deque
from ctypes import byref, c_bool, c_double, c_int, c_uint, c_void_p, cast
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from ddmr_errors import UserError

from . import build
from .variables import BY_NAME, INPUTS, OUTPUTS, VARIABLES


@dataclass(frozen=True)
class ParameterInfo:
    """One FMU parameter: its default, unit, meaning and whether it may change mid-run."""

    name: str
    default: float | bool
    unit: str
    description: str
    tunable: bool


PARAMETERS: dict[str, ParameterInfo] = {
    v.name: ParameterInfo(v.name, v.start, v.unit, v.description, v.tunable)
    for v in VARIABLES if v.is_parameter
}
TUNABLE = tuple(name for name, p in PARAMETERS.items() if p.tunable)

# The most internal RK4 steps (h / h_max, rounded up) a caller should ask of one doStep: a
# control period at 10 kHz-like h_max. The FMU itself refuses more than 100x this (cosimulation.h's
# MAX_SUB_STEPS), so one doStep never computes for minutes, deaf to signals.
MAX_INTERNAL_STEPS = 10_000


class PlantParameterError(UserError, ValueError):
    """A parameter (or input) value the plant refuses; the message names it and its value.

    ``name`` and ``value`` carry the same two things for callers that report them
    in their own terms (e.g. a scenario file's key); either may be None when unknown.
    """

    def __init__(self, message: str, name: str | None = None, value=None):
        super().__init__(message, key=name, value=value)
        self.name = name


@dataclass(frozen=True, slots=True)
class PlantOutputs:
    """Plant outputs at time t (x, y: the point a0 ahead of the axle)."""

    t: float
    x: float
    y: float
    psi: float
    v: float
    w: float
    omega_L: float
    omega_R: float
    tau_L_applied: float
    tau_R_applied: float


def _plain_fields(cls) -> tuple[str, ...] | None:
    """The fields of a frozen dataclass whose __init__ only sets them (no defaults, no
    __post_init__): the compiled step makes it as that __init__ does; else None."""
    import dataclasses

    fs = dataclasses.fields(cls)
    if hasattr(cls, "__post_init__") or any(f.default is not dataclasses.MISSING or f.default_factory
                                             is not dataclasses.MISSING or not f.init for f in fs):
        return None
    return tuple(f.name for f in fs)


_OUTPUT_FIELDS = _plain_fields(PlantOutputs)


@dataclass(frozen=True)
class PlantState:
    """A serialized FMU state (fmi2/3 Get+SerializeFMUstate) and its time."""

    t: float
    fmi_version: int
    data: bytes


# the FMU's refusal messages read "<name> = <value> refused: <why>"
_REFUSED = re.compile(r"^(\S+) = (\S+) refused")


@functools.lru_cache(maxsize=8)
def _model_description(unpacked: str):
    from fmpy import read_model_description

    md = read_model_description(unpacked, validate=False)
    by_name = {v.name: v for v in md.modelVariables}
    for v in VARIABLES:  # the wrapper relies on the table; the FMU must agree
        if v.name not in by_name or by_name[v.name].valueReference != v.vr:
            raise build.FMUBuildError(f"{unpacked}: variable {v.name} does not match variables.py")
    return md


def _release(fmu, state: dict) -> None:
    """Frees the FMU instance and its library (also when a Plant is garbage-collected)."""
    if state.get("freed"):
        return
    state["freed"] = True
    try:
        if state.get("initialized"):
            fmu.terminate()
    except Exception:  # a failed instance may refuse terminate; freeing it is still right
        pass
    try:
        fmu.freeInstance()
    except Exception:
        pass


class Plant:
    """The DDMR plant FMU, one instance, stepped by Co-Simulation."""

    def __init__(self, params: Mapping[str, float | bool] | None = None, *,
                 fmi_version: int = 2, start_time: float = 0.0, native: bool | None = None):
        """native: the compiled step (FMI 2 only): None as DDMR_HIL_NATIVE says, True compiled
        if needed, False the ctypes path. :attr:`step_path` says which runs."""
        if fmi_version not in (2, 3):
            raise ValueError(f"fmi_version = {fmi_version!r}: must be 2 or 3")
        params = dict(params or {})
        for name, value in params.items():
            _check_type(name, value)

        self._fmi_version = fmi_version
        self._unpacked = build.compiled_fmu_dir(fmi_version)
        self._fmu_path = self._unpacked.parent / build.FMU_NAME
        self._sha256: str | None = None
        self._messages: deque[tuple[int, str, str]] = deque(maxlen=32)
        self._t = float(start_time)
        self._closed = False

        md = _model_description(str(self._unpacked))
        messages = self._messages  # the callbacks must not hold self (see _release)
        if fmi_version == 2:
            self._fmu = self._instantiate_fmi2(md, messages)
        else:
            self._fmu = self._instantiate_fmi3(md, messages)
        self._lifecycle = {"initialized": False}
        self._finalizer = weakref.finalize(self, _release, self._fmu, self._lifecycle)

        f = self._fmu._functions
        self._c = self._fmu.component
        prefix = "fmi2" if fmi_version == 2 else "fmi3"
        self._set_real = f[f"{prefix}SetReal" if fmi_version == 2 else "fmi3SetFloat64"]
        self._get_real = f[f"{prefix}GetReal" if fmi_version == 2 else "fmi3GetFloat64"]
        self._do_step = f[f"{prefix}DoStep"]
        self._set_bool = f[f"{prefix}SetBoolean"]

        self._u_vr = (c_uint * len(INPUTS))(*(BY_NAME[n].vr for n in INPUTS))
        self._u = (c_double * len(INPUTS))()
        self._y_vr = (c_uint * len(OUTPUTS))(*(BY_NAME[n].vr for n in OUTPUTS))
        self._y = (c_double * len(OUTPUTS))()
        self._one_vr = (c_uint * 1)()
        self._one = (c_double * 1)()
        if fmi_version == 3:
            self._ev, self._term, self._early = c_bool(), c_bool(), c_bool()
            self._last = c_double()
            self._ev_ref, self._term_ref = byref(self._ev), byref(self._term)
            self._early_ref, self._last_ref = byref(self._early), byref(self._last)

        self._native = None
        try:
            if fmi_version == 2 and native is not False:
                self._native = self._native_stepper(native)
            for name, value in params.items():
                self._set_parameter(name, value)
            self._initialize()
        except BaseException:
            self.close()
            raise
        self._lifecycle["initialized"] = True

    def _native_stepper(self, native: bool | None):
        from . import fmi_native

        mod = fmi_native.module(build=bool(native))
        if mod is None:
            if native:
                raise RuntimeError("the compiled plant step was asked for, but DDMR_HIL_NATIVE=off or no ddmr_build")
            return None
        addr = lambda fn: cast(fn, c_void_p).value  # noqa: E731 - the function fmpy resolved
        return mod.Stepper(addr(self._set_real), addr(self._do_step), addr(self._get_real), self._c,
                           [BY_NAME[n].vr for n in INPUTS], [BY_NAME[n].vr for n in OUTPUTS], PlantOutputs,
                           _OUTPUT_FIELDS)

    def use_ctypes_step(self) -> None:
        """Step through the ctypes calls from now on (a profiler wrapping _do_step needs them)."""
        if self._native is not None:
            self._native.close()
            self._native = None

    @property
    def step_path(self) -> str:
        """"native" (one C call a step) or "ctypes"."""
        return "ctypes" if self._native is None else "native"

    # -- construction -----------------------------------------------------

    def _instantiate_fmi2(self, md, messages):
        from fmpy import calloc, free
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)

        def logger(env, instance_name, status, category, message):
            # the FMU passes its finished message as the format, '%' doubled
            text = (message or b"").decode("utf-8", "replace").replace("%%", "%")
            messages.append((status, (category or b"").decode(), text))

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(self._unpacked),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
        fmu.instantiate(callbacks=callbacks)
        return fmu

    def _instantiate_fmi3(self, md, messages):
        from fmpy.fmi3 import FMU3Slave

        def log_message(env, status, category, message):
            messages.append((status, (category or b"").decode(),
                             (message or b"").decode("utf-8", "replace")))

        fmu = FMU3Slave(guid=md.guid, unzipDirectory=str(self._unpacked),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
        fmu.instantiate(logMessage=log_message)
        return fmu

    def _initialize(self) -> None:
        from fmpy.fmi1 import FMICallException

        try:
            if self._fmi_version == 2:
                self._fmu.setupExperiment(startTime=self._t)
                self._fmu.enterInitializationMode()
            else:
                self._fmu.enterInitializationMode(startTime=self._t)
            self._fmu.exitInitializationMode()
        except FMICallException as e:
            self._raise(f"{e.function} refused")

    def _set_parameter(self, name: str, value) -> None:
        var = BY_NAME[name]
        self._one_vr[0] = var.vr
        if var.type == "Boolean":
            if self._fmi_version == 2:
                buf = (c_int * 1)(1 if value else 0)  # fmi2Boolean is int
                status = self._set_bool(self._c, self._one_vr, 1, buf)
            else:
                buf = (c_bool * 1)(bool(value))
                status = self._set_bool(self._c, self._one_vr, 1, buf, 1)
        else:
            self._one[0] = float(value)
            status = self._call_set_real(self._one_vr, 1, self._one)
        if status > 1:
            self._raise(f"{name} = {value!r} refused", name, value)

    def _call_set_real(self, vr, n, values) -> int:
        if self._fmi_version == 2:
            return self._set_real(self._c, vr, n, values)
        return self._set_real(self._c, vr, n, values, n)

    def _raise(self, fallback: str, name: str | None = None, value=None):
        """Raises PlantParameterError with the FMU's own error message (no fmpy traceback)."""
        errors = [m for status, _, m in self._messages if status >= 3]
        self._messages.clear()
        message = errors[-1] if errors else fallback
        if name is None:
            m = _REFUSED.match(message)
            if m:
                name, value = m.group(1), m.group(2)
                try:
                    value = float(value)
                except ValueError:
                    pass
        raise PlantParameterError(message, name, value) from None

    # -- the hot loop -----------------------------------------------------

    def step(self, h: float, tau_L: float, tau_R: float, xi_L: float = 0.0, xi_R: float = 0.0,
             delta_v: float = 0.0, delta_w: float = 0.0) -> PlantOutputs:
        """Holds the inputs over [t, t + h], advances the FMU by h and returns its outputs."""
        native = self._native
        if native is not None:
            out = native.step(self._t, h, tau_L, tau_R, xi_L, xi_R, delta_v, delta_w)
            if type(out) is not int:
                self._t = out.t
                return out
            # the stage the FMU refused, raised as below (a failed getReal after the step advanced t)
            if out == 1:
                self._raise("inputs refused")
            if out == 2:
                self._raise(f"doStep(t={self._t}, h={h}) refused")
            self._t += h
            self._raise("getReal failed")
        u = self._u
        u[0] = tau_L
        u[1] = tau_R
        u[2] = xi_L
        u[3] = xi_R
        u[4] = delta_v
        u[5] = delta_w
        c = self._c
        if self._fmi_version == 2:
            if self._set_real(c, self._u_vr, 6, u) > 1:
                self._raise("inputs refused")
            if self._do_step(c, self._t, h, 1) > 1:
                self._raise(f"doStep(t={self._t}, h={h}) refused")
            self._t += h
            if self._get_real(c, self._y_vr, 9, self._y) > 1:
                self._raise("getReal failed")
        else:
            if self._set_real(c, self._u_vr, 6, u, 6) > 1:
                self._raise("inputs refused")
            if self._do_step(c, self._t, h, True, self._ev_ref, self._term_ref,
                             self._early_ref, self._last_ref) > 1:
                self._raise(f"doStep(t={self._t}, h={h}) refused")
            self._t += h
            if self._get_real(c, self._y_vr, 9, self._y, 9) > 1:
                self._raise("getFloat64 failed")
        return PlantOutputs(self._t, *self._y[:])

    # -- the rest ---------------------------------------------------------

    def outputs(self) -> PlantOutputs:
        """The outputs at the current time, without stepping."""
        if self._fmi_version == 2:
            status = self._get_real(self._c, self._y_vr, 9, self._y)
        else:
            status = self._get_real(self._c, self._y_vr, 9, self._y, 9)
        if status > 1:
            self._raise("reading the outputs failed")
        return PlantOutputs(self._t, *self._y[:])

    def get(self, name: str) -> float | bool:
        """Any variable's current value by name (parameters, inputs, states, derivatives)."""
        var = BY_NAME.get(name)
        if var is None:
            raise PlantParameterError(f"unknown plant variable {name!r}", name)
        if var.type == "Boolean":
            self._check_open()
            return bool(self._fmu.getBoolean([var.vr])[0])
        self._one_vr[0] = var.vr
        if self._fmi_version == 2:
            status = self._get_real(self._c, self._one_vr, 1, self._one)
        else:
            status = self._get_real(self._c, self._one_vr, 1, self._one, 1)
        if status > 1:
            self._raise(f"reading {name} failed")
        return self._one[0]

    def set_tunable(self, name: str, value: float) -> None:
        """Changes a tunable parameter (scale_mass, scale_inertia, scale_friction) mid-run."""
        if name not in PARAMETERS:
            raise PlantParameterError(f"unknown plant parameter {name!r}; tunable ones: "
                                      f"{', '.join(TUNABLE)}", name, value)
        if name not in TUNABLE:
            raise PlantParameterError(f"plant parameter {name!r} is fixed during a run; "
                                      f"tunable ones: {', '.join(TUNABLE)}", name, value)
        _check_type(name, value)
        self._set_parameter(name, value)

    def get_state(self) -> PlantState:
        """The complete FMU state (states, inputs, parameters, time), serialized."""
        self._check_open()
        state = self._fmu.getFMUState()
        try:
            data = self._fmu.serializeFMUState(state)
        finally:
            self._fmu.freeFMUState(state)
        return PlantState(self._t, self._fmi_version, data)

    def set_state(self, s: PlantState) -> None:
        """Restores a state made by get_state() of a plant of the same FMI version."""
        if not isinstance(s, PlantState) or s.fmi_version != self._fmi_version:
            raise ValueError(f"set_state: expected a PlantState of FMI {self._fmi_version}, "
                             f"got {s!r:.80}")
        from fmpy.fmi1 import FMICallException

        self._check_open()
        try:
            state = self._fmu.deserializeFMUState(s.data)
            try:
                self._fmu.setFMUState(state)
            finally:
                self._fmu.freeFMUState(state)
        except FMICallException as e:
            self._raise(f"{e.function} refused the state")
        self._t = s.t

    @property
    def t(self) -> float:
        return self._t

    @property
    def fmi_version(self) -> int:
        return self._fmi_version

    @property
    def fmu_path(self) -> Path:
        return self._fmu_path

    @property
    def fmu_sha256(self) -> str:
        if self._sha256 is None:
            self._sha256 = build.fmu_sha256(self._fmu_path)
        return self._sha256

    def close(self) -> None:
        """Frees the FMU instance; afterwards every call raises RuntimeError."""
        if not self._closed:
            self._closed = True
            # calling into a freed instance (or an unloaded library) would crash the
            # process: swap the raw functions for one that raises, at no cost to step()
            self._set_real = self._get_real = self._do_step = self._set_bool = _raise_closed
            if self._native is not None:
                self._native.close()
            self._finalizer()

    def _check_open(self) -> None:
        if self._closed:
            _raise_closed()

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _raise_closed(*args):
    raise RuntimeError("the plant is closed")


def _check_type(name: str, value) -> None:
    info = PARAMETERS.get(name)
    if info is None:
        raise PlantParameterError(f"unknown plant parameter {name!r}; known: "
                                  f"{', '.join(PARAMETERS)}", name, value)
    if isinstance(info.default, bool):
        if not isinstance(value, bool):
            raise PlantParameterError(f"{name} = {value!r} refused: must be True or False",
                                      name, value)
    elif isinstance(value, bool) or not isinstance(value, numbers.Real):
        # ranges and NaN/inf are the FMU's to check; only the type is checked here
        raise PlantParameterError(f"{name} = {value!r} refused: must be a number", name, value)
