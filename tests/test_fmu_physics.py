"""The plant FMU's physics against closed forms and an independent numpy RK4.

Everything runs the real compiled FMU through fmpy (plant_fmu.Plant). The
reference model below is written from docs/model.md "Plant", not from the C.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from plant_fmu import PARAMETERS, Plant

DEFAULTS = {name: info.default for name, info in PARAMETERS.items()}


# --------------------------------------------------------------------------
# the independent reference: docs/model.md "Plant" in numpy


def sat(u, limit):
    return np.clip(u, -limit, limit)


def reference_rhs(s, u, p):
    """s = (x, y, psi, v, w, tau_L_lag, tau_R_lag); u = (tau_L, tau_R, xi_L, xi_R, delta_v, delta_w)."""
    x, y, psi, v, w, lag_L, lag_R = s
    tau_L, tau_R, xi_L, xi_R, delta_v, delta_w = u
    d = p["L"] / 2
    m = p["m"] * p["scale_mass"]
    J = p["J_z"] * p["scale_inertia"]
    m_eff = m + 2 * p["I_w"] / p["r"] ** 2
    J_eff = J + 2 * p["I_w"] * d ** 2 / p["r"] ** 2
    K_A = -np.diag([p["c_r"] * p["scale_friction"] / m_eff, p["c_w"] * p["scale_friction"] / J_eff])
    K_B = np.array([[1 / (p["r"] * m_eff), 1 / (p["r"] * m_eff)],
                    [-d / (p["r"] * J_eff), d / (p["r"] * J_eff)]])
    cmd = sat(np.array([tau_L, tau_R]), p["tau_max"])
    applied = np.array([lag_L, lag_R]) if p["motor_lag"] else cmd
    torque = applied + np.array([xi_L, xi_R])
    acc = K_A @ np.array([v, w]) + K_B @ torque + np.array([delta_v, delta_w])
    if p["coulomb"]:
        sf = p["scale_friction"]
        acc -= np.array([sf * p["F_c"] * math.tanh(v / p["v_eps"]) / m_eff,
                         sf * p["T_c"] * math.tanh(w / p["v_eps"]) / J_eff])
    dlag = (cmd - applied) / p["T_m"] if p["motor_lag"] else np.zeros(2)
    return np.array([v * math.cos(psi) - p["a0"] * w * math.sin(psi),
                     v * math.sin(psi) + p["a0"] * w * math.cos(psi),
                     w, acc[0], acc[1], dlag[0], dlag[1]])


def reference_step(s, u, h, p):
    n = max(1, math.ceil(h / p["h_max"] - 1e-9))
    hs = h / n
    for _ in range(n):
        k1 = reference_rhs(s, u, p)
        k2 = reference_rhs(s + hs / 2 * k1, u, p)
        k3 = reference_rhs(s + hs / 2 * k2, u, p)
        k4 = reference_rhs(s + hs * k3, u, p)
        s = s + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def plant_state(plant: Plant) -> np.ndarray:
    o = plant.outputs()
    return np.array([o.x, o.y, o.psi, o.v, o.w, plant.get("tau_L_lag"), plant.get("tau_R_lag")])


def effective(p):
    d = p["L"] / 2
    m_eff = p["m"] * p["scale_mass"] + 2 * p["I_w"] / p["r"] ** 2
    J_eff = p["J_z"] * p["scale_inertia"] + 2 * p["I_w"] * d ** 2 / p["r"] ** 2
    return d, m_eff, J_eff


# --------------------------------------------------------------------------
# closed forms


@pytest.mark.parametrize("psi0", [0.0, 0.7])
def test_equal_torques_from_rest_give_first_order_speed_on_a_straight_line(psi0):
    tau = 0.4
    p = dict(DEFAULTS, x0=0.3, y0=-0.2, psi0=psi0)
    d, m_eff, _ = effective(p)
    v_ss = 2 * tau / (p["r"] * p["c_r"])
    T = m_eff / p["c_r"]
    with Plant({"x0": 0.3, "y0": -0.2, "psi0": psi0}) as plant:
        for k in range(1, 301):
            o = plant.step(0.01, tau, tau)
            t = 0.01 * k
            s = v_ss * (t - T * (1 - math.exp(-t / T)))  # distance travelled
            assert o.v == pytest.approx(v_ss * (1 - math.exp(-t / T)), abs=1e-9)
            assert o.w == 0.0 and o.psi == psi0
            assert o.x == pytest.approx(0.3 + s * math.cos(psi0), abs=1e-9)
            assert o.y == pytest.approx(-0.2 + s * math.sin(psi0), abs=1e-9)
            assert o.omega_L == o.omega_R == pytest.approx(o.v / p["r"], rel=1e-12)
            assert o.tau_L_applied == o.tau_R_applied == tau


def test_opposite_torques_give_pure_rotation_with_the_a0_point_on_a_circle():
    tau = 0.3
    p = DEFAULTS
    d, _, J_eff = effective(p)
    w_ss = 2 * d * tau / (p["r"] * p["c_w"])
    T = J_eff / p["c_w"]
    a0 = p["a0"]
    with Plant() as plant:
        for k in range(1, 301):
            o = plant.step(0.01, -tau, tau)
            t = 0.01 * k
            psi = w_ss * (t - T * (1 - math.exp(-t / T)))
            assert o.w == pytest.approx(w_ss * (1 - math.exp(-t / T)), abs=1e-9)
            assert o.v == 0.0
            assert o.psi == pytest.approx(psi, abs=1e-9)
            # the axle midpoint stays at (-a0, 0); the tracked point circles it at radius a0
            assert o.x == pytest.approx(-a0 + a0 * math.cos(psi), abs=1e-9)
            assert o.y == pytest.approx(a0 * math.sin(psi), abs=1e-9)
            assert math.hypot(o.x + a0, o.y) == pytest.approx(a0, abs=1e-9)
            assert o.omega_R == pytest.approx(d * o.w / p["r"], rel=1e-12)
            assert o.omega_L == pytest.approx(-d * o.w / p["r"], rel=1e-12)


# --------------------------------------------------------------------------
# against the independent RK4


CASES = {
    "defaults": {},
    "everything_on": {"coulomb": True, "motor_lag": True, "scale_mass": 1.3, "scale_inertia": 0.8,
                      "scale_friction": 1.7, "tau_max": 2.0, "c_r": 2.5, "a0": 0.2,
                      "x0": 1.0, "y0": -2.0, "psi0": 2.0, "v0": 0.3, "w0": -0.4},
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("h, h_max", [(0.01, 1e-3), (0.0025, 1e-3)])
def test_matches_independent_rk4_for_random_piecewise_constant_inputs(case, h, h_max):
    params = dict(CASES[case], h_max=h_max)
    p = dict(DEFAULTS, **params)
    rng = np.random.default_rng(7)
    s = np.array([p["x0"], p["y0"], p["psi0"], p["v0"], p["w0"], 0.0, 0.0])
    with Plant(params) as plant:
        for _ in range(300):
            u = np.concatenate([rng.uniform(-4, 4, 2), rng.normal(0, 0.3, 2), rng.normal(0, 0.2, 2)])
            plant.step(h, *u)
            s = reference_step(s, u, h, p)
            np.testing.assert_allclose(plant_state(plant), s, rtol=0, atol=1e-9)
        assert plant.t == pytest.approx(300 * h)


def test_one_long_step_equals_sub_steps_of_h_max():
    with Plant({"h_max": 1e-3}) as a, Plant({"h_max": 1e-3}) as b:
        for _ in range(20):
            oa = a.step(0.01, 1.0, 0.5)
            for _ in range(10):
                ob = b.step(0.001, 1.0, 0.5)
        np.testing.assert_allclose(plant_state(a), plant_state(b), rtol=0, atol=1e-12)
        assert oa.t == pytest.approx(ob.t)


def test_h_max_sets_the_accuracy_of_a_step():
    """A coarse h_max is measurably less accurate than a fine one against the closed form."""
    tau, h = 1.0, 0.2
    p = DEFAULTS
    # rotation: T = J_eff / c_w ~ 3.6 s; a single 0.2 s RK4 step vs 200 sub-steps
    d, _, J_eff = effective(p)
    w_ss, T = 2 * d * tau / (p["r"] * p["c_w"]), J_eff / p["c_w"]
    exact = w_ss * (1 - math.exp(-h / T))
    errors = {}
    for h_max in (0.2, 1e-3):
        with Plant({"h_max": h_max}) as plant:
            errors[h_max] = abs(plant.step(h, -tau, tau).w - exact)
    assert errors[1e-3] < 1e-12 < errors[0.2]


# --------------------------------------------------------------------------
# saturation, Coulomb friction, motor lag


@pytest.mark.parametrize("tau_max", [5.0, 1.5])
def test_commanded_torque_saturates_at_tau_max(tau_max):
    with Plant({"tau_max": tau_max}) as over, Plant({"tau_max": tau_max}) as at_limit:
        for _ in range(50):
            o = over.step(0.01, 20.0, -7.0)
            at_limit.step(0.01, tau_max, -tau_max)
        assert (o.tau_L_applied, o.tau_R_applied) == (tau_max, -tau_max)
        np.testing.assert_array_equal(plant_state(over), plant_state(at_limit))


def test_disturbance_xi_acts_after_saturation():
    """xi is added to the saturated torque: 20 N m + xi behaves as 5 N m + xi."""
    with Plant() as a, Plant() as b:
        for _ in range(50):
            oa = a.step(0.01, 20.0, 20.0, xi_L=1.0, xi_R=1.0)
            b.step(0.01, 6.0, 6.0)  # saturated to 5, no xi: must differ
        assert oa.tau_L_applied == 5.0  # xi not included in the applied torque
        p = DEFAULTS
        _, m_eff, _ = effective(p)
        v_ss, T = 2 * 6.0 / (p["r"] * p["c_r"]), m_eff / p["c_r"]
        assert oa.v == pytest.approx(v_ss * (1 - math.exp(-0.5 / T)), abs=1e-9)  # 5 + 1 = 6 N m
        assert b.outputs().v < oa.v


def test_coulomb_friction_derivative_and_breakaway():
    p = dict(DEFAULTS, coulomb=True)
    _, m_eff, J_eff = effective(p)
    d = p["L"] / 2
    with Plant({"coulomb": True}) as plant:
        for _ in range(100):
            o = plant.step(0.01, 1.0, 1.4)
        tau_sum, tau_diff = 2.4, 0.4
        dv = (-p["c_r"] * o.v + tau_sum / p["r"] - p["F_c"] * math.tanh(o.v / p["v_eps"])) / m_eff
        dw = (-p["c_w"] * o.w + d * tau_diff / p["r"] - p["T_c"] * math.tanh(o.w / p["v_eps"])) / J_eff
        assert plant.get("der(v)") == pytest.approx(dv, rel=1e-12)
        assert plant.get("der(w)") == pytest.approx(dw, rel=1e-12)

    # below breakaway (2 tau / r < F_c) the robot only creeps: c_r v + F_c tanh(v/v_eps) = 2 tau / r
    tau = 0.02
    force = 2 * tau / p["r"]
    assert force < p["F_c"]
    v_creep = brentq(lambda v: p["c_r"] * v + p["F_c"] * math.tanh(v / p["v_eps"]) - force, 0, 1)
    with Plant({"coulomb": True}) as plant:
        for _ in range(200):
            o = plant.step(0.01, tau, tau)
        assert o.v == pytest.approx(v_creep, rel=1e-6)
    with Plant() as plant:  # without Coulomb friction the same torque goes 100x faster
        for _ in range(200):
            o_free = plant.step(0.01, tau, tau)
        assert o_free.v > 10 * v_creep


def test_motor_lag_applied_torque_follows_first_order_response():
    T_m = DEFAULTS["T_m"]
    with Plant({"motor_lag": True, "h_max": 1e-4}) as plant:
        for k in range(1, 101):
            o = plant.step(0.001, 2.0, -20.0)
            t = 0.001 * k
            assert o.tau_L_applied == pytest.approx(2.0 * (1 - math.exp(-t / T_m)), abs=1e-9)
            # the lag acts on the saturated command: it heads for -tau_max, not -20
            assert o.tau_R_applied == pytest.approx(-5.0 * (1 - math.exp(-t / T_m)), abs=1e-9)
        assert plant.get("der(tau_L_lag)") == pytest.approx((2.0 - o.tau_L_applied) / T_m, rel=1e-9)


def test_motor_lag_off_means_the_lag_states_stay_zero():
    with Plant() as plant:
        for _ in range(10):
            o = plant.step(0.01, 2.0, 1.0)
        assert (o.tau_L_applied, o.tau_R_applied) == (2.0, 1.0)
        assert plant.get("tau_L_lag") == 0.0 and plant.get("der(tau_L_lag)") == 0.0


# --------------------------------------------------------------------------
# tunable parameters


@pytest.mark.parametrize("name, value", [("scale_mass", 1.5), ("scale_inertia", 1.5),
                                         ("scale_friction", 1.7)])
def test_tunable_scale_change_takes_effect_at_that_time(name, value):
    params = {"coulomb": True}
    with Plant(params) as changed, Plant(params) as unchanged:
        for _ in range(100):
            a = changed.step(0.01, 1.0, 1.6)
            b = unchanged.step(0.01, 1.0, 1.6)
        assert a == b  # identical up to the change
        before = (changed.get("der(v)"), changed.get("der(w)"))
        changed.set_tunable(name, value)
        after = (changed.get("der(v)"), changed.get("der(w)"))

        p = dict(DEFAULTS, coulomb=True, **{name: value})
        d, m_eff, J_eff = effective(p)
        sf = p["scale_friction"]
        dv = (-sf * p["c_r"] * a.v + 2.6 / p["r"] - sf * p["F_c"] * math.tanh(a.v / p["v_eps"])) / m_eff
        dw = (-sf * p["c_w"] * a.w + d * 0.6 / p["r"] - sf * p["T_c"] * math.tanh(a.w / p["v_eps"])) / J_eff
        assert after == pytest.approx((dv, dw), rel=1e-12)
        if name == "scale_inertia":
            assert after[0] == before[0] and after[1] != before[1]
        else:
            assert after[0] != before[0]
        assert changed.get(name) == value

        a = changed.step(0.01, 1.0, 1.6)
        b = unchanged.step(0.01, 1.0, 1.6)
        assert a != b and a.t == b.t


# --------------------------------------------------------------------------
# the stored reference output (Reference-FMUs style)

REFERENCE_CSV = Path(__file__).resolve().parent.parent / "plant_fmu" / "c" / "ddmr_plant_ref.csv"
REFERENCE_SETTINGS = {"coulomb": True, "motor_lag": True, "psi0": 0.5, "x0": 2.2, "y0": -0.2}
REFERENCE_INPUTS = {"tau_L": 0.8, "tau_R": 1.3, "xi_L": 0.1, "xi_R": 0.0, "delta_v": 0.0,
                    "delta_w": 0.05}
REFERENCE_COLUMNS = ["time", "x", "y", "psi", "v", "w", "omega_L", "omega_R",
                     "tau_L_applied", "tau_R_applied"]


def write_reference_csv(path: Path = REFERENCE_CSV) -> None:
    """Writes the reference output from the numpy model above (not from the FMU)."""
    p = dict(DEFAULTS, **REFERENCE_SETTINGS)
    d = p["L"] / 2
    u = np.array([REFERENCE_INPUTS[n] for n in ("tau_L", "tau_R", "xi_L", "xi_R", "delta_v", "delta_w")])
    s = np.array([p["x0"], p["y0"], p["psi0"], p["v0"], p["w0"], 0.0, 0.0])
    rows = []
    for k in range(101):
        if k:
            s = reference_step(s, u, 0.05, p)
        x, y, psi, v, w, lag_L, lag_R = s
        rows.append([0.05 * k, x, y, psi, v, w, (v - d * w) / p["r"], (v + d * w) / p["r"], lag_L, lag_R])
    header = ("# DDMR plant reference output: numpy RK4 (tests/test_fmu_physics.py), h = 50 ms in 1 ms steps;\n"
              f"# parameters {REFERENCE_SETTINGS}, constant inputs {REFERENCE_INPUTS}\n")
    body = "\n".join(",".join(repr(float(v)) for v in row) for row in rows)
    path.write_text(header + ",".join(REFERENCE_COLUMNS) + "\n" + body + "\n")


@pytest.mark.parametrize("fmi_version", [2, 3])
@pytest.mark.parametrize("fmi_type, atol", [("CoSimulation", 1e-9), ("ModelExchange", 1e-6)])
def test_both_interfaces_reproduce_the_stored_reference_output(fmi_version, fmi_type, atol):
    from fmpy.simulation import simulate_fmu

    from plant_fmu import build

    lines = [ln for ln in REFERENCE_CSV.read_text().splitlines() if not ln.startswith("#")]
    ref = np.genfromtxt(lines, delimiter=",", names=True)
    result = simulate_fmu(str(build.compiled_fmu(fmi_version)), fmi_type=fmi_type,
                          stop_time=5.0, output_interval=0.05, relative_tolerance=1e-10,
                          start_values={**REFERENCE_SETTINGS, **REFERENCE_INPUTS},
                          output=REFERENCE_COLUMNS[1:])
    assert len(result) == len(ref)
    for name in REFERENCE_COLUMNS:
        np.testing.assert_allclose(result[name], ref[name], rtol=0, atol=atol, err_msg=name)


if __name__ == "__main__":  # regenerate the stored reference output
    write_reference_csv()
    print(f"wrote {REFERENCE_CSV}")
