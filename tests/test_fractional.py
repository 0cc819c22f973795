"""Caputo D^alpha implementations against exact values and against each other.

Exact: D^alpha t^p = Gamma(p+1) / Gamma(p+1-alpha) t^(p-alpha) (Caputo, p > 0;
for these signals e(0) = 0 so Caputo = GL). Tolerances:
- GL (full and short memory) is O(h): at h = 1e-3 the measured relative error
  for t >= 0.5 s is below 1e-3 for all cases here; asserted < 3e-3. The order
  is checked directly: halving h halves the error (ratio 1.9..2.1).
- Oustaloup: approximates s^alpha inside its band only; with the defaults
  (band [1e-3, 1e2] rad/s, N = 5, h = 0.01) the measured relative error on
  t in [1, 10] s is below 1.2 %; asserted < 3 %.
- gl-soe (the default): the same GL sum as gl-full with the history's weights
  fitted by exponentials to a relative 1e-6 (measured <= 1e-7): against the
  exact values it has gl-full's O(h) error; against gl-full, on the four
  long-run signals (decay from e0, step, ramp, sine) at 100 Hz over 600 s and
  1 kHz over 120 s, at most 4e-8 of max |gl-full output| and 2.1e-9 of max |e|
  (asserted: 1e-4, the goal of issue 12). gl-short with a 10 s memory misses
  that bound by ~3 orders of magnitude on the decay from e0 (pinned below).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.errors import SettingsError
from controller.fractional import (
    GLSOE,
    SOE_TOLERANCE,
    GLFull,
    GLShort,
    Oustaloup,
    gl_weight,
    gl_weights,
    make_fractional,
    soe_fit,
)


def run(op, signal: np.ndarray) -> np.ndarray:
    """Feed rows of signal (n, dim); return D^alpha rows."""
    return np.array([op.update(row) for row in signal])


def exact_power(alpha: float, p: float, t: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return math.gamma(p + 1) / math.gamma(p + 1 - alpha) * t ** (p - alpha)


CASES = [(a, p) for a in (0.3, 0.5, 0.81) for p in (0.5, 1.0, 2.0)]


@pytest.mark.parametrize("method,opts", [("gl-full", {}), ("gl-short", {"memory": 100.0}), ("gl-soe", {})])
@pytest.mark.parametrize("alpha,p", CASES)
def test_gl_matches_exact_power(method, opts, alpha, p):
    h = 1e-3
    t = np.arange(2001) * h
    out = run(make_fractional(method, alpha, h, 1, **opts), (t ** p)[:, None])[:, 0]
    ex = exact_power(alpha, p, t)
    sel = t >= 0.5
    assert np.max(np.abs(out[sel] - ex[sel]) / ex[sel]) < 3e-3


@pytest.mark.parametrize("alpha", [0.3, 0.81])
def test_gl_is_first_order_in_h(alpha):
    errs = []
    for h in (0.02, 0.01, 0.005):
        n = int(round(1.0 / h))
        t = np.arange(n + 1) * h
        out = run(GLFull(alpha, h, 1), (t ** 2)[:, None])[-1, 0]
        errs.append(abs(out - exact_power(alpha, 2.0, np.array([1.0]))[0]))
    for coarse, fine in zip(errs, errs[1:]):
        assert 1.9 < coarse / fine < 2.1


@pytest.mark.parametrize("alpha,p", CASES)
def test_oustaloup_defaults_match_exact_power_inside_band(alpha, p):
    h = 0.01
    t = np.arange(1001) * h
    out = run(Oustaloup(alpha, h, 1), (t ** p)[:, None])[:, 0]
    ex = exact_power(alpha, p, t)
    sel = t >= 1.0
    assert np.max(np.abs(out[sel] - ex[sel]) / ex[sel]) < 0.03


def test_vector_channels_are_independent_and_caputo_subtracts_e0():
    """2-vector: channel 0 is t, channel 1 is 3 + t (same derivative: Caputo drops the constant)."""
    h, alpha = 0.01, 0.5
    t = np.arange(301) * h
    for method in ("gl-soe", "gl-full", "gl-short", "oustaloup"):
        out = run(make_fractional(method, alpha, h, 2), np.stack([t, 3.0 + t], axis=1))
        np.testing.assert_allclose(out[:, 0], out[:, 1], rtol=0, atol=1e-11)  # (3+t)-3 rounds
        assert out[0, 0] == 0.0  # D^alpha at t = 0 of e - e(0) is 0
        np.testing.assert_allclose(out[-1, 0], exact_power(alpha, 1.0, t[-1:])[0], rtol=0.02)


@pytest.mark.parametrize("alpha", [0.3, 0.81])
def test_implementations_agree_on_a_sine(alpha):
    h = 0.01
    t = np.arange(3001) * h
    sig = np.stack([np.sin(1.3 * t), np.cos(0.7 * t)], axis=1)
    ref = run(GLFull(alpha, h), sig)
    short = run(GLShort(alpha, h, memory=10.0), sig)
    ous = run(Oustaloup(alpha, h), sig)
    scale = np.max(np.abs(ref))
    sel = t >= 1.0
    # Measured: short memory 0.9 % (alpha 0.81) .. 4.6 % (alpha 0.3) of the
    # peak, Oustaloup 0.6 % .. 1.7 %; both well inside 8 %.
    assert np.max(np.abs(short[sel] - ref[sel])) < 0.08 * scale
    assert np.max(np.abs(ous[sel] - ref[sel])) < 0.08 * scale
    # and the short-memory difference is inside its theoretical bound
    M = np.max(np.abs(sig - sig[0]))
    assert np.max(np.abs(short - ref)) <= GLShort(alpha, h, memory=10.0).error_bound(M)


@pytest.mark.parametrize("alpha", [0.3, 0.81])
def test_implementations_agree_on_a_step(alpha):
    """Unit step at t = 1 s (e(0) = 0): exact D^alpha = (t - 1)^-alpha / Gamma(1 - alpha)."""
    h = 0.01
    t = np.arange(2001) * h
    sig = (t >= 1.0).astype(float)[:, None]
    ref = run(GLFull(alpha, h, 1), sig)[:, 0]
    ous = run(Oustaloup(alpha, h, 1), sig)[:, 0]
    short = run(GLShort(alpha, h, 1, memory=5.0), sig)[:, 0]
    sel = (t >= 2.0) & (t <= 10.0)
    ex = (t[sel] - 1.0) ** -alpha / math.gamma(1 - alpha)
    np.testing.assert_allclose(ref[sel], ex, rtol=0.01)
    # Oustaloup: 5 % up to 10 s after the step (later, 1/t nears the band's low edge)
    np.testing.assert_allclose(ous[sel], ex, rtol=0.05)
    # short memory: identical to full memory while the step is inside the window
    short_op = GLShort(alpha, h, 1, memory=5.0)
    inside = (t >= 2.0) & (t < 6.0)
    np.testing.assert_allclose(short[inside], ref[inside], rtol=1e-9, atol=1e-12)
    # once the window lies wholly after the step, it sums all N+1 weights exactly
    after = t >= 6.5
    tail = h ** -alpha * gl_weights(alpha, short_op.n_mem + 1).sum()
    np.testing.assert_allclose(short[after], tail, rtol=1e-12)
    assert np.all(np.abs(short[after] - ref[after]) <= short_op.error_bound(1.0))


@pytest.mark.parametrize("alpha,memory", [(0.3, 1.0), (0.81, 1.0), (0.5, 3.0)])
def test_short_memory_error_within_bound_on_bounded_signal(alpha, memory):
    h = 0.01
    t = np.arange(4001) * h
    rng = np.random.default_rng(7)
    sig = np.stack([np.sign(np.sin(0.9 * t)) * 0.5 + 0.3 * np.sin(5 * t),
                    rng.uniform(-1, 1, t.size)], axis=1)
    ref = run(GLFull(alpha, h), sig)
    short_op = GLShort(alpha, h, memory=memory)
    short = run(short_op, sig)
    M = np.max(np.abs(sig - sig[0]), axis=0)
    err = np.max(np.abs(short - ref), axis=0)
    for ch in range(2):
        assert err[ch] <= short_op.error_bound(M[ch])


def test_weights_and_bound_formula():
    w = gl_weights(0.81, 2001)
    exact = math.exp(math.lgamma(2001 - 0.81) - math.lgamma(1 - 0.81) - math.lgamma(2001))
    assert abs(w.sum() - exact) < 1e-12 * 2001
    assert exact < 2000 ** -0.81 / math.gamma(1 - 0.81)  # Gautschi: the bound holds
    assert w[0] == 1.0 and np.all(w[1:] < 0)  # all negative: the tail bound is exact


def test_reset_and_rebuilt():
    h = 0.01
    sig = np.stack([np.sin(np.arange(500) * h), np.arange(500) * h], axis=1)
    for method in ("gl-soe", "gl-full", "gl-short", "oustaloup"):
        op = make_fractional(method, 0.6, h)
        a = run(op, sig)
        op.reset()
        b = run(op, sig)
        np.testing.assert_array_equal(a, b)
    # GL rebuilt keeps the history: same as having used the new alpha from the start
    op = GLShort(0.6, h, memory=2.0)
    run(op, sig[:300])
    new = op.rebuilt(0.4)
    tail = run(new, sig[300:])
    direct = run(GLShort(0.4, h, memory=2.0), sig)[300:]
    np.testing.assert_allclose(tail, direct, rtol=0, atol=1e-12)
    op = GLFull(0.6, h, initial_capacity=16)
    run(op, sig[:300])
    tail = run(op.rebuilt(0.4), sig[300:])
    np.testing.assert_allclose(tail, run(GLFull(0.4, h), sig)[300:], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kwargs,key", [
    ({"method": "gl-full", "alpha": 1.0}, "alpha"),
    ({"method": "gl-full", "alpha": 0.0}, "alpha"),
    ({"method": "gl-full", "alpha": float("nan")}, "alpha"),
    ({"method": "gl-full", "h": -0.01}, "h"),
    ({"method": "gl-short", "memory": 0.0}, "fractional_memory"),
    ({"method": "oustaloup", "omega_high": 400.0}, "oustaloup_high"),  # above pi/h = 314
    ({"method": "oustaloup", "omega_low": 10.0, "omega_high": 1.0}, "oustaloup_low"),
    ({"method": "oustaloup", "order": 0}, "oustaloup_order"),
    ({"method": "fancy"}, "fractional_method"),
    ({"method": "gl-soe", "window": 4}, "fractional_window"),
    ({"method": "gl-soe", "window": 64.0}, "fractional_window"),
    ({"method": "gl-soe", "horizon": 1000}, "fractional_horizon"),
    ({"method": "gl-soe", "horizon": float("inf")}, "fractional_horizon"),
    ({"method": "gl-soe", "tol": 0.0}, "fractional_tolerance"),
    ({"method": "gl-soe", "tol": 1e-13}, "alpha"),  # the fit cannot reach it: the constructor says so
])
def test_bad_arguments_name_the_setting(kwargs, key):
    kw = dict(kwargs)
    method = kw.pop("method")
    alpha = kw.pop("alpha", 0.5)
    h = kw.pop("h", 0.01)
    with pytest.raises(SettingsError) as ei:
        make_fractional(method, alpha, h, 2, **kw)
    assert ei.value.key == key
    assert key in str(ei.value)


# ------------------------------------------------------------------ gl-soe (the default)

def gl_full_reference(alpha: float, h: float, e: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Full-memory GL of e - e(0) at the sample indices ``at``, by direct sums in float64
    (pairwise summation; exact to ~1e-15 relative), without stepping GLFull (O(N^2))."""
    f = e - e[0]
    w = gl_weights(alpha, f.shape[0])
    return np.array([(f[k::-1] * w[: k + 1, None]).sum(axis=0) for k in at]) * h ** -alpha


def caputo_decay(alpha: float, e0: float, tau: float, t: np.ndarray) -> np.ndarray:
    """D^alpha (Caputo) of e0 exp(-t/tau): -e0/(tau Gamma(1-alpha)) e^(-t/tau) int_0^t e^(u/tau) u^-alpha du
    = -e0 t^(1-alpha) / (tau Gamma(2-alpha)) M(1, 2-alpha, -t/tau): the lower incomplete gamma function
    at a negative argument, gamma(1-alpha, -t/tau), which scipy's gammainc does not take, written
    through Kummer's function M (gamma(a, x) = x^a / a M(a, a+1, -x), then Kummer's transformation)."""
    from scipy.special import hyp1f1

    return -e0 * t ** (1 - alpha) / (tau * math.gamma(2 - alpha)) * hyp1f1(1.0, 2.0 - alpha, -t / tau)


def caputo_growth(alpha: float, e0: float, lam: float, t: np.ndarray) -> np.ndarray:
    """D^alpha (Caputo) of e0 exp(lam t), lam > 0: e0 lam^alpha e^(lam t) P(1-alpha, lam t),
    P the regularised lower incomplete gamma function (scipy.special.gammainc)."""
    from scipy.special import gammainc

    return e0 * lam ** alpha * np.exp(lam * t) * gammainc(1.0 - alpha, lam * t)


def test_closed_forms_match_quadrature():
    from scipy.integrate import quad

    alpha, e0 = 0.81, -0.5
    for t in (0.5, 5.0, 60.0):
        tau = 2.0
        v, _ = quad(lambda s: -e0 / tau * math.exp(-s / tau), 0, t, weight="alg", wvar=(0, -alpha), limit=200)
        assert caputo_decay(alpha, e0, tau, np.array([t]))[0] == pytest.approx(v / math.gamma(1 - alpha), rel=1e-10)
    for t in (0.5, 3.0):
        lam = 0.5
        v, _ = quad(lambda s: e0 * lam * math.exp(lam * s), 0, t, weight="alg", wvar=(0, -alpha), limit=200)
        assert caputo_growth(alpha, e0, lam, np.array([t]))[0] == pytest.approx(v / math.gamma(1 - alpha), rel=1e-10)


@pytest.mark.parametrize("alpha", [0.02, 0.3, 0.5, 0.81, 0.95, 0.99])
def test_soe_weight_fit_meets_its_tolerance_everywhere(alpha):
    """The fitted weights against the exact ones at every j from n0 to 50 n0 and on a log grid
    (not the fit's own grid) up to J_max. Measured: 7.7e-9 (alpha 0.02) .. 9.7e-8 (0.99).
    Beyond J_max they stay within 10 x the true weights (measured <= 6.3 x) and the summed error
    there stays below twice the true weights' sum (the short-memory bound of a memory J_max h)."""
    op = GLSOE(alpha, 0.01, 1)
    r, c, err = soe_fit(alpha, op.window, op.horizon)
    assert err <= SOE_TOLERANCE and op.fit_error == err
    j = np.unique(np.concatenate([np.arange(op.window, 50 * op.window),
                                  np.round(np.logspace(math.log10(op.window), math.log10(op.horizon), 7777))]))
    fitted = np.exp(np.outer(j - op.window, np.log(r))) @ c
    assert np.max(np.abs(fitted / gl_weight(alpha, j) - 1)) <= SOE_TOLERANCE
    jb = np.geomspace(op.horizon, 1e4 * op.horizon, 5001)
    fb, wb = np.exp(np.outer(jb - op.window, np.log(r))) @ c, gl_weight(alpha, jb)
    assert np.max(np.abs(fb / wb)) <= 10.0
    dj = np.gradient(jb)
    assert np.sum(np.abs(fb - wb) * dj) <= 2.0 * np.sum(np.abs(wb) * dj)
    # the closed-form weights are the recursion's
    n = 20000
    np.testing.assert_allclose(gl_weight(alpha, np.arange(1, n)), gl_weights(alpha, n)[1:], rtol=1e-10)


def test_soe_matches_exact_caputo_of_signals_that_start_away_from_zero():
    """e0 + c t^p and e0 exp(-t/tau), e(0) != 0, at h = 1e-3 over 3 s: GL is O(h), so the
    relative error for t >= 0.5 s is that of gl-full (measured < 1e-3); asserted < 3e-3."""
    h = 1e-3
    t = np.arange(3001) * h
    sel = t >= 0.5
    for alpha in (0.3, 0.81):
        sig = np.stack([-0.5 + 0.7 * t ** 0.5, 0.4 - 1.3 * t, 2.0 + 0.25 * t ** 2,
                        -0.5 * np.exp(-t / 0.8), -0.5 * np.exp(0.5 * t)], axis=1)
        exact = np.stack([0.7 * exact_power(alpha, 0.5, t), -1.3 * exact_power(alpha, 1.0, t),
                          0.25 * exact_power(alpha, 2.0, t), caputo_decay(alpha, -0.5, 0.8, t),
                          caputo_growth(alpha, -0.5, 0.5, t)], axis=1)
        out = run(GLSOE(alpha, h, 5), sig)
        rel = np.max(np.abs(out[sel] - exact[sel]) / np.abs(exact[sel]), axis=0)
        assert np.all(rel < 3e-3), rel


def long_run_signals(t: np.ndarray) -> np.ndarray:
    """The four test signals, each starting away from zero: decay from e0, a step, a ramp, a sine."""
    return np.stack([-0.5 * np.exp(-t / 2.0),                 # decay from e0 = -0.5, tau = 2 s
                     0.3 + 1.0 * (t >= 5.0),                   # step of 1 at 5 s from 0.3
                     -0.5 + t / t[-1],                         # ramp from -0.5 to 0.5
                     0.2 + np.sin(1.3 * t)], axis=1)           # sine around 0.2
LONG_SIGNALS = ("decay", "step", "ramp", "sine")


def _eval_points(n: int, h: float) -> np.ndarray:
    """Sample indices from t = 1 s on: every step of the first 2000 after 1 s, then 3000 log-spaced."""
    k1 = int(round(1.0 / h))
    return np.unique(np.concatenate([np.arange(k1, min(n, k1 + 2000)),
                                     np.round(np.geomspace(k1, n - 1, 3000)).astype(int)]))


def operator_errors(op, h: float, n: int, alpha: float) -> dict[str, tuple[float, float]]:
    """Per signal: (max error / max |gl-full output|, max error / max |e|), both after 1 s."""
    t = np.arange(n) * h
    sig = long_run_signals(t)
    at = _eval_points(n, h)
    ref = gl_full_reference(alpha, h, sig, at)
    out = np.array([op.update(row) for row in sig])[at]
    err = np.max(np.abs(out - ref), axis=0)
    return {name: (err[i] / np.max(np.abs(ref[:, i])), err[i] / np.max(np.abs(sig[:, i])))
            for i, name in enumerate(LONG_SIGNALS)}


@pytest.mark.parametrize("h,duration", [(0.01, 600.0), (0.001, 120.0)])
def test_soe_matches_full_memory_over_long_runs(h, duration):
    """gl-soe against full-memory GL on the same samples, after the first second, at 100 Hz over
    600 s and 1 kHz over 120 s. Scale: max |gl-full output| after 1 s, and max |e|. Measured
    (alpha 0.81; of max |output| / of max |e|): 100 Hz decay 4.8e-10 / 1.7e-10, step 1e-11 / 3.3e-10,
    ramp 2.3e-8 / 2.8e-10, sine 4.5e-10 / 4.7e-10; 1 kHz decay 2.6e-9 / 9.4e-10, step 2.1e-10 /
    2.1e-9, ramp 4.0e-8 / 1.8e-9, sine 8.2e-10 / 8.5e-10. The goal of issue 12, 1e-4, is asserted."""
    alpha = 0.81
    n = int(round(duration / h)) + 1
    errs = operator_errors(GLSOE(alpha, h, 4), h, n, alpha)
    for name, (rel_out, rel_e) in errs.items():
        assert rel_out <= 1e-4 and rel_e <= 1e-4, (name, rel_out, rel_e)


def test_gl_short_10s_fails_the_bound_on_a_decay_from_e0():
    """Why gl-short is not the default: on e0 exp(-t/tau) its 10 s window keeps
    -e0 h^-alpha sum_{j<=N} w_j ~ -e0 L^-alpha / Gamma(1-alpha) once the start has left it, where
    the full sum decays like t^-alpha. Measured at 100 Hz over 600 s (alpha 0.81): 8.6e-2 of
    max |gl-full output| after 1 s, 3.1e-2 of |e0|: far outside 1e-4 (and the 1e-3 floor)."""
    alpha, h, n = 0.81, 0.01, 60001
    errs = operator_errors(GLShort(alpha, h, 4, memory=10.0), h, n, alpha)
    rel_out, rel_e = errs["decay"]
    assert rel_out > 1e-2 and rel_e > 1e-2
    # and it is the bias the docstring names: at the end of the run the window sees f ~ e - e0
    # nearly constant, so gl-short gives (e - e0) h^-alpha sum_{j<=N} w_j ~ -e0 L^-alpha / Gamma(1-alpha)
    t = np.arange(n) * h
    e = -0.5 * np.exp(-t / 2.0)
    short = run(GLShort(alpha, h, 1, memory=10.0), e[:, None])[-1, 0]
    assert short == pytest.approx((e[-1] - e[0]) * h ** -alpha * gl_weights(alpha, 1001).sum(), rel=1e-9)
    full_end = gl_full_reference(alpha, h, e[:, None], np.array([n - 1]))[0, 0]
    assert abs(full_end) < 0.1 * abs(short)  # the full sum has decayed; the truncated one has not


def test_soe_is_deterministic_and_reset_repeats_it():
    h = 0.01
    t = np.arange(3000) * h
    sig = long_run_signals(t)[:, :2]
    a = run(GLSOE(0.81, h), sig)
    b = run(GLSOE(0.81, h), sig)
    np.testing.assert_array_equal(a, b)  # bit for bit
    op = GLSOE(0.81, h)
    run(op, sig[:777])
    op.reset()
    np.testing.assert_array_equal(run(op, sig), a)


def test_soe_rebuilt_keeps_history_and_refits():
    """rebuilt(alpha) keeps the window and the exponential states (their rates do not depend on
    alpha): the continuation equals an operator run with the new alpha from the start, to within
    the fit, and equals gl-full re-weighted."""
    h = 0.01
    t = np.arange(3000) * h
    sig = long_run_signals(t)[:, :2]
    op = GLSOE(0.81, h)
    run(op, sig[:1500])
    new = op.rebuilt(0.5)
    assert new.alpha == 0.5 and new.options() == op.options() and new.steps == 1500
    tail = run(new, sig[1500:])
    direct = run(GLSOE(0.5, h), sig)[1500:]
    scale = np.max(np.abs(direct))
    assert np.max(np.abs(tail - direct)) <= 1e-9 * scale
    ref = gl_full_reference(0.5, h, sig, np.arange(1500, 3000))
    assert np.max(np.abs(tail - ref)) <= 1e-7 * scale
