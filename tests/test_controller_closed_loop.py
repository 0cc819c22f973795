"""Closed loop: each controller against a small Python DDMR plant (not the FMU).

The plant is docs/model.md's (x, y, psi, v, w) with K_A, K_B from the same
formulas the controller uses, integrated by RK4 (2 substeps per control
period, torque held), optionally with the nonlinearities the controller's
model lacks (Coulomb friction smoothed by tanh(speed/0.01), 20 ms motor lag:
study 6.1's "model uncertainty"). Control period 0.01 s throughout.

Measured numbers behind the thresholds are written next to each assertion.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import controller.inner as inner_mod
import controller.kinematics as kin_mod
from controller import DEFAULT_START_POSE, make_controller, make_trajectory
from controller.model import plant_matrices

DT = 0.01


class Plant:
    def __init__(self, coulomb: bool = False, lag: float | None = None, tau_max: float = 5.0,
                 m=9.0, J_z=0.35, I_w=0.001, r=0.095, L=0.330, a0=0.10, c_r=1.0, c_w=0.1):
        KA, KB = plant_matrices(m, J_z, I_w, r, L, c_r, c_w)
        self.KA, self.KB = np.array(KA), np.array(KB)
        d = L / 2
        m_eff, J_eff = m + 2 * I_w / r**2, J_z + 2 * I_w * d**2 / r**2
        self.coulomb = np.array([1.0 / m_eff, 0.05 / J_eff]) if coulomb else None
        self.lag, self.a0, self.tau_max = lag, a0, tau_max

    def deriv(self, z, u):
        psi, v, w = z[2], z[3], z[4]
        tau = z[5:7] if self.lag else u
        acc = self.KA @ z[3:5] + self.KB @ tau
        if self.coulomb is not None:
            acc = acc - self.coulomb * np.tanh(z[3:5] / 0.01)
        c, s = math.cos(psi), math.sin(psi)
        out = [c * v - self.a0 * s * w, s * v + self.a0 * c * w, w, acc[0], acc[1]]
        if self.lag:
            out += list((u - z[5:7]) / self.lag)
        return np.array(out)

    def step(self, z, u, dt, substeps=2):
        u = np.clip(np.asarray(u, float), -self.tau_max, self.tau_max)
        h = dt / substeps
        for _ in range(substeps):
            k1 = self.deriv(z, u)
            k2 = self.deriv(z + h / 2 * k1, u)
            k3 = self.deriv(z + h / 2 * k2, u)
            k4 = self.deriv(z + h * k3, u)
            z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return z

    def initial(self, pose):
        return np.array(list(pose) + [0.0, 0.0] + ([0.0, 0.0] if self.lag else []))


def simulate(ctrl, plant, T, noise=0.0, seed=0, start=DEFAULT_START_POSE):
    """Run T seconds; return the list of controller state() dicts, one per step."""
    rng = np.random.default_rng(seed)
    z = plant.initial(start)
    n = int(round(T / DT))
    out = []
    for k in range(n + 1):
        vel = (z[3], z[4])
        if noise:
            vel = (z[3] + noise * rng.standard_normal(), z[4] + noise * rng.standard_normal())
        u = ctrl.step(k * DT, (z[0], z[1], z[2]), vel)
        out.append(ctrl.state())
        if k < n:
            z = plant.step(z, u, DT)
    return out


def position_error(hist):
    return np.array([math.hypot(h["ex"], h["ey"]) for h in hist])


def circle_controller(name, **settings):
    return make_controller(name, settings, make_trajectory("circle", {}), DT)


# ------------------------------------------------------------------ tracking

@pytest.mark.parametrize("name", ["fo-sta-ac", "sta-ac", "smc-ac", "pi"])
def test_tracks_default_circle_under_model_uncertainty(name):
    """Default circle from (2.2, -0.2, pi/2); plant with Coulomb friction and motor lag,
    controller model at 0.8 x. Measured max error on [30, 60] s: fo-sta-ac 0.73 mm with
    the default gl-soe (1.7 mm with gl-short's 10 s memory, whose tail of D^alpha of
    e - e(0) never decays: see controller/fractional.py), smc-ac 1.1 mm, sta-ac and
    pi < 0.1 mm."""
    hist = simulate(circle_controller(name), Plant(coulomb=True, lag=0.02), 60.0)
    err = position_error(hist)
    assert err[0] == pytest.approx(math.hypot(0.2, 0.2))
    assert err[int(10 / DT)] < 0.02
    assert err[int(30 / DT):].max() < 0.01
    assert not any(h["fault"] for h in hist)


def test_tracking_fails_with_errata_4_sign_flipped(monkeypatch):
    """The printed sign of eq. 3.2 (- K_p x_err) makes the outer loop unstable (measured: 240 m at 10 s)."""
    monkeypatch.setattr(kin_mod, "_ERRATA4_SIGN", -1.0)
    err = position_error(simulate(circle_controller("fo-sta-ac"), Plant(coulomb=True, lag=0.02), 10.0))
    assert err[-1] > 1.0


FAST_ADAPTATION = dict(k2=1.0, b_A=0.9, b_B=0.9, projection=False, freeze_on_saturation=False,
                       boundary_layer=True, boundary_width=0.05)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_errata_5_sign_matters_when_adaptation_is_fast(monkeypatch, sign):
    """With the paper's gains the estimates move slowly (b k2 = 0.005 /s): flipping errata 5
    changes nothing visible in 60 s. With fast adaptation (k2 = 1, b = 0.9, paper allows b < 1),
    SMC-AC (no integrator to absorb the error) shows it. Measured: + sign, max error on
    [30, 60] s 0.1 mm, V 3.18 -> 1.27; flipped, 41 mm and V 3.18 -> 35."""
    monkeypatch.setattr(inner_mod, "_ERRATA5_SIGN", sign)
    hist = simulate(circle_controller("smc-ac", **FAST_ADAPTATION), Plant(), 60.0)
    err = position_error(hist)[int(30 / DT):].max()
    V0, V1 = hist[0]["lyapunov"], hist[-1]["lyapunov"]
    if sign > 0:
        assert err < 0.005 and V1 < V0
    else:
        assert err > 0.02 and V1 > 5 * V0


# ------------------------------------------------------------------ Lyapunov (eq. 5.1)

@pytest.mark.parametrize("model_scale", [0.8, 1.25])
@pytest.mark.parametrize("name", ["fo-sta-ac", "sta-ac", "smc-ac"])
def test_lyapunov_does_not_increase_in_matched_case(name, model_scale):
    """Matched model (plant = the controller's nominal plant, no disturbance), pure adaptive
    law (no projection, no freeze), boundary layer 0.05 on s_hat.

    V never rises by more than 8e-5 in a step (measured) and all rises together are below
    4e-4 over 30 s, against a fall of about 0.2 in the first second: "non-increasing
    within discretisation tolerance". The rises all happen inside the boundary layer,
    where the adaptation uses s/phi but d|s|/dt uses s/|s|, so the cross terms of
    eq. 5.7 cancel only partly.

    Without the boundary layer the pure law is different, see the next test.
    """
    c = circle_controller(name, projection=False, freeze_on_saturation=False, boundary_layer=True,
                          boundary_width=0.05, model_scale=model_scale)
    hist = simulate(c, Plant(), 30.0)
    V = np.array([h["lyapunov"] for h in hist])
    dV = np.diff(V)
    assert dV.max() < 5e-4
    assert np.clip(dV, 0, None).sum() < 2e-3
    assert V[-1] < V[0] - 0.15
    assert not any(h["saturated"] for h in hist)


def test_pure_law_without_boundary_layer_drifts_through_discrete_chattering():
    """Recorded behaviour of the paper's pure law at dt = 0.01 (all options off), matched plant.

    After the reaching phase FO-STA-AC settles into a period-2 limit cycle: s_v flips sign
    every step (amplitude ~0.012; the fractional term's instantaneous gain lambda1 h^-alpha
    = 4.2 amplifies the chattering of e), and the torque flips with it. The adaptive law
    dK_B_hat = b_B k2 s_hat u^T then sees s_hat and u anti-correlated and rectifies them
    into a steady drift of K_B_hat away from the plant: V of eq. 5.1 rises (measured
    20.125 at 1 s -> 20.472 at 60 s), all of it in the K_B trace term. The continuous-time
    proof does not cover this; the boundary layer (previous test) removes it.
    """
    c = circle_controller("fo-sta-ac", projection=False, freeze_on_saturation=False)
    hist = simulate(c, Plant(), 60.0)
    V = np.array([h["lyapunov"] for h in hist])
    KA, KB = plant_matrices(9.0, 0.35, 0.001, 0.095, 0.33, 1.0, 0.1)

    def trace_B(h):
        return sum((KB[i][j] - h[f"KB_hat_{i}{j}"]) ** 2 for i in range(2) for j in range(2)) / (2 * 0.05)

    k1, k60 = int(1 / DT), len(hist) - 1
    rise = V[k60] - V[k1]
    assert rise > 0.2
    assert trace_B(hist[k60]) - trace_B(hist[k1]) > 0.9 * rise
    s_v = np.array([h["s_v"] for h in hist[int(30 / DT):int(31 / DT)]])
    assert np.all(s_v[1:] * s_v[:-1] < 0)  # period-2: the sign flips every step


# ------------------------------------------------------------------ sensor noise

def test_projection_keeps_estimates_bounded_under_sensor_noise():
    """AWGN sigma = 0.1 on measured v, w (seeded), plant with Coulomb friction and lag, 90 s.

    The noise in s reaches u through -K s, so s_hat and u are correlated and the law
    dK_B_hat = b_B k2 s_hat u^T drifts: K_B_hat[0, :] falls steadily (about -0.005 /s).
    With projection (default) it stops at the box edge 0.5 x nominal and tracking holds
    (measured max error on [60, 90] s: 40 mm, noise-driven). Without projection (pure law) K_B_hat[0, :]
    reaches ~0 by 80 s, the v-channel gain explodes, the torque saturates and the robot
    leaves the circle (measured error 6.9 m at 90 s). At sigma = 0.05 the same happens
    later (K_B_hat[0, 0] ~ 0 at 130 s, error 3.8 m at 150 s).
    """
    _, KB = plant_matrices(9.0, 0.35, 0.001, 0.095, 0.33, 1.0, 0.1)
    box = 0.5 * max(abs(KB[0][0]), abs(KB[0][1]))
    with_proj = simulate(circle_controller("fo-sta-ac"), Plant(coulomb=True, lag=0.02), 90.0,
                         noise=0.1, seed=1)
    for h in with_proj:
        for i in range(2):
            row_scale = max(abs(KB[i][0]), abs(KB[i][1]))
            for j in range(2):
                assert abs(h[f"KB_hat_{i}{j}"] - KB[i][j]) <= 0.5 * row_scale + 1e-12
    assert with_proj[-1]["KB_hat_00"] == pytest.approx(KB[0][0] - box)  # it did reach the edge
    assert position_error(with_proj)[int(60 / DT):].max() < 0.08

    pure = simulate(circle_controller("fo-sta-ac", projection=False, freeze_on_saturation=False),
                    Plant(coulomb=True, lag=0.02), 90.0, noise=0.1, seed=1)
    assert abs(pure[-1]["KB_hat_00"]) < 0.05 * KB[0][0]
    assert position_error(pure)[-1] > 1.0
    assert all(math.isfinite(h["tau_L"]) and math.isfinite(h["tau_R"]) for h in pure)
