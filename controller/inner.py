"""Inner velocity loops: FO-STA-AC (paper sections 4-5) and its baselines.

FO-STA-AC, per control period dt (docs/model.md "Inner loop"):

    e     = v_meas - v_ref                                    eq. 4.5
    s     = e + lambda1 D^alpha e                             eq. 4.6 (the paper's r)
    s_hat = s / max(|s|, eps)                                 errata 7
    u     = K_B_hat^-1 (-K_A_hat v + dv_ref - K s
                        - k1 |s|^mu s_hat + nu)               eq. 4.12
    dnu/dt      = -k2 s_hat                                   eq. 4.11 (nu: errata 6)
    dK_A_hat/dt = +b_A k2 s_hat v^T                           from eq. 5.7-5.9, errata 5
    dK_B_hat/dt = +b_B k2 s_hat u^T

|s| is the Euclidean norm of the 2-vector s, not a componentwise absolute
value: the paper writes ||r|| in eq. 4.11 and 4.12 and its Lyapunov function
(5.1) has k2 ||r|| with d||r||/dt = r^T r_dot / ||r|| (eq. 5.3), which is
the gradient of the Euclidean norm; the adaptive laws 5.9 are derived from
exactly that, so a componentwise sign would not match the proof.

The adaptive laws use the torque actually applied (after the +-tau_max clip):
that is the u the plant sees, and the one the Lyapunov derivation needs.
nu and the estimates are integrated by explicit Euler over one control
period: x[k+1] = x[k] + dt f(x[k]), using this step's s_hat, v and u.

Practical options (errata 8), each a named setting; all off is the paper's
pure law:
- ``projection``: after each update, clip every entry of K_A_hat, K_B_hat to
  [K_ij - w S_i, K_ij + w S_i], K the nominal plant matrix, S_i = max_j |K_ij|
  (row scale), w = projection_width < 1. For the DDMR's K_B sign pattern
  [[+, +], [-, +]] this keeps det(K_B_hat) > 0, so K_B_hat stays invertible.
- ``freeze_on_saturation``: no estimate update on steps where a torque was clipped.
- ``boundary_layer``: s_hat = s / max(|s|, boundary_width).

The Lyapunov function of eq. 5.1 is reported as ``lyapunov``:

    V = k2 |s| + nu^T nu / 2 + tr(K~_A K~_A^T) / (2 b_A) + tr(K~_B K~_B^T) / (2 b_B),

K~ = K - K_hat with K the nominal plant of the settings (the "true" plant
when the plant matches the settings). What happens along a disturbance-free
matched-model run at dt = 0.01 s (tests/test_controller_closed_loop.py):
- with the boundary layer on, V falls by ~0.2 in the reaching phase and
  afterwards rises by at most ~1e-4 per step (4e-4 in total over 30 s): the
  rises happen inside the layer, where the adaptation uses s/phi while
  d|s|/dt uses s/|s|, so the cross terms of eq. 5.7 cancel only partly;
- with the pure law (eps only) FO-STA-AC settles into a period-2 discrete
  chattering (s flips sign every step; the fractional term's instantaneous
  gain lambda1 h^-alpha ~ 4 amplifies it), s_hat and u are anti-correlated,
  and dK_B_hat = b_B k2 s_hat u^T rectifies that into a steady drift of
  K_B_hat away from the plant: V rises (~+0.35 in 60 s), all in the K_B
  trace term. The continuous-time proof does not see this.
- the law does not identify the parameters: K~ can grow while V falls
  (the mismatch K~_B u may help s to zero, and the law trades |s| for K~).
- under sensor noise, noise in s reaches u through -K s, the same
  correlation drives K_B_hat towards singular; projection stops it.

Baselines: ``sta-ac`` (lambda1 = 0: s = e), ``smc-ac`` (s = e, the
super-twisting pair replaced by -k1 s_hat, same K, k1 and adaptive laws),
``pi`` (PI on (v, w) mapped to torques through the nominal K_B^-1).
"""
from __future__ import annotations

import math

import numpy as np

from .base import Controller
from .fractional import make_fractional
from .model import Mat2, det, inverse, matvec
from .settings import FO_STA_AC, PI, SMC_AC, STA_AC, Settings

# Sign with which the estimates move along s_hat (docs/model.md errata 5: +).
# Tests flip it (monkeypatch) to show the tracking/Lyapunov tests can fail.
_ERRATA5_SIGN = 1.0


def _mat_keys(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}_{i}{j}" for i in range(2) for j in range(2))


class AdaptiveSliding(Controller):
    """Common body of FO-STA-AC, STA-AC and SMC-AC (eq. 4.12 and the laws of 5.9)."""

    fractional = False  # s = e + lambda1 D^alpha e
    super_twisting = True  # -k1 |s|^mu s_hat + nu; else -k1 s_hat

    @classmethod
    def _inner_keys(cls) -> tuple[str, ...]:
        keys = ("s_v", "s_w")
        if cls.super_twisting:
            keys += ("nu_v", "nu_w")
        if cls.fractional:
            keys += ("De_v", "De_w")
        return keys + _mat_keys("KA_hat") + _mat_keys("KB_hat") + ("lyapunov",)

    def _configure(self) -> None:
        super()._configure()
        s = self.settings
        self._den_floor = s.boundary_width if s.boundary_layer else s.eps
        self._det_floor = 1e-12 * abs(det(self.K_B_nominal))  # below it K_B_hat counts as singular
        KA, KB = self.K_A_nominal, self.K_B_nominal
        w = s.projection_width
        self._box = []
        for K in (KA, KB):
            rows = []
            for i in range(2):
                half = w * max(abs(K[i][0]), abs(K[i][1]))
                rows.append(((K[i][0] - half, K[i][0] + half), (K[i][1] - half, K[i][1] + half)))
            self._box.append(rows)

    def _reset_inner(self) -> None:
        self.nu = (0.0, 0.0)
        self.K_A_hat: Mat2 = self.K_A_model
        self.K_B_hat: Mat2 = self.K_B_model
        self._frac = None
        if self.fractional:
            self._frac = self._make_fractional(self.settings.alpha)
        st = self._state
        for key, M in (("KA_hat", self.K_A_hat), ("KB_hat", self.K_B_hat)):
            for i in range(2):
                for j in range(2):
                    st[f"{key}_{i}{j}"] = M[i][j]

    def _make_fractional(self, alpha: float):
        s = self.settings
        opts = {"gl-soe": {"window": s.fractional_window, "horizon": s.fractional_horizon},
                "gl-full": {}, "gl-short": {"memory": s.fractional_memory},
                "oustaloup": {"omega_low": s.oustaloup_low, "omega_high": s.oustaloup_high,
                              "order": s.oustaloup_order}}[s.fractional_method]
        return make_fractional(s.fractional_method, alpha, self.dt, 2, **opts)

    def _retuned(self, old: Settings, new: Settings) -> None:
        if self.fractional and new.alpha != old.alpha:
            # GL variants keep their history (re-weighted; gl-soe refits its c_i); Oustaloup restarts at rest.
            self._frac = self._frac.rebuilt(new.alpha)

    def _project(self, M: Mat2, box) -> Mat2:
        # unrolled (no generators: a third of the law's time went to them); the same min/max per entry
        (m00, m01), (m10, m11) = M
        ((l00, h00), (l01, h01)), ((l10, h10), (l11, h11)) = box
        return ((min(max(m00, l00), h00), min(max(m01, l01), h01)),
                (min(max(m10, l10), h10), min(max(m11, l11), h11)))

    def lyapunov(self, s0: float, s1: float) -> float:
        """V of eq. 5.1 at the current state (nu and estimates before this step's update)."""
        st = self.settings
        # tr(K~ K~^T), entries in the order 00, 01, 10, 11 (unrolled: the same sums)
        (a00, a01), (a10, a11) = self.K_A_nominal
        (h00, h01), (h10, h11) = self.K_A_hat
        tA = (a00 - h00) ** 2 + (a01 - h01) ** 2 + (a10 - h10) ** 2 + (a11 - h11) ** 2
        (a00, a01), (a10, a11) = self.K_B_nominal
        (h00, h01), (h10, h11) = self.K_B_hat
        tB = (a00 - h00) ** 2 + (a01 - h01) ** 2 + (a10 - h10) ** 2 + (a11 - h11) ** 2
        V = st.k2 * math.hypot(s0, s1) + tA / (2.0 * st.b_A) + tB / (2.0 * st.b_B)
        if self.super_twisting:
            V += 0.5 * (self.nu[0] ** 2 + self.nu[1] ** 2)
        return V

    def _inner(self, v, w, v_ref, dv_ref):
        # Written out (no matvec/det/inverse/_clip/lyapunov calls, no 2-arrays for D^alpha): the
        # same floating-point expressions, in the same order, as those helpers evaluate.
        st = self.settings
        e0, e1 = v - v_ref[0], w - v_ref[1]  # eq. 4.5
        frac = self._frac
        if frac is not None:
            De0, De1 = frac.update2(e0, e1)
            lambda1 = st.lambda1
            s0, s1 = e0 + lambda1 * De0, e1 + lambda1 * De1  # eq. 4.6
        else:
            s0, s1 = e0, e1  # STA-AC / SMC-AC: lambda1 = 0
        ns = math.hypot(s0, s1)  # Euclidean |s| (see module docstring)
        den = max(ns, self._den_floor)  # errata 7
        sh0, sh1 = s0 / den, s1 / den
        nu = self.nu
        if self.super_twisting:
            sw = st.k1 * ns ** st.mu  # eq. 4.11
            u_sw0, u_sw1 = -sw * sh0 + nu[0], -sw * sh1 + nu[1]
        else:
            u_sw0, u_sw1 = -st.k1 * sh0, -st.k1 * sh1
        (ka00, ka01), (ka10, ka11) = self.K_A_hat
        a0 = -(ka00 * v + ka01 * w) + dv_ref[0] - st.K_v * s0 + u_sw0  # eq. 4.12
        a1 = -(ka10 * v + ka11 * w) + dv_ref[1] - st.K_w * s1 + u_sw1
        KB = self.K_B_hat
        (kb00, kb01), (kb10, kb11) = KB
        dKB = kb00 * kb11 - kb01 * kb10
        if not (math.isfinite(dKB) and abs(dKB) > self._det_floor):
            return None  # singular estimate (possible only without projection)
        i00, i01, i10, i11 = kb11 / dKB, -kb01 / dKB, -kb10 / dKB, kb00 / dKB  # inverse(KB)
        u0, u1 = i00 * a0 + i01 * a1, i10 * a0 + i11 * a1
        if not math.isfinite(u0 + u1):
            return None
        m = self._tau_max
        tau_L, tau_R = min(max(u0, -m), m), min(max(u1, -m), m)
        saturated = tau_L != u0 or tau_R != u1
        # V of eq. 5.1 before this step's update (lyapunov(s0, s1), its terms in its order)
        (a00, a01), (a10, a11) = self.K_A_nominal
        tA = (a00 - ka00) ** 2 + (a01 - ka01) ** 2 + (a10 - ka10) ** 2 + (a11 - ka11) ** 2
        (a00, a01), (a10, a11) = self.K_B_nominal
        tB = (a00 - kb00) ** 2 + (a01 - kb01) ** 2 + (a10 - kb10) ** 2 + (a11 - kb11) ** 2
        V = st.k2 * ns + tA / (2.0 * st.b_A) + tB / (2.0 * st.b_B)
        if self.super_twisting:
            V += 0.5 * (nu[0] ** 2 + nu[1] ** 2)

        # Explicit Euler over one period (eq. 4.11 and 5.9 with errata 5).
        dt = self.dt
        if self.super_twisting:
            self.nu = (self.nu[0] - dt * st.k2 * sh0, self.nu[1] - dt * st.k2 * sh1)
        if not (saturated and st.freeze_on_saturation):
            gA = _ERRATA5_SIGN * dt * st.b_A * st.k2
            gB = _ERRATA5_SIGN * dt * st.b_B * st.k2
            KA_hat = ((ka00 + gA * sh0 * v, ka01 + gA * sh0 * w),
                      (ka10 + gA * sh1 * v, ka11 + gA * sh1 * w))
            KB_hat = ((kb00 + gB * sh0 * tau_L, kb01 + gB * sh0 * tau_R),
                      (kb10 + gB * sh1 * tau_L, kb11 + gB * sh1 * tau_R))
            if st.projection:
                KA_hat = self._project(KA_hat, self._box[0])
                KB_hat = self._project(KB_hat, self._box[1])
            self.K_A_hat, self.K_B_hat = KA_hat, KB_hat

        # item by item, in the order the keyword updates had (no kwargs dicts, no key strings built a step)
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


class FOSTAAC(AdaptiveSliding):
    """The paper's controller: fractional sliding surface, super-twisting, adaptive K_A, K_B."""

    name = "fo-sta-ac"
    schema = FO_STA_AC
    fractional = True


class STAAC(AdaptiveSliding):
    """Integer-order STA-AC: FO-STA-AC with lambda1 = 0 (s = e)."""

    name = "sta-ac"
    schema = STA_AC


class SMCAC(AdaptiveSliding):
    """First-order sliding mode with the same adaptive law: s = e, u_sw = -k1 s_hat, no nu."""

    name = "smc-ac"
    schema = SMC_AC
    super_twisting = False


class PIVelocity(Controller):
    """Kinematic loop over a plain PI velocity loop on (v, w).

    a = Kp (v_ref - v) + Ki integral(v_ref - v) per channel, u = K_B0^-1 a with
    K_B0 = model_scale x nominal K_B; no dv_ref feed-forward and no estimate
    adaptation. The integrators advance by explicit Euler and, with
    ``anti_windup``, not on steps where a torque was clipped.
    """

    name = "pi"
    schema = PI

    @classmethod
    def _inner_keys(cls) -> tuple[str, ...]:
        return ("i_v", "i_w")

    def _configure(self) -> None:
        super()._configure()
        self._KB_inv = inverse(self.K_B_model)

    def _reset_inner(self) -> None:
        self.integral = (0.0, 0.0)

    def _inner(self, v, w, v_ref, dv_ref):
        st = self.settings
        e0, e1 = v_ref[0] - v, v_ref[1] - w
        a0 = st.kp_v * e0 + st.ki_v * self.integral[0]
        a1 = st.kp_w * e1 + st.ki_w * self.integral[1]
        u0, u1 = matvec(self._KB_inv, a0, a1)
        if not math.isfinite(u0 + u1):
            return None
        tau_L, tau_R, saturated = self._clip(u0, u1)
        if not (saturated and st.anti_windup):
            self.integral = (self.integral[0] + self.dt * e0, self.integral[1] + self.dt * e1)
        self._state.update(i_v=self.integral[0], i_w=self.integral[1], tau_L=tau_L, tau_R=tau_R,
                           saturated=float(saturated), fault=0.0)
        return (tau_L, tau_R)
