"""Step contract: saturation, non-finite inputs, singular estimates, determinism, reset."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller import make_controller, make_trajectory

DT = 0.01
NAMES = ["fo-sta-ac", "sta-ac", "smc-ac", "pi"]


def inputs(n=400, seed=3):
    """A recorded-looking input sequence: a robot roughly on the circle, with noise."""
    rng = np.random.default_rng(seed)
    seq = []
    for k in range(n):
        t = k * DT
        th = 0.15 * t
        pose = (2.1 * math.cos(th) + 0.01 * rng.standard_normal(), 2.1 * math.sin(th),
                th + math.pi / 2 + 0.05 * rng.standard_normal())
        vel = (0.3 + 0.05 * rng.standard_normal(), 0.15 + 0.05 * rng.standard_normal())
        seq.append((t, pose, vel))
    return seq


def torques(ctrl, seq):
    return [ctrl.step(t, p, v) for t, p, v in seq]


def make(name, **settings):
    return make_controller(name, settings, make_trajectory("circle", {}), DT)


PURE = {"projection": False, "freeze_on_saturation": False}
DETERMINISM_CASES = [(n, {}) for n in NAMES] + [("fo-sta-ac", {"fractional_method": m}) for m in
                                                ("gl-full", "gl-short", "oustaloup")] + \
    [(n, PURE) for n in ("fo-sta-ac", "sta-ac", "smc-ac")]


@pytest.mark.parametrize("name,settings", DETERMINISM_CASES)
def test_same_inputs_give_bit_identical_torques(name, settings):
    seq = inputs(1500)  # > 1024: gl-full grows its buffer during the run
    a = make(name, **settings)
    first = torques(a, seq)
    _ballast = [np.zeros(k + 1) for k in range(37)]  # shift allocations between the runs
    b = make(name, **settings)
    second = torques(b, seq)
    a.reset()
    third = torques(a, seq)
    assert first == second == third  # == on floats: bit for bit
    assert a.state() == b.state()
    del _ballast


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), None, "x"])
def test_non_finite_input_gives_zero_torque_and_leaves_state_intact(name, bad):
    seq = inputs(200)
    clean = torques(make(name), seq)
    c = make(name)
    out = []
    for k, (t, p, v) in enumerate(seq):
        if k == 100:
            for broken in ((t, (p[0], bad, p[2]), v), (t, p, (bad, v[1])), (bad, p, v)):
                assert c.step(*broken) == (0.0, 0.0)
                st = c.state()
                assert st["fault"] == 1.0 and st["tau_L"] == 0.0 and st["tau_R"] == 0.0
        out.append(c.step(t, p, v))
        assert c.state()["fault"] == 0.0
    assert out == clean  # the bad samples left no trace


@pytest.mark.parametrize("name", NAMES)
def test_torque_saturates_at_tau_max(name):
    c = make(name, tau_max=1.5)
    tau = c.step(0.0, (5.0, -4.0, 0.0), (0.0, 0.0))  # far from the reference: big command
    assert max(abs(tau[0]), abs(tau[1])) == 1.5
    assert c.state()["saturated"] == 1.0
    tau = c.step(0.01, (5.0, -4.0, 0.0), (0.0, 0.0))
    assert all(abs(x) <= 1.5 for x in tau)


def test_singular_estimate_gives_zero_torque_and_fault_not_nan():
    c = make("fo-sta-ac", projection=False)
    seq = inputs(20)
    torques(c, seq[:10])
    c.K_B_hat = ((0.0, 0.0), (0.0, 0.0))  # what the pure law can reach (see the noise test)
    t, p, v = seq[10]
    assert c.step(t, p, v) == (0.0, 0.0)
    assert c.state()["fault"] == 1.0


def test_state_has_the_common_keys():
    common = {"t", "x_ref", "y_ref", "ex", "ey", "v_ref", "w_ref", "dv_ref", "dw_ref", "e_v", "e_w",
              "tau_L", "tau_R", "saturated", "fault"}
    adaptive = {"s_v", "s_w", "lyapunov"} | {f"K{m}_hat_{i}{j}" for m in "AB" for i in "01" for j in "01"}
    for name in NAMES:
        c = make(name)
        c.step(0.0, (2.2, -0.2, math.pi / 2), (0.0, 0.0))
        st = c.state()
        assert common <= set(st)
        assert all(isinstance(v, float) for v in st.values())
        if name != "pi":
            assert adaptive <= set(st)
        if name in ("fo-sta-ac", "sta-ac"):
            assert {"nu_v", "nu_w"} <= set(st)
    st = make("fo-sta-ac").state()
    assert st["t"] == 0.0


def test_first_step_values_by_hand():
    """Default start: v_ref = (0.5, 2), e = -(0.5, 2), dv_ref = 0, D^alpha e = 0 at the first step,
    so s = e and u = K_B_hat^-1 (-K_A_hat 0 - K s - k1 |s|^mu s_hat + 0)."""
    from controller.model import inverse, matvec, plant_matrices, scale
    c = make("fo-sta-ac")
    tau = c.step(0.0, (2.2, -0.2, math.pi / 2), (0.0, 0.0))
    st = c.state()
    assert (st["v_ref"], st["w_ref"]) == pytest.approx((0.5, 2.0))
    assert (st["s_v"], st["s_w"]) == pytest.approx((-0.5, -2.0))
    ns = math.hypot(0.5, 2.0)
    a = tuple(5.0 * x + 1.5 * ns**0.5 * x / ns for x in (0.5, 2.0))
    _, KB = plant_matrices(9.0, 0.35, 0.001, 0.095, 0.33, 1.0, 0.1)
    expect = matvec(inverse(scale(KB, 0.8)), *a)
    assert tau == pytest.approx(expect, rel=1e-12)
    assert st["nu_v"] == pytest.approx(-DT * 0.1 * (-0.5 / ns))  # Euler: nu += dt (-k2 s_hat)
