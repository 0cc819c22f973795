"""Outer kinematic loop (paper section 3) and wheel/body velocity maps.

The controlled point x = (x, y) sits a0 ahead of the wheel axle (eq. 2.3):
dx/dt = R(psi) (v, w), R = [[cos, -a0 sin], [sin, a0 cos]].
"""
from __future__ import annotations

import math

# Sign of the position-error feedback in eq. 3.2. The paper prints
# dx_ref/dt - K_p x_err; with x_err = x_ref - x that is unstable and
# contradicts eq. 3.5, so the project uses + (docs/model.md errata 4).
# Tests flip this (monkeypatch) to show the tracking tests can fail.
_ERRATA4_SIGN = 1.0


def inverse_kinematics(psi: float, dp: tuple[float, float], x_err: tuple[float, float],
                       k_x: float, k_y: float, a0: float) -> tuple[float, float]:
    """v_ref = R(psi)^-1 (dx_ref/dt + K_p x_err), eq. 3.2 with the sign of errata 4.

    R(psi)^-1 = [[cos psi, sin psi], [-sin(psi)/a0, cos(psi)/a0]].
    """
    qx = dp[0] + _ERRATA4_SIGN * k_x * x_err[0]
    qy = dp[1] + _ERRATA4_SIGN * k_y * x_err[1]
    c, s = math.cos(psi), math.sin(psi)
    return (c * qx + s * qy, (-s * qx + c * qy) / a0)


def inverse_kinematics_rate(psi: float, v: float, w: float, dp: tuple[float, float],
                            ddp: tuple[float, float], x_err: tuple[float, float],
                            k_x: float, k_y: float, a0: float) -> tuple[float, float]:
    """d v_ref/dt of eq. 3.2 along the motion, from measured (v, w) and the reference's dp, ddp.

    v_ref = R^-1(psi) q, q = dp + K_p x_err; d/dt: w dR^-1/dpsi q + R^-1 (ddp + K_p (dp - dx)),
    with dx = R(psi) (v, w) (eq. 2.3). Used by dvref_method = "model".
    """
    sg = _ERRATA4_SIGN
    c, s = math.cos(psi), math.sin(psi)
    qx = dp[0] + sg * k_x * x_err[0]
    qy = dp[1] + sg * k_y * x_err[1]
    dx = c * v - a0 * s * w
    dy = s * v + a0 * c * w
    dqx = ddp[0] + sg * k_x * (dp[0] - dx)
    dqy = ddp[1] + sg * k_y * (dp[1] - dy)
    # dR^-1/dpsi = [[-sin, cos], [-cos/a0, -sin/a0]]
    dv = w * (-s * qx + c * qy) + (c * dqx + s * dqy)
    dw = w * (-c * qx - s * qy) / a0 + (-s * dqx + c * dqy) / a0
    return (dv, dw)


def forward_kinematics(psi: float, v: float, w: float, a0: float) -> tuple[float, float, float]:
    """(dx/dt, dy/dt, dpsi/dt) of the point a0 ahead of the axle, eq. 2.1."""
    c, s = math.cos(psi), math.sin(psi)
    return (c * v - a0 * s * w, s * v + a0 * c * w, w)


def wheel_to_body(omega_L: float, omega_R: float, r: float, d: float) -> tuple[float, float]:
    """Wheel angular speeds (rad/s) to body (v, w); d = L/2, the half track."""
    return (0.5 * r * (omega_R + omega_L), 0.5 * r * (omega_R - omega_L) / d)


def body_to_wheel(v: float, w: float, r: float, d: float) -> tuple[float, float]:
    """Body (v, w) to wheel speeds (omega_L, omega_R): omega_R = (v + d w)/r, omega_L = (v - d w)/r."""
    return ((v - d * w) / r, (v + d * w) / r)


class ReferenceRate:
    """Causal dv_ref/dt for the inner loop (docs/model.md errata 9).

    ``"backward"``: (v_ref[k] - v_ref[k-1]) / dt, zero at the first step; if
    ``filter_tau`` > 0 it passes a first-order low-pass, discretised exactly
    for a held input: y += (1 - exp(-dt/tau)) (x - y), starting at 0.
    ``"model"`` is computed by the caller with :func:`inverse_kinematics_rate`.
    """

    def __init__(self, dt: float, filter_tau: float = 0.0):
        self.dt = dt
        self.filter_tau = filter_tau
        self._gain = 1.0 if filter_tau <= 0.0 else 1.0 - math.exp(-dt / filter_tau)
        self.reset()

    def reset(self) -> None:
        self._prev: tuple[float, float] | None = None
        self._y = (0.0, 0.0)

    def update(self, v_ref: tuple[float, float]) -> tuple[float, float]:
        if self._prev is None:
            self._prev = v_ref
            return self._y  # zero at the first step
        raw = ((v_ref[0] - self._prev[0]) / self.dt, (v_ref[1] - self._prev[1]) / self.dt)
        self._prev = v_ref
        g = self._gain
        self._y = (self._y[0] + g * (raw[0] - self._y[0]), self._y[1] + g * (raw[1] - self._y[1]))
        return self._y
