"""Controller costs: fractional operators (cost per step, error vs full-memory GL),
the per-step cost of gl-soe (the default), gl-full and gl-short at step ~100 and at
step ~100 000 of a run, and one step of each controller. Figures are us per call
on this machine."""
from __future__ import annotations

import math
import time

import numpy as np

from controller import make_controller, make_trajectory
from controller.fractional import make_fractional

DT = 0.01
N_STEPS = 10000


def _signal(n: int) -> np.ndarray:
    t = np.arange(n) * DT
    # a velocity-error-like signal: initial offset, decaying oscillation, slow sine
    return np.stack([-0.5 * np.exp(-t) + 0.02 * np.sin(0.15 * t),
                     -2.0 * np.exp(-2 * t) * np.cos(3 * t) + 0.01 * np.sin(1.1 * t)], axis=1)


def _fractional_figures() -> list[dict]:
    sig = _signal(N_STEPS)
    out: dict[str, np.ndarray] = {}
    figs = []
    configs = [("gl-full", {}), ("gl-soe", {}), ("gl-short", {"memory": 10.0}), ("gl-short", {"memory": 2.0}),
               ("oustaloup", {})]
    for method, opts in configs:
        label = method + (f"-{opts['memory']:g}s" if "memory" in opts else "")
        op = make_fractional(method, 0.81, DT, 2, **opts)
        t0 = time.perf_counter()
        res = np.array([op.update(row) for row in sig])
        cost = (time.perf_counter() - t0) / N_STEPS * 1e6
        out[label] = res
        figs.append({"name": f"controller.fractional.{label}.step_us", "value": cost, "unit": "us",
                     "what": f"mean cost of one update() over {N_STEPS} steps (alpha 0.81, dt 0.01, 2-vector)",
                     "baseline": "controller.fractional.gl-full.step_us"})
    ref = out["gl-full"]
    scale = float(np.max(np.abs(ref)))
    for label, res in out.items():
        if label == "gl-full":
            continue
        figs.append({"name": f"controller.fractional.{label}.max_err", "value": float(np.max(np.abs(res - ref))),
                     "unit": "1/s^alpha", "what": f"max |D^alpha - full-memory GL| over {N_STEPS} steps "
                                                 f"(peak |D^alpha| = {scale:.3g})"})
        figs.append({"name": f"controller.fractional.{label}.max_err_after_1s",
                     "value": float(np.max(np.abs(res[100:] - ref[100:]))), "unit": "1/s^alpha",
                     "what": "same, from t = 1 s on (Oustaloup's band starts below 100 rad/s)"})
    return figs


def _timed_steps(op, sig: np.ndarray) -> float:
    """Mean us per update() over the rows of sig (best of 3 passes of the same length: the
    machine is shared; each pass continues the run, so the step index moves on by len(sig))."""
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for row in sig:
            op.update(row)
        best = min(best, (time.perf_counter() - t0) / len(sig) * 1e6)
    return best


def _step_cost_figures(late: int = 100_000, n_timed: int = 300) -> list[dict]:
    """gl-soe, gl-full and gl-short (10 s) at step ~100 and at step ~late, in one run.

    gl-soe and gl-short are stepped through the first ``late`` steps for real; gl-full's history
    is filled directly (stepping it there costs O(late^2)), which leaves its state exactly as
    stepping would."""
    from controller.fractional import GLFull

    sig = _signal(late + 4 * n_timed)
    figs = []
    for method, opts in (("gl-soe", {}), ("gl-full", {}), ("gl-short", {"memory": 10.0})):
        label = method + (f"-{opts['memory']:g}s" if "memory" in opts else "")
        op = make_fractional(method, 0.81, DT, 2, **opts)
        for row in sig[:100]:
            op.update(row)
        early = _timed_steps(op, sig[100: 100 + n_timed])
        op.reset()
        if isinstance(op, GLFull):
            op.update(sig[0])
            cap = 1 << (late + 4 * n_timed).bit_length()
            op._hist = np.zeros((2, cap))
            op._hist[:, :late] = (sig[:late] - sig[0]).T
            from controller.fractional import gl_weights

            op._wrev = gl_weights(op.alpha, cap)[::-1].copy()
            op._n, op.steps = late, late
        else:
            for row in sig[:late]:
                op.update(row)
        at_late = _timed_steps(op, sig[late: late + n_timed])
        for where, value in (("100", early), (str(late), at_late)):
            figs.append({"name": f"controller.fractional.{label}.step_us_at_{where}", "value": value, "unit": "us",
                         "what": f"us per update() at step ~{where} of a run (alpha 0.81, dt 0.01, 2-vector; "
                                 f"best of 3 x {n_timed} steps)",
                         "baseline": f"controller.fractional.gl-full.step_us_at_{where}"})
    return figs


def _controller_figures() -> list[dict]:
    figs = []
    traj = make_trajectory("circle", {})
    for name in ("fo-sta-ac", "sta-ac", "smc-ac", "pi"):
        c = make_controller(name, {}, traj, DT)
        n = 3000
        poses = [(2.1 * math.cos(0.15 * k * DT), 2.1 * math.sin(0.15 * k * DT), 0.15 * k * DT + math.pi / 2)
                 for k in range(n)]
        t0 = time.perf_counter()
        for k in range(n):
            c.step(k * DT, poses[k], (0.3, 0.15))
        cost = (time.perf_counter() - t0) / n * 1e6
        figs.append({"name": f"controller.step.{name}_us", "value": cost, "unit": "us",
                     "what": f"mean cost of one Controller.step() over {n} steps, default settings",
                     "baseline": "controller.step.pi_us"})
    return figs


def run() -> list[dict]:
    return _fractional_figures() + _step_cost_figures() + _controller_figures()


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:45s} {f['value']:10.4g} {f['unit']}")
