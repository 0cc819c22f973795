"""The FMU's variables, declared once.

This table is what the modelDescription.xml of both FMI versions is written
from (plant_fmu/build.py) and what plant_fmu.plant.PARAMETERS lists. The C
side declares the same value references in plant_fmu/c/config.h; the build
refuses to run when the two disagree (build.check_value_references).

Defaults: paper Table 2 for the geometry and masses; c_r, c_w, the torque
limit, the Coulomb terms and the motor lag are the project's defaults from
docs/model.md (the paper gives no numbers for them).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variable:
    name: str
    vr: int
    causality: str  # output, local, input, parameter
    variability: str  # continuous, fixed, tunable
    description: str
    unit: str = ""
    start: float | bool | None = None
    initial: str | None = None  # exact, calculated, or None for the FMI default
    type: str = "Float64"  # Float64 or Boolean
    derivative_of: str | None = None  # name of the state this is the derivative of
    # outputs only: the knowns (inputs, states) the value depends on directly,
    # declared as ModelStructure dependencies; None for the FMI default ("all")
    depends_on: tuple[str, ...] | None = None

    @property
    def is_parameter(self) -> bool:
        return self.causality == "parameter"

    @property
    def tunable(self) -> bool:
        return self.variability == "tunable"


def _state(name, vr, unit, description):
    return Variable(name, vr, "output", "continuous", description, unit, initial="calculated",
                    depends_on=(name,))


def _der(state, vr, unit):
    return Variable(f"der({state})", vr, "local", "continuous", f"time derivative of {state}",
                    unit, initial="calculated", derivative_of=state)


def _input(name, vr, unit, description):
    return Variable(name, vr, "input", "continuous", description, unit, start=0.0)


def _param(name, vr, start, unit, description, variability="fixed", type="Float64"):
    return Variable(name, vr, "parameter", variability, description, unit, start=start,
                    initial="exact", type=type)


VARIABLES: tuple[Variable, ...] = (
    # continuous states (x, y is the point a0 ahead of the wheel axle)
    _state("x", 1, "m", "x position of the point a0 ahead of the axle"),
    _state("y", 2, "m", "y position of the point a0 ahead of the axle"),
    _state("psi", 3, "rad", "heading, counter-clockwise from the x axis"),
    _state("v", 4, "m/s", "linear velocity of the axle midpoint"),
    _state("w", 5, "rad/s", "angular velocity"),
    # the lag states start at 0 (no start parameter): calculated, so an importer
    # that sets every declared start value has none to set here
    Variable("tau_L_lag", 6, "local", "continuous",
             "left wheel torque of the motor lag (state; used when motor_lag; starts at 0)",
             "N.m", initial="calculated"),
    Variable("tau_R_lag", 7, "local", "continuous",
             "right wheel torque of the motor lag (state; used when motor_lag; starts at 0)",
             "N.m", initial="calculated"),
    _der("x", 8, "m/s"),
    _der("y", 9, "m/s"),
    _der("psi", 10, "rad/s"),
    _der("v", 11, "m/s2"),
    _der("w", 12, "rad/s2"),
    _der("tau_L_lag", 13, "N.m/s"),
    _der("tau_R_lag", 14, "N.m/s"),
    # outputs
    Variable("omega_L", 15, "output", "continuous", "left wheel speed (v - d w) / r",
             "rad/s", initial="calculated", depends_on=("v", "w")),
    Variable("omega_R", 16, "output", "continuous", "right wheel speed (v + d w) / r",
             "rad/s", initial="calculated", depends_on=("v", "w")),
    Variable("tau_L_applied", 17, "output", "continuous",
             "left torque the actuator applies (after saturation and lag, without xi_L)",
             "N.m", initial="calculated", depends_on=("tau_L_lag", "tau_L")),
    Variable("tau_R_applied", 18, "output", "continuous",
             "right torque the actuator applies (after saturation and lag, without xi_R)",
             "N.m", initial="calculated", depends_on=("tau_R_lag", "tau_R")),
    # inputs
    _input("tau_L", 19, "N.m", "commanded left wheel torque"),
    _input("tau_R", 20, "N.m", "commanded right wheel torque"),
    _input("xi_L", 21, "N.m", "torque disturbance added to the left wheel after saturation"),
    _input("xi_R", 22, "N.m", "torque disturbance added to the right wheel after saturation"),
    _input("delta_v", 23, "m/s2", "additive disturbance on dv/dt (the paper's Delta)"),
    _input("delta_w", 24, "rad/s2", "additive disturbance on dw/dt (the paper's Delta)"),
    # fixed parameters
    _param("m", 25, 9.0, "kg", "robot mass (paper Table 2); must be > 0"),
    _param("J_z", 26, 0.35, "kg.m2", "yaw inertia (paper Table 2); must be > 0"),
    _param("I_w", 27, 0.001, "kg.m2", "wheel inertia (paper Table 2); must be >= 0"),
    _param("r", 28, 0.095, "m", "wheel radius (paper Table 2); must be > 0"),
    _param("L", 29, 0.330, "m", "track width, d = L/2 (paper Table 2); must be > 0"),
    _param("a0", 30, 0.10, "m", "distance of the tracked point ahead of the axle (paper Table 2)"),
    _param("c_r", 31, 1.0, "N.s/m", "linear viscous friction (project default); must be >= 0"),
    _param("c_w", 32, 0.1, "N.m.s/rad", "angular viscous friction (project default); must be >= 0"),
    _param("tau_max", 33, 5.0, "N.m", "actuator torque limit per wheel (project default); >= 0"),
    _param("coulomb", 34, False, "", "Coulomb friction on (F_c against v, T_c against w)",
           type="Boolean"),
    _param("F_c", 35, 1.0, "N", "Coulomb friction force against v; must be >= 0"),
    _param("T_c", 36, 0.05, "N.m", "Coulomb friction torque against w; must be >= 0"),
    _param("v_eps", 37, 0.01, "",
           "Coulomb smoothing: tanh(v / v_eps) and tanh(w / v_eps), v in m/s, w in rad/s; > 0"),
    _param("motor_lag", 38, False, "", "first-order motor torque lag on", type="Boolean"),
    _param("T_m", 39, 0.02, "s", "motor torque lag time constant; must be > 0"),
    _param("h_max", 40, 1e-3, "s", "largest internal RK4 step of Co-Simulation; must be > 0"),
    _param("x0", 41, 0.0, "m", "start value of x"),
    _param("y0", 42, 0.0, "m", "start value of y"),
    _param("psi0", 43, 0.0, "rad", "start value of psi"),
    _param("v0", 44, 0.0, "m/s", "start value of v"),
    _param("w0", 45, 0.0, "rad/s", "start value of w"),
    # tunable parameters
    _param("scale_mass", 46, 1.0, "", "factor on m (tunable during the run); must be > 0",
           variability="tunable"),
    _param("scale_inertia", 47, 1.0, "", "factor on J_z (tunable during the run); must be > 0",
           variability="tunable"),
    _param("scale_friction", 48, 1.0, "",
           "factor on c_r, c_w, F_c, T_c (tunable during the run); must be > 0",
           variability="tunable"),
)

BY_NAME: dict[str, Variable] = {v.name: v for v in VARIABLES}

STATES = ("x", "y", "psi", "v", "w", "tau_L_lag", "tau_R_lag")
INPUTS = ("tau_L", "tau_R", "xi_L", "xi_R", "delta_v", "delta_w")
OUTPUTS = ("x", "y", "psi", "v", "w", "omega_L", "omega_R", "tau_L_applied", "tau_R_applied")

# unit name -> SI base-unit exponents, for <UnitDefinitions>
UNITS: dict[str, dict[str, int]] = {
    "m": {"m": 1},
    "rad": {"rad": 1},
    "s": {"s": 1},
    "kg": {"kg": 1},
    "m/s": {"m": 1, "s": -1},
    "rad/s": {"rad": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "rad/s2": {"rad": 1, "s": -2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/s": {"kg": 1, "m": 2, "s": -3},
    "kg.m2": {"kg": 1, "m": 2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
