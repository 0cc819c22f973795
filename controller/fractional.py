"""Caputo fractional derivative D^alpha, 0 < alpha < 1, of a sampled vector signal.

Paper eq. 4.2 (Caputo). For 0 < alpha < 1 the Caputo derivative of e equals
the Riemann-Liouville / Grunwald-Letnikov (GL) derivative of e(t) - e(0), so
every implementation here subtracts the first sample it is fed and works on
f = e - e(0), which is zero at t = 0 and has zero history before it.

Four implementations behind one interface (``update(e) -> D^alpha e``,
``reset()``, ``rebuilt(alpha)``, ``options()``), chosen by name with
:func:`make_fractional`:

``"gl-soe"``    GL, full memory, its history compressed by a sum of
                exponentials: O(1) per step, within ~1e-7 of ``gl-full``
                (the default of every fractional controller).
``"gl-full"``   GL with full memory (the reference). O(k) work at step k.
``"gl-short"``  GL with the short-memory principle: only the last L seconds.
``"oustaloup"`` Oustaloup's recursive filter, O(1) per step.

Measured against ``gl-full`` on the same samples (tests/test_fractional.py:
decay from e0, step, ramp, sine; alpha 0.81; 100 Hz over 600 s and 1 kHz
over 120 s; after the first second), worst case over the signals, of max
|gl-full output| / of max |e|: gl-soe 4.0e-8 / 2.1e-9, gl-short (10 s)
4.6 / 5.6e-2, oustaloup 0.96 / 9.5 (a step, above its band; 1e-2 on the
sine). The figures per signal and rate are in each class's docstring and
the README.

The GL sum is

    D^alpha f(t_k) ~= h^-alpha sum_{j=0}^{k} w_j f(t_{k-j}),
    w_0 = 1,  w_j = w_{j-1} (1 - (alpha + 1) / j),

first-order accurate in h for smooth f (errors O(h); near t = 0 the error
depends on the smoothness of f there, e.g. f = t^p with p < 1 converges
as O(h^p) at fixed small t).

Sums are evaluated as ``(x * w).sum()`` (numpy's pairwise summation, one
thread), not with BLAS, so that the result depends only on the data and
never on memory alignment or thread count: replays compare bit for bit.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from .errors import SettingsError

METHODS = ("gl-soe", "gl-full", "gl-short", "oustaloup")


def _check_common(alpha: float, h: float, dim: int) -> None:
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and 0.0 < alpha < 1.0):
        raise SettingsError("alpha", alpha, "must be in (0, 1)")
    if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0.0):
        raise SettingsError("h", h, "step must be a finite number > 0")
    if not (isinstance(dim, int) and dim >= 1):
        raise SettingsError("dim", dim, "must be an integer >= 1")


def gl_weights(alpha: float, n: int) -> np.ndarray:
    """w_0..w_{n-1} of the GL sum: w_j = (-1)^j binom(alpha, j), by the stable recursion."""
    w = np.empty(n)
    w[0] = 1.0
    for j in range(1, n):
        w[j] = w[j - 1] * (1.0 - (alpha + 1.0) / j)
    return w


class FractionalDerivative(ABC):
    """D^alpha (Caputo) of a dim-vector signal sampled every h seconds."""

    method: str = ""

    def __init__(self, alpha: float, h: float, dim: int = 2):
        _check_common(alpha, h, dim)
        self.alpha = float(alpha)
        self.h = float(h)
        self.dim = int(dim)
        self._e0: np.ndarray | None = None
        self.steps = 0

    def update(self, e: np.ndarray) -> np.ndarray:
        """Feed the sample at the next time step; return D^alpha of the signal so far."""
        x = np.asarray(e, dtype=float).reshape(self.dim)
        if self._e0 is None:
            self._e0 = x.copy()  # Caputo: differentiate e - e(0)
        out = self._push(x - self._e0)
        self.steps += 1
        return out

    def update2(self, e0: float, e1: float) -> tuple[float, float]:
        """update of the 2-vector (e0, e1), as two floats: ``tuple(map(float, update(array((e0, e1)))))``,
        bit for bit (what the inner loop calls; GLSOE does it without the arrays)."""
        out = self.update(np.array((e0, e1)))
        return float(out[0]), float(out[1])

    def reset(self) -> None:
        self._e0 = None
        self.steps = 0
        self._clear()

    def rebuilt(self, alpha: float) -> "FractionalDerivative":
        """The same operator for another alpha. Base: starts afresh (history lost)."""
        return make_fractional(self.method, alpha, self.h, self.dim, **self.options())

    @abstractmethod
    def options(self) -> dict:
        """The method-specific constructor arguments."""

    @abstractmethod
    def _push(self, f: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _clear(self) -> None: ...


class GLFull(FractionalDerivative):
    """Grunwald-Letnikov with full memory: the reference. O(k) work, O(k) memory at step k."""

    method = "gl-full"

    def __init__(self, alpha: float, h: float, dim: int = 2, initial_capacity: int = 1024):
        super().__init__(alpha, h, dim)
        self._initial_capacity = max(1, int(initial_capacity))
        self._clear()

    def options(self) -> dict:
        return {"initial_capacity": self._initial_capacity}

    def _clear(self) -> None:
        self._hist = np.zeros((self.dim, self._initial_capacity))  # chronological
        self._wrev = gl_weights(self.alpha, self._initial_capacity)[::-1].copy()  # w_{cap-1} .. w_0
        self._n = 0

    def _grow(self) -> None:
        cap = 2 * self._hist.shape[1]
        hist = np.zeros((self.dim, cap))
        hist[:, : self._n] = self._hist[:, : self._n]
        self._hist = hist
        self._wrev = gl_weights(self.alpha, cap)[::-1].copy()

    def _push(self, f: np.ndarray) -> np.ndarray:
        if self._n == self._hist.shape[1]:
            self._grow()
        self._hist[:, self._n] = f
        self._n += 1
        n = self._n
        cap = self._wrev.shape[0]
        # sample i (0 = oldest) gets weight w_{n-1-i}: the last n entries of wrev
        acc = (self._hist[:, :n] * self._wrev[cap - n:]).sum(axis=1)
        return acc * self.h ** -self.alpha

    def rebuilt(self, alpha: float) -> "GLFull":
        """New alpha, same history (the GL sum is exact to re-weight)."""
        new = GLFull(alpha, self.h, self.dim, self._initial_capacity)
        new._e0 = None if self._e0 is None else self._e0.copy()
        new.steps = self.steps
        new._hist = self._hist.copy()
        new._wrev = gl_weights(new.alpha, self._hist.shape[1])[::-1].copy()
        new._n = self._n
        return new


class GLShort(FractionalDerivative):
    """Grunwald-Letnikov with the short-memory principle: the last ``memory`` seconds only.

    Keeps N = round(memory / h) past samples plus the current one: O(N) work
    and memory per step, independent of the run length.

    Error bound (short-memory principle, Podlubny 1999, sec. 7.3): if
    |f(t)| = |e(t) - e(0)| <= M for all t, the truncated sum differs from the
    full-memory GL sum by at most

        M L^-alpha / |Gamma(1 - alpha)|,   L = N h.

    For the discrete sum this holds exactly: the dropped weights w_j, j > N,
    are all negative, and since sum_{j>=0} w_j = 0 they add up in magnitude to
    sum_{j=0}^{N} w_j = prod_{j=1}^{N} (1 - alpha/j)
    = Gamma(N+1-alpha) / (Gamma(1-alpha) Gamma(N+1)) < N^-alpha / Gamma(1-alpha)
    (Gautschi's inequality); times h^-alpha M this is the bound above.

    In the controller this bound is reached, not just approached: e(0) is
    usually far from the later e (v starts at 0, v_ref does not), so
    f = e - e(0) stays near -e(0) and the truncated sum keeps
    -e(0) h^-alpha sum_{j<=N} w_j ~ -e(0) L^-alpha / Gamma(1 - alpha) for
    ever, where the full sum decays like t^-alpha. On the sliding surface
    this leaves a small constant velocity error (1.7 mm position error on
    the default circle with L = 10 s).

    Measured against gl-full (tests/test_fractional.py signals, alpha 0.81,
    L = 10 s, after the first second; max error / max |gl-full output| and
    / max |e|): 100 Hz over 600 s: decay from e0 8.6e-2 / 3.1e-2, step
    7.4e-4 / 2.4e-2, ramp 4.6 / 5.6e-2, sine 2.6e-3 / 2.8e-3; 1 kHz over
    120 s: decay 7.7e-2 / 2.8e-2, step 2.1e-3 / 2.1e-2, ramp 0.93 / 4.2e-2,
    sine 2.6e-3 / 2.8e-3. Hence not the default (gl-soe: <= 4e-8).
    """

    method = "gl-short"

    def __init__(self, alpha: float, h: float, dim: int = 2, memory: float = 10.0):
        super().__init__(alpha, h, dim)
        if not (isinstance(memory, (int, float)) and math.isfinite(memory) and memory > 0):
            raise SettingsError("fractional_memory", memory, "must be a finite number > 0 (seconds)")
        self.memory = float(memory)
        self.n_mem = max(1, int(round(self.memory / self.h)))
        self._clear()

    def options(self) -> dict:
        return {"memory": self.memory}

    def error_bound(self, M: float) -> float:
        """The bound M L^-alpha / |Gamma(1 - alpha)| with L = N h actually used."""
        return M * (self.n_mem * self.h) ** -self.alpha / abs(math.gamma(1.0 - self.alpha))

    def _clear(self) -> None:
        m = self.n_mem + 1
        # Each sample is written twice (at i and i + m) so the last m samples
        # are always one contiguous, chronological slice.
        self._buf = np.zeros((self.dim, 2 * m))
        self._wrev = gl_weights(self.alpha, m)[::-1].copy()
        self._pos = -1

    def _push(self, f: np.ndarray) -> np.ndarray:
        m = self.n_mem + 1
        self._pos = (self._pos + 1) % m
        self._buf[:, self._pos] = f
        self._buf[:, self._pos + m] = f
        window = self._buf[:, self._pos + 1: self._pos + 1 + m]  # zeros before the first sample
        acc = (window * self._wrev).sum(axis=1)
        return acc * self.h ** -self.alpha

    def rebuilt(self, alpha: float) -> "GLShort":
        new = GLShort(alpha, self.h, self.dim, self.memory)
        new._e0 = None if self._e0 is None else self._e0.copy()
        new.steps = self.steps
        new._buf = self._buf.copy()
        new._pos = self._pos
        return new


# ------------------------------------------------------------------ gl-soe

SOE_WINDOW = 64            # exact local window n0 (samples)
SOE_HORIZON = 1e8          # J_max: the fit is checked on n0 <= j <= J_max (samples)
SOE_PER_DECADE = 5         # exponentials per decade of rate
SOE_RATE_SPAN = (0.3, 50.0)  # rates s_i from SOE_RATE_SPAN[0] / J_max to SOE_RATE_SPAN[1] / n0
SOE_BEYOND = 10.0          # beyond J_max (checked up to 1e5 J_max): |fitted w_j| <= SOE_BEYOND |w_j|
SOE_TOLERANCE = 1e-6       # max |fitted w_j / w_j - 1| over [n0, J_max], checked at construction


def gl_weight(alpha: float, j: np.ndarray) -> np.ndarray:
    """w_j = Gamma(j - alpha) / (Gamma(-alpha) Gamma(j + 1)) in closed form, for large j.

    Through the Pochhammer symbol (scipy.special.poch), not lgamma differences,
    which lose ~1e-7 of relative accuracy at j ~ 1e8; agrees with the recursion
    of :func:`gl_weights` to ~4e-11 (relative) up to j = 2e5.
    """
    from scipy import special

    return special.poch(np.asarray(j, dtype=float) + 1.0, -1.0 - alpha) / math.gamma(-alpha)


def _soe_rates(window: int, horizon: int, per_decade: int) -> np.ndarray:
    lo, hi = SOE_RATE_SPAN[0] / horizon, SOE_RATE_SPAN[1] / window
    m = int(math.ceil(per_decade * math.log10(hi / lo))) + 1
    return np.logspace(math.log10(lo), math.log10(hi), m)


def _soe_grids(window: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The fit grid (every j up to 8 n0, then 1500 log-spaced j) and the check grid
    (every j up to 40 n0, then 10000 log-spaced j up to J_max)."""
    def grid(dense: int, n_log: int) -> np.ndarray:
        log = np.round(np.logspace(math.log10(window), math.log10(horizon), n_log))
        return np.unique(np.concatenate([np.arange(window, dense * window), log, [float(horizon)]]))

    return grid(8, 1500), grid(40, 10000)


_SOE_CACHE: dict[tuple[float, int, int, int], tuple[np.ndarray, np.ndarray, float]] = {}


class FitStore:
    """Where soe_fit keeps its results between processes: the caller's (this package does no I/O).

    ``load(key)`` returns (r, c, err) exactly as :func:`soe_fit` computed them for that key, or None;
    ``save(key, r, c, err)`` keeps them. Every controller start fits (the runner's scenario check
    and the controller process each build one), and the fit's first cost is mostly scipy's import
    (0.2-0.3 s), so a store the orchestration installs (hil: on disk, under the build cache) saves
    that at every start but the first.
    """

    def load(self, key: tuple[float, int, int, int]) -> tuple[np.ndarray, np.ndarray, float] | None:
        return None

    def save(self, key: tuple[float, int, int, int], r: np.ndarray, c: np.ndarray, err: float) -> None:
        pass


_FIT_STORE = FitStore()


def set_fit_store(store: FitStore) -> FitStore:
    """Install the store soe_fit reads before fitting and writes after; returns the previous one."""
    global _FIT_STORE
    previous, _FIT_STORE = _FIT_STORE, store
    return previous


def soe_fit(alpha: float, window: int = SOE_WINDOW, horizon: int = SOE_HORIZON,
            per_decade: int = SOE_PER_DECADE) -> tuple[np.ndarray, np.ndarray, float]:
    """Rates r_i and coefficients c_i with w_j ~= sum_i c_i r_i^(j - n0) for n0 <= j <= J_max.

    (The coefficients of the recursion in :class:`GLSOE` are these c_i: the
    r_i^n0 of the issue's form w_j = sum c'_i r_i^j is folded into c_i.)
    Rates r_i = exp(-s_i), s_i log-spaced, ``per_decade`` a decade, from
    0.3 / J_max to 50 / n0: they depend on (n0, J_max) only, not on alpha,
    so the recursion states of one alpha serve every alpha (``rebuilt``).
    The c_i solve a relative-error linear least-squares problem
    (scipy.linalg.lstsq, columns scaled to unit norm: the relative rows span
    16 decades) on the exact weights :func:`gl_weight` at every j from n0 to
    8 n0 and 1500 log-spaced j up to J_max. Returns (r, c, err), err the max
    relative error of the fitted weights on a denser grid (every j up to
    40 n0, 10000 log-spaced j up to J_max), or inf if beyond J_max (to 1e5
    J_max) a fitted weight exceeds SOE_BEYOND = 10 times the true one. Cached per (alpha, n0, J_max,
    per_decade) in the process and in the installed :class:`FitStore` (set_fit_store); ~20 ms the
    first time (the lstsq on one BLAS thread), plus scipy's import.
    """
    key = (float(alpha), int(window), int(horizon), int(per_decade))
    hit = _SOE_CACHE.get(key)
    if hit is None:
        hit = _FIT_STORE.load(key)
        if hit is not None:
            _SOE_CACHE[key] = hit
    if hit is not None:
        return hit
    from scipy import linalg
    from threadpoolctl import threadpool_limits

    r = np.exp(-_soe_rates(window, horizon, per_decade))
    # the rates the recursion really runs with: r is rounded (1 - 3e-9 carries a relative error
    # of ~4e-8 in its s), and r^j at j ~ 1e8 would feel it; fit and check with s = -log(r)
    s = -np.log(r)
    jf, jc = _soe_grids(window, horizon)
    wf = gl_weight(alpha, jf)
    A = np.exp(-np.outer(jf - window, s)) / wf[:, None]
    norms = np.sqrt((A * A).sum(axis=0))
    # one BLAS thread: a problem this small (~2000 x 44) costs ~15 ms on one thread and 0.1-0.7 s
    # with the BLAS's threads spinning on a busy machine (the fit runs at every controller's
    # start-up); and the coefficients then do not depend on the machine's core count
    with threadpool_limits(limits=1, user_api="blas"):
        c, *_ = linalg.lstsq(A / norms, np.ones(jf.size), cond=1e-15, lapack_driver="gelsd")
    c = c / norms
    approx = np.exp(-np.outer(jc - window, s)) @ c
    err = float(np.max(np.abs(approx / gl_weight(alpha, jc) - 1.0)))
    # beyond the horizon the fit must not grow: there |fitted w_j| <= SOE_BEYOND |w_j|, so the
    # error from samples older than J_max is at most (1 + SOE_BEYOND) x the short-memory bound
    # of a memory J_max h (a slowest rate of 0.02 / J_max instead of 0.3 / J_max gave 7e8 x
    # and a summed weight error of 1.4 beyond J_max at alpha 0.81)
    jb = np.geomspace(horizon, 1e5 * horizon, 2000)
    beyond = np.exp(-np.outer(jb - window, s)) @ c / gl_weight(alpha, jb)
    if not np.all(np.abs(beyond) <= SOE_BEYOND):
        err = max(err, float("inf"))
    out = (r, c, err)
    _SOE_CACHE[key] = out
    _FIT_STORE.save(key, r, c, err)
    return out


class GLSOE(FractionalDerivative):
    """Grunwald-Letnikov with full memory, its history compressed by a sum of exponentials.

    The same sum as :class:`GLFull`, h^-alpha sum_{j=0}^{k} w_j f_{k-j}, split
    at j = n0 (``window``, default 64 samples):

    - local part, exact: the last n0 samples with the exact weights
      w_0..w_{n0-1} (the kernel's singular part);
    - history, j >= n0: the weights are fitted by m exponentials,
      w_j ~= sum_i c_i r_i^(j - n0) (:func:`soe_fit`, relative error at most
      ``tol`` = 1e-6 for every j in [n0, J_max], checked at construction:
      measured 1e-8 .. 1e-7 over alpha in [0.02, 0.99]), so that
      H_k = sum_i c_i S_i with S_i <- r_i S_i + f_{k-n0} fed each step with
      the sample leaving the window. Given the fitted weights this is exact:
      the only approximation is the weight fit.

    With n0 = 64, J_max = 1e8 samples: m = 44 exponentials (rates from
    3e-9 to 0.78 per sample), O(n0 + m) work per step whatever k.
    The fit's rates are the rounded r_i the recursion runs with (r_i = 1 - 3e-9
    carries a relative error of ~4e-8 in its rate, which r_i^j at j ~ 1e8 feels).

    Error against gl-full: at most tol * h^-alpha * sum_{j>=n0} |w_j| * max |f|
    < tol * (n0 h)^-alpha / (alpha Gamma(1-alpha)) * max |f|, about 4e-7 max |f|
    at alpha = 0.81, h = 0.01; measured (tests/test_fractional.py, alpha 0.81,
    after 1 s; max error / max |gl-full output| and / max |e|): 100 Hz over
    600 s: decay from e0 4.8e-10 / 1.7e-10, step 1e-11 / 3.3e-10, ramp
    2.3e-8 / 2.8e-10, sine 4.5e-10 / 4.7e-10; 1 kHz over 120 s: decay
    2.6e-9 / 9.4e-10, step 2.1e-10 / 2.1e-9, ramp 4.0e-8 / 1.8e-9, sine
    8.2e-10 / 8.5e-10.
    Rounding in the recursion is of order 1e-14 relative.

    Beyond the horizon (k > J_max = 1e8 samples: 11.6 days at 100 Hz, 27.8 h
    at 1 kHz) the fitted weights no longer follow j^(-1-alpha) but decay (the
    slowest rate's e-folding is J_max / 0.3), and the constructor checks that
    there (up to 1e5 J_max) they stay within 10 x the true weights (measured:
    2.8 x at alpha 0.81, 7.3 x at 0.999): the error from samples older than
    J_max is then of the short-memory kind, at most 11 max|f| (J_max h)^-alpha
    / Gamma(1-alpha)
    (measured: the summed weight error beyond J_max is 0.3-0.5 x the true
    weights' sum there). Set ``horizon`` (samples) higher for longer runs
    (~5 more exponentials a decade).

    ``rebuilt(alpha)`` (a ground station setting ALPHA mid-run) keeps the
    window and the states S_i (the rates do not depend on alpha) and refits
    only the c_i: the result is the operator that had run with the new alpha
    from the start, as for gl-full's re-weighting (to within the fit).

    Per step: a ring buffer of the last n0 samples and the m states sit in one
    (dim, n0 + m) array; a precomputed table holds, for each ring position,
    the weights rotated to it followed by the c_i (h^-alpha folded in), so a
    step is five numpy calls (S *= r, S += leaving sample, write the new
    sample, one elementwise product, one add.reduce per channel): no BLAS, no
    threads, bit-for-bit reproducible.
    """

    method = "gl-soe"
    _e0_of: np.ndarray | None = None  # the e(0) array _e0_floats were read from (update2)
    _e0_floats: list[float] = []

    def __init__(self, alpha: float, h: float, dim: int = 2, window: int = SOE_WINDOW,
                 horizon: int | float = SOE_HORIZON, tol: float = SOE_TOLERANCE):
        super().__init__(alpha, h, dim)
        if isinstance(window, bool) or not isinstance(window, int) or not 8 <= window <= 4096:
            raise SettingsError("fractional_window", window, "must be an integer in [8, 4096] (samples)")
        if (isinstance(horizon, bool) or not isinstance(horizon, (int, float)) or not math.isfinite(horizon)
                or not 100 * window <= horizon <= 1e12):
            raise SettingsError("fractional_horizon", horizon,
                                f"must be a number of samples in [100 x window = {100 * window}, 1e12]")
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0 < tol < 0.1:
            raise SettingsError("fractional_tolerance", tol, "must be in (0, 0.1)")
        self.window, self.horizon, self.tol = int(window), int(horizon), float(tol)
        self._fit()
        self._clear()

    def options(self) -> dict:
        return {"window": self.window, "horizon": self.horizon, "tol": self.tol}

    def _fit(self) -> None:
        r, c, err = soe_fit(self.alpha, self.window, self.horizon)
        if not err <= self.tol:
            raise SettingsError("alpha", self.alpha,
                                f"gl-soe: the sum-of-exponentials fit of the GL weights misses its tolerance "
                                f"(max relative error {err:.3g} > {self.tol:g} over j in "
                                f"[{self.window}, {self.horizon}])")
        self.fit_error = err
        self.n_exp = r.size
        n0 = self.window
        scale = self.h ** -self.alpha
        w = gl_weights(self.alpha, n0)
        q = np.arange(n0)
        # row p: the weights as seen from ring position p (slot q holds f_{k-j},
        # j = (p - q) mod n0), then the c_i; h^-alpha folded in
        self._table = [np.concatenate([w[(p - q) % n0], c]) * scale for p in range(n0)]
        self._rates = r.copy()

    def _clear(self) -> None:
        n0 = self.window
        self._state = np.zeros((self.dim, n0 + self.n_exp))  # per channel: ring of f, then S_i
        self._tmp = np.empty_like(self._state)
        self._views()
        self._pos = -1

    def _views(self) -> None:
        st, n0 = self._state, self.window
        self._S = st[:, n0:]
        self._cols = [st[:, p: p + 1] for p in range(n0)]  # (dim, 1): broadcasts over the S_i
        self._slots = [st[:, p] for p in range(n0)]

    def _advance(self) -> int:
        """The ring one step on: each S_i decayed and fed the sample leaving the window; returns
        the slot the new sample goes to."""
        p = self._pos = (self._pos + 1) % self.window
        S = self._S
        S *= self._rates
        S += self._cols[p]  # f_{k-n0}, the sample leaving the window (zero before the start)
        return p

    def _weighted(self, p: int) -> np.ndarray:
        """D^alpha per channel: the ring and the S_i weighted by slot p's row of the table."""
        return np.add.reduce(np.multiply(self._state, self._table[p], out=self._tmp), 1)

    def update(self, e: np.ndarray) -> np.ndarray:
        # the base class's update and _push in one, for speed (a few numpy calls a step)
        x = np.asarray(e, dtype=float).reshape(self.dim)
        if self._e0 is None:
            self._e0 = x.copy()  # Caputo: differentiate e - e(0)
        p = self._advance()
        np.subtract(x, self._e0, out=self._slots[p])
        self.steps += 1
        return self._weighted(p)

    def update2(self, e0: float, e1: float) -> tuple[float, float]:
        """update((e0, e1)) as two floats, bit for bit, with three numpy calls fewer: the new
        sample is written into its ring slot as two float differences (the same IEEE subtraction
        as np.subtract's) and the result read with tolist (no 2-arrays built or indexed)."""
        if self.dim != 2:
            return super().update2(e0, e1)
        z = self._e0
        if z is None:
            z = self._e0 = np.array((e0, e1))  # Caputo: differentiate e - e(0)
        if z is not self._e0_of:  # its floats, once per e(0) (reset, rebuilt and update set _e0)
            self._e0_of, self._e0_floats = z, z.tolist()
        z0, z1 = self._e0_floats
        p = self._advance()
        slot = self._slots[p]
        slot[0] = e0 - z0
        slot[1] = e1 - z1
        self.steps += 1
        return self._weighted(p).tolist()

    def _push(self, f: np.ndarray) -> np.ndarray:  # the same step for an f = e - e(0) given directly
        p = self._advance()
        self._slots[p][:] = f
        return self._weighted(p)

    def rebuilt(self, alpha: float) -> "GLSOE":
        """New alpha, same window and states (alpha-independent rates): only the c_i are refitted."""
        new = GLSOE(alpha, self.h, self.dim, self.window, self.horizon, self.tol)
        new._e0 = None if self._e0 is None else self._e0.copy()
        new.steps = self.steps
        new._state = self._state.copy()
        new._tmp = np.empty_like(new._state)
        new._views()
        new._pos = self._pos
        return new


def oustaloup_sections(alpha: float, omega_low: float, omega_high: float,
                       order: int) -> tuple[float, list[tuple[float, float]]]:
    """Gain and (zero, pole) pairs of Oustaloup's approximation of s^alpha.

    Oustaloup, Levron, Mathieu, Nanot, "Frequency-band complex noninteger
    differentiator: characterization and synthesis", IEEE Trans. Circuits
    Syst. I 47(1), 2000, 25-39:

        s^alpha ~= K prod_{k=-N}^{N} (s + w'_k) / (s + w_k),   K = w_h^alpha
        w'_k = w_b (w_h/w_b)^((k + N + (1 - alpha)/2) / (2N + 1))
        w_k  = w_b (w_h/w_b)^((k + N + (1 + alpha)/2) / (2N + 1))
    """
    n = 2 * order + 1
    ratio = omega_high / omega_low
    sections = []
    for k in range(-order, order + 1):
        zero = omega_low * ratio ** ((k + order + 0.5 * (1.0 - alpha)) / n)
        pole = omega_low * ratio ** ((k + order + 0.5 * (1.0 + alpha)) / n)
        sections.append((zero, pole))
    return omega_high ** alpha, sections


class Oustaloup(FractionalDerivative):
    """Oustaloup's recursive approximation of s^alpha, O(1) per step.

    The continuous filter (:func:`oustaloup_sections`) is discretised section
    by section with the bilinear (Tustin) transform, s = (2/h)(1 - z^-1)/(1 + z^-1),
    and run as a cascade of 2N+1 first-order sections in transposed direct
    form II. A cascade, not one companion-form state space: the expanded
    polynomial of a wide band (10^5) and order 11+ overflows/loses all digits.

    Defaults: band [1e-3, 1e2] rad/s, N = 5 (11 sections). The band's upper
    edge must stay below the Nyquist frequency pi/h. Accuracy: a few percent
    in magnitude inside the band; a signal's D^alpha is well approximated at
    times between about 1/w_h and 1/w_b after it starts. Caputo handling as
    for GL: the filter starts at rest and is fed e - e(0).

    Measured against gl-full (tests/test_fractional.py signals, alpha 0.81,
    defaults, after the first second; max error / max |gl-full output| and
    / max |e|): 100 Hz over 600 s: decay from e0 7.8e-3 / 2.8e-3, step
    0.28 / 8.9 (the step's first samples, above the band), ramp 0.39 /
    4.8e-3, sine 5.7e-3 / 6.0e-3; 1 kHz over 120 s: decay 5.9e-3 / 2.1e-3,
    step 0.96 / 9.5, ramp 8.0e-2 / 3.6e-3, sine 1.0e-2 / 1.1e-2.
    """

    method = "oustaloup"

    def __init__(self, alpha: float, h: float, dim: int = 2, omega_low: float = 1e-3,
                 omega_high: float = 1e2, order: int = 5):
        super().__init__(alpha, h, dim)
        for key, val in (("oustaloup_low", omega_low), ("oustaloup_high", omega_high)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise SettingsError(key, val, "must be a finite number > 0 (rad/s)")
        if not omega_low < omega_high:
            raise SettingsError("oustaloup_low", omega_low, f"must be below oustaloup_high = {omega_high}")
        if not omega_high < math.pi / h:
            raise SettingsError("oustaloup_high", omega_high,
                                f"must be below the Nyquist frequency pi/h = {math.pi / h:.6g} rad/s")
        if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= 50:
            raise SettingsError("oustaloup_order", order, "must be an integer in [1, 50]")
        self.omega_low, self.omega_high, self.order = float(omega_low), float(omega_high), order
        gain, secs = oustaloup_sections(self.alpha, self.omega_low, self.omega_high, order)
        c = 2.0 / self.h
        self.gain = gain
        # y_k = b0 x_k + b1 x_{k-1} - a1 y_{k-1}
        self.coeffs = [((c + z) / (c + p), (z - c) / (c + p), (p - c) / (c + p)) for z, p in secs]
        self._clear()

    def options(self) -> dict:
        return {"omega_low": self.omega_low, "omega_high": self.omega_high, "order": self.order}

    def _clear(self) -> None:
        self._state = [[0.0] * len(self.coeffs) for _ in range(self.dim)]

    def _push(self, f: np.ndarray) -> np.ndarray:
        out = np.empty(self.dim)
        coeffs = self.coeffs
        for i in range(self.dim):
            st = self._state[i]
            x = self.gain * float(f[i])
            for j, (b0, b1, a1) in enumerate(coeffs):
                y = b0 * x + st[j]
                st[j] = b1 * x - a1 * y
                x = y
            out[i] = x
        return out


_CLASSES = {"gl-soe": GLSOE, "gl-full": GLFull, "gl-short": GLShort, "oustaloup": Oustaloup}


def operator_summary(settings, h: float) -> str:
    """One line naming the D^alpha operator a controller's settings select (for a run's metadata,
    metrics and reports): e.g. "gl-soe (exact window 64 samples, 44 exponentials, ...)";
    "none" for a controller without a fractional term. Pure: builds nothing."""
    get = settings.get if hasattr(settings, "get") else (lambda k, d=None: getattr(settings, k, d))
    method = get("fractional_method")
    if method is None:
        return "none"
    if method == "gl-soe":
        window, horizon = int(get("fractional_window", SOE_WINDOW)), int(get("fractional_horizon", SOE_HORIZON))
        m = _soe_rates(window, horizon, SOE_PER_DECADE).size
        return (f"gl-soe (exact window {window} samples, {m} exponentials, weight fit checked to "
                f"{SOE_TOLERANCE:g} over {horizon:.3g} samples = {horizon * h:.3g} s)")
    if method == "gl-short":
        return f"gl-short (memory {get('fractional_memory'):g} s)"
    if method == "oustaloup":
        return (f"oustaloup (band {get('oustaloup_low'):g}-{get('oustaloup_high'):g} rad/s, "
                f"order {get('oustaloup_order')})")
    return str(method)


def make_fractional(method: str, alpha: float, h: float, dim: int = 2, **options) -> FractionalDerivative:
    """The implementation named ``method`` (one of METHODS), with its own options:
    gl-full: initial_capacity; gl-short: memory (s); oustaloup: omega_low,
    omega_high (rad/s), order; gl-soe: window, horizon (samples), tol."""
    try:
        cls = _CLASSES[method]
    except (KeyError, TypeError):
        raise SettingsError("fractional_method", method, f"must be one of {', '.join(METHODS)}") from None
    try:
        return cls(alpha, h, dim, **options)
    except TypeError as exc:  # an option this method does not take
        raise SettingsError("fractional_method", method, f"bad options {sorted(options)}: {exc}") from None
