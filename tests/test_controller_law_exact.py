"""The written-out inner loop and GLSOE.update2 are the helper-based law bit for bit.

AdaptiveSliding._inner evaluates matvec, det, inverse, the clip and lyapunov inline and reads
D^alpha through update2 (no 2-arrays); the reference here is the law written with those helpers
and FractionalDerivative.update on arrays, as it was before. Random inputs over thousands of
steps, several settings, a live alpha change (gl-soe rebuilt), a reset and faulty samples: the
torques and every state value must have the same bits.
"""
from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from controller import make_controller, make_trajectory, make_fractional
from controller import inner
from controller.model import det, inverse, matvec


def _reference_inner(self, v, w, v_ref, dv_ref):
    """The law through the helpers (controller.model, _clip, lyapunov) and update on arrays."""
    st = self.settings
    e0, e1 = v - v_ref[0], w - v_ref[1]
    if self._frac is not None:
        De = self._frac.update(np.array((e0, e1)))
        De0, De1 = float(De[0]), float(De[1])
        s0, s1 = e0 + st.lambda1 * De0, e1 + st.lambda1 * De1
    else:
        s0, s1 = e0, e1
    ns = math.hypot(s0, s1)
    den = max(ns, self._den_floor)
    sh0, sh1 = s0 / den, s1 / den
    if self.super_twisting:
        sw = st.k1 * ns ** st.mu
        u_sw = (-sw * sh0 + self.nu[0], -sw * sh1 + self.nu[1])
    else:
        u_sw = (-st.k1 * sh0, -st.k1 * sh1)
    ka = matvec(self.K_A_hat, v, w)
    a0 = -ka[0] + dv_ref[0] - st.K_v * s0 + u_sw[0]
    a1 = -ka[1] + dv_ref[1] - st.K_w * s1 + u_sw[1]
    KB = self.K_B_hat
    dKB = det(KB)
    if not (math.isfinite(dKB) and abs(dKB) > 1e-12 * abs(det(self.K_B_nominal))):
        return None
    u0, u1 = matvec(inverse(KB), a0, a1)
    if not math.isfinite(u0 + u1):
        return None
    tau_L, tau_R, saturated = self._clip(u0, u1)
    V = self.lyapunov(s0, s1)
    dt = self.dt
    if self.super_twisting:
        self.nu = (self.nu[0] - dt * st.k2 * sh0, self.nu[1] - dt * st.k2 * sh1)
    if not (saturated and st.freeze_on_saturation):
        gA = inner._ERRATA5_SIGN * dt * st.b_A * st.k2
        gB = inner._ERRATA5_SIGN * dt * st.b_B * st.k2
        KA_hat = ((self.K_A_hat[0][0] + gA * sh0 * v, self.K_A_hat[0][1] + gA * sh0 * w),
                  (self.K_A_hat[1][0] + gA * sh1 * v, self.K_A_hat[1][1] + gA * sh1 * w))
        KB_hat = ((KB[0][0] + gB * sh0 * tau_L, KB[0][1] + gB * sh0 * tau_R),
                  (KB[1][0] + gB * sh1 * tau_L, KB[1][1] + gB * sh1 * tau_R))
        if st.projection:
            KA_hat = self._project(KA_hat, self._box[0])
            KB_hat = self._project(KB_hat, self._box[1])
        self.K_A_hat, self.K_B_hat = KA_hat, KB_hat
    out = self._state
    out["s_v"], out["s_w"], out["tau_L"], out["tau_R"] = s0, s1, tau_L, tau_R
    out["saturated"], out["fault"], out["lyapunov"] = float(saturated), 0.0, V
    if self.super_twisting:
        out["nu_v"], out["nu_w"] = self.nu
    if self._frac is not None:
        out["De_v"], out["De_w"] = De0, De1
    (out["KA_hat_00"], out["KA_hat_01"]), (out["KA_hat_10"], out["KA_hat_11"]) = self.K_A_hat
    (out["KB_hat_00"], out["KB_hat_01"]), (out["KB_hat_10"], out["KB_hat_11"]) = self.K_B_hat
    return (tau_L, tau_R)


def _bits(x) -> bytes:
    return struct.pack("<d", float(x))


CASES = [
    ("fo-sta-ac", {}, "circle"), ("fo-sta-ac", {"projection": False}, "figure8"),
    ("fo-sta-ac", {"boundary_layer": True}, "circle"), ("fo-sta-ac", {"dvref_method": "model"}, "concentric"),
    ("fo-sta-ac", {"fractional_method": "gl-full"}, "circle"),
    ("fo-sta-ac", {"fractional_method": "oustaloup"}, "circle"), ("fo-sta-ac", {"fractional_window": 16}, "line"),
    ("fo-sta-ac", {"freeze_on_saturation": True, "tau_max": 0.5}, "circle"),
    ("sta-ac", {}, "circle"), ("smc-ac", {}, "figure8"),
]


@pytest.mark.parametrize("name, settings, trajectory", CASES)
def test_the_written_out_law_is_the_helpers_law_bit_for_bit(name, settings, trajectory):
    fast = make_controller(name, settings, make_trajectory(trajectory, {}), 0.01)
    ref = make_controller(name, settings, make_trajectory(trajectory, {}), 0.01)
    ref._inner = _reference_inner.__get__(ref)
    rng = random.Random(hash((name, trajectory, tuple(sorted(settings)))) & 0xFFFF)
    n = 2500
    for k in range(n):
        if k == n // 3 and name == "fo-sta-ac":
            for c in (fast, ref):
                c.set_param("alpha", 0.7)  # gl-soe rebuilt: update2 reads the new operator's e(0)
        if k == 2 * n // 3:
            for c in (fast, ref):
                c.reset()
        pose = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-4, 4))
        vel = (rng.uniform(-0.6, 0.6), rng.uniform(-1.5, 1.5))
        if k % 401 == 7:
            pose = (math.nan, 0.0, 0.0)  # a faulty sample: the state stays as it was
        a, b = fast.step(k * 0.01, pose, vel), ref.step(k * 0.01, pose, vel)
        assert [_bits(x) for x in a] == [_bits(x) for x in b], f"step {k}"
        sa, sb = fast.state(), ref.state()
        assert list(sa) == list(sb) and [_bits(x) for x in sa.values()] == [_bits(x) for x in sb.values()], k
    assert fast.state()["fault"] == 0.0 and any(x != 0.0 for x in fast.step(n * 0.01, (2.1, 0.0, 1.5), (0.1, 0.0)))


@pytest.mark.parametrize("method", ["gl-soe", "gl-full", "gl-short", "oustaloup"])
def test_update2_is_update_on_arrays_bit_for_bit(method):
    opts = {"memory": 0.3} if method == "gl-short" else {}
    a, b = make_fractional(method, 0.81, 0.01, 2, **opts), make_fractional(method, 0.81, 0.01, 2, **opts)
    rng = np.random.default_rng(3)
    for k in range(3000):
        if k == 1000:
            a, b = a.rebuilt(0.6), b.rebuilt(0.6)
        if k == 2000:
            a.reset(), b.reset()
        e0, e1 = (float(x) for x in rng.normal(0.0, [0.5, 2.0]) * (10.0 ** rng.integers(-8, 3)))
        got = a.update2(e0, e1)
        want = b.update(np.array((e0, e1)))
        assert [_bits(x) for x in got] == [_bits(x) for x in want] and all(type(x) is float for x in got), k
    assert a.steps == b.steps
