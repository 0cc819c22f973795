"""The one interface of every controller, and the outer loop they all share.

A controller is a discrete-time system stepped once per control period dt:
``step(t, pose, velocity) -> (tau_L, tau_R)``. It is pure: no I/O, no clock,
no randomness, no threads; the same sequence of calls gives bit-identical
torques (replays compare them bit for bit).

Robustness contract of ``step``:
- torques are clipped to +-tau_max (``saturated`` = 1 when clipping happened);
- a non-finite input (t, pose or velocity) is answered with zero torque and
  ``fault`` = 1, and leaves the internal state untouched, so the next good
  sample continues as if the bad one had not come;
- a non-finite torque computed internally (e.g. a singular K_B_hat under the
  pure paper law) is replaced by zero torque with ``fault`` = 1 and the
  internal integrators and estimates are not advanced on that step.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

from .errors import SettingsError
from .kinematics import ReferenceRate, inverse_kinematics, inverse_kinematics_rate
from .model import Mat2, plant_matrices, scale
from .settings import Schema, Settings
from .trajectories import Trajectory


def _finite(*xs: float) -> bool:
    try:
        return all(math.isfinite(x) for x in xs)
    except TypeError:
        return False


class Controller(ABC):
    """Kinematic outer loop (eq. 3.2) over an inner velocity loop (subclasses)."""

    name: str = ""
    schema: Schema

    def __init__(self, settings: Settings, trajectory: Trajectory, dt: float):
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise SettingsError("dt", dt, "control period must be a finite number > 0 (seconds)")
        if not hasattr(trajectory, "sample"):
            raise SettingsError("trajectory", trajectory, "must have sample(t) -> (p, dp, ddp)")
        self.settings = settings
        self.trajectory = trajectory
        # the reference as plain float pairs (Trajectory.sample_xy); any other object with
        # sample(t) -> 2-arrays is read through float() as before
        self._sample_xy = getattr(trajectory, "sample_xy", None) or self._sample_arrays
        self.dt = float(dt)
        self._configure()
        self.reset()

    # ------------------------------------------------------------ interface
    @property
    def tunable(self) -> tuple[str, ...]:
        """Live-tunable gains (for the MAVLink parameter protocol)."""
        return self.schema.tunable()

    def step(self, t: float, pose: tuple[float, float, float],
             velocity: tuple[float, float]) -> tuple[float, float]:
        try:
            x, y, psi = pose
            v, w = velocity
            x, y, psi, v, w, t = float(x), float(y), float(psi), float(v), float(w), float(t)
        except (TypeError, ValueError):
            return self._fault(t)
        isfinite = math.isfinite
        if not (isfinite(t) and isfinite(x) and isfinite(y) and isfinite(psi) and isfinite(v) and isfinite(w)):
            return self._fault(t)
        s = self.settings
        (p0, p1), dp, ddp = self._sample_xy(t)
        x_err = (p0 - x, p1 - y)
        v_ref = inverse_kinematics(psi, dp, x_err, s.k_x, s.k_y, s.a0)
        if s.dvref_method == "model":
            dv_ref = inverse_kinematics_rate(psi, v, w, dp, ddp, x_err, s.k_x, s.k_y, s.a0)
        else:
            dv_ref = self._rate.update(v_ref)
        st = self._state  # item by item, in the order of a keyword update (no kwargs dict a step)
        st["t"], st["x_ref"], st["y_ref"], st["ex"], st["ey"] = t, p0, p1, x_err[0], x_err[1]
        st["v_ref"], st["w_ref"], st["dv_ref"], st["dw_ref"] = v_ref[0], v_ref[1], dv_ref[0], dv_ref[1]
        st["e_v"], st["e_w"] = v - v_ref[0], w - v_ref[1]
        tau = self._inner(v, w, v_ref, dv_ref)
        if tau is None or not (isfinite(tau[0]) and isfinite(tau[1])):
            st.update(tau_L=0.0, tau_R=0.0, saturated=0.0, fault=1.0)
            return (0.0, 0.0)
        return tau

    def state(self) -> dict[str, float]:
        """Flat scalars of the last step, for logging."""
        return dict(self._state)

    def reset(self) -> None:
        """Back to the state before the first step (settings and gains kept)."""
        self._rate = ReferenceRate(self.dt, self.settings.dvref_filter_tau)
        self._state: dict[str, float] = {k: 0.0 for k in self._state_keys()}
        self._reset_inner()

    def get_param(self, name: str) -> float:
        p = self.schema.param(name)  # SettingsError if unknown
        value = self.settings[p.name]
        if isinstance(value, (bool, int, float)):
            return float(value)
        raise SettingsError(name, value, "is not a numeric setting")

    def set_param(self, name: str, value: float) -> None:
        """Change one tunable gain, validated; the change applies from the next step."""
        if name not in self.tunable:
            raise SettingsError(name, value, f"not a live-tunable parameter of {self.name}; "
                                             f"tunable: {', '.join(self.tunable)}")
        p = self.schema.param(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SettingsError(name, value, "must be a number")
        new = self.settings.replace(**{name: p.validate(value)})
        old = self.settings
        self.settings = new
        self._configure()
        self._retuned(old, new)

    # ------------------------------------------------------------ helpers
    def _sample_arrays(self, t: float):
        p, dp, ddp = self.trajectory.sample(t)
        return (float(p[0]), float(p[1])), (float(dp[0]), float(dp[1])), (float(ddp[0]), float(ddp[1]))

    def _fault(self, t: Any) -> tuple[float, float]:
        self._state.update(tau_L=0.0, tau_R=0.0, saturated=0.0, fault=1.0)
        if isinstance(t, (int, float)) and math.isfinite(t):
            self._state["t"] = float(t)
        return (0.0, 0.0)

    def _clip(self, u0: float, u1: float) -> tuple[float, float, bool]:
        m = self._tau_max
        c0 = min(max(u0, -m), m)
        c1 = min(max(u1, -m), m)
        return c0, c1, (c0 != u0 or c1 != u1)

    def _configure(self) -> None:
        """Derived constants from the settings (called again after set_param)."""
        s = self.settings
        self._tau_max = s.tau_max
        K_A, K_B = plant_matrices(s.m, s.J_z, s.I_w, s.r, s.L, s.c_r, s.c_w)
        self.K_A_nominal: Mat2 = K_A  # the plant values of the settings ("true" for eq. 5.1)
        self.K_B_nominal: Mat2 = K_B
        self.K_A_model: Mat2 = scale(K_A, s.model_scale)  # what the controller starts from
        self.K_B_model: Mat2 = scale(K_B, s.model_scale)

    def _retuned(self, old: Settings, new: Settings) -> None:
        """Hook for gains whose change needs more than _configure (e.g. alpha)."""

    @classmethod
    def _state_keys(cls) -> tuple[str, ...]:
        return ("t", "x_ref", "y_ref", "ex", "ey", "v_ref", "w_ref", "dv_ref", "dw_ref",
                "e_v", "e_w") + cls._inner_keys() + ("tau_L", "tau_R", "saturated", "fault")

    @classmethod
    @abstractmethod
    def _inner_keys(cls) -> tuple[str, ...]: ...

    @abstractmethod
    def _reset_inner(self) -> None: ...

    @abstractmethod
    def _inner(self, v: float, w: float, v_ref: tuple[float, float],
               dv_ref: tuple[float, float]) -> tuple[float, float] | None:
        """Torques for this step (and state update), or None if not computable."""
