"""Control mathematics of the seed paper, pure (no I/O, no processes, no clock).

Outer kinematic loop (eq. 3.2), inner FO-STA-AC loop (eq. 4.6, 4.12, 5.9) and
baselines, the Caputo fractional derivative, reference trajectories and the
validated settings. See README section "Controller".
"""
from .base import Controller
from .errors import SettingsError
from .fractional import METHODS as FRACTIONAL_METHODS
from .fractional import GLSOE, FractionalDerivative, GLFull, GLShort, Oustaloup, make_fractional
from .inner import FOSTAAC, SMCAC, STAAC, PIVelocity
from .kinematics import body_to_wheel, inverse_kinematics, wheel_to_body
from .model import plant_matrices
from .registry import CONTROLLERS, make_controller
from .settings import SCHEMAS, Param, Schema, Settings, describe
from .trajectories import DEFAULT_START_POSE, TRAJECTORIES, Trajectory, make_trajectory

__all__ = [
    "Controller", "SettingsError", "FRACTIONAL_METHODS", "FractionalDerivative", "GLSOE", "GLFull", "GLShort",
    "Oustaloup", "make_fractional", "FOSTAAC", "SMCAC", "STAAC", "PIVelocity", "body_to_wheel",
    "inverse_kinematics", "wheel_to_body", "plant_matrices", "CONTROLLERS", "make_controller",
    "SCHEMAS", "Param", "Schema", "Settings", "describe", "DEFAULT_START_POSE", "TRAJECTORIES",
    "Trajectory", "make_trajectory",
]
