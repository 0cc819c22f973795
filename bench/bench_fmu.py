"""Cost of stepping the plant FMU from Python, and of building it.

Figures (one run, one machine; compare ratios):
- fmu.step_us.h10ms / .h1ms: one Plant.step through ctypes (setReal + doStep +
  getReal and the PlantOutputs), baseline: doStep alone at the same h.
- fmu.native_step_us.h10ms / .h1ms: the same step as one C call (plant_fmu/fmi_native.py),
  baseline: the ctypes Plant.step (absent without a C compiler or with DDMR_HIL_NATIVE=off).
- fmu.dostep_us.h10ms / .h1ms: fmi2DoStep alone through ctypes (10 and 1
  internal RK4 sub-steps of 1 ms).
- fmu.fmpy_step_us.h10ms: the same three calls through fmpy's FMU2Slave
  methods (what a naive wrapper costs), baseline: Plant.step.
- fmu.fmi3_step_us.h10ms: Plant.step of the FMI 3 build, baseline: FMI 2.
- fmu.compile_s: one uncached build (sources, model description, cc, zip).
"""
from __future__ import annotations

import time

from plant_fmu import Plant, build

N_STEPS = 20000


def _mean_us(fn, n: int) -> float:
    for _ in range(200):  # warm-up
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def _step_figures(h: float, label: str) -> list[dict]:
    figures = []
    with Plant({"h_max": 1e-3}, native=False) as plant:
        step = plant.step
        full = _mean_us(lambda: step(h, 0.5, 0.6, 0.0, 0.0, 0.0, 0.0), N_STEPS)

        do_step, c = plant._do_step, plant._c
        state = {"t": plant.t}

        def do_step_alone():
            do_step(c, state["t"], h, 1)
            state["t"] += h

        alone = _mean_us(do_step_alone, N_STEPS)
    figures.append({"name": f"fmu.step_us.{label}", "value": full, "unit": "us",
                    "what": f"Plant.step (setReal + doStep + getReal) at h = {h * 1e3:g} ms, "
                            f"1 ms RK4 sub-steps, mean of {N_STEPS}",
                    "baseline": f"fmu.dostep_us.{label}"})
    figures.append({"name": f"fmu.dostep_us.{label}", "value": alone, "unit": "us",
                    "what": f"fmi2DoStep alone at h = {h * 1e3:g} ms, mean of {N_STEPS}"})
    try:
        native = Plant({"h_max": 1e-3}, native=True)
    except Exception:  # noqa: BLE001 - no compiler or DDMR_HIL_NATIVE=off: the ctypes figures only
        return figures
    with native as plant:
        step = plant.step
        value = _mean_us(lambda: step(h, 0.5, 0.6, 0.0, 0.0, 0.0, 0.0), N_STEPS)
    figures.append({"name": f"fmu.native_step_us.{label}", "value": value, "unit": "us",
                    "what": f"Plant.step as one C call (setReal + doStep + getReal, PlantOutputs made in C) "
                            f"at h = {h * 1e3:g} ms, mean of {N_STEPS}",
                    "baseline": f"fmu.step_us.{label}"})
    return figures


def _fmpy_wrapper_figure(h: float) -> dict:
    with Plant(native=False) as plant:
        fmu = plant._fmu
        u_vr = list(plant._u_vr)
        y_vr = list(plant._y_vr)
        state = {"t": plant.t}

        def fmpy_step():
            fmu.setReal(u_vr, [0.5, 0.6, 0.0, 0.0, 0.0, 0.0])
            fmu.doStep(state["t"], h)
            state["t"] += h
            return fmu.getReal(y_vr)

        value = _mean_us(fmpy_step, N_STEPS // 4)
    return {"name": "fmu.fmpy_step_us.h10ms", "value": value, "unit": "us",
            "what": "fmpy FMU2Slave.setReal + doStep + getReal at h = 10 ms",
            "baseline": "fmu.step_us.h10ms"}


def _fmi3_figure(h: float) -> dict:
    with Plant({"h_max": 1e-3}, fmi_version=3) as plant:
        step = plant.step
        value = _mean_us(lambda: step(h, 0.5, 0.6, 0.0, 0.0, 0.0, 0.0), N_STEPS // 4)
    return {"name": "fmu.fmi3_step_us.h10ms", "value": value, "unit": "us",
            "what": "Plant.step of the FMI 3 build at h = 10 ms",
            "baseline": "fmu.step_us.h10ms"}


def run() -> list[dict]:
    build.compiled_fmu(2)
    build.compiled_fmu(3)
    figures = []
    figures += _step_figures(0.01, "h10ms")
    figures += _step_figures(0.001, "h1ms")
    figures.append(_fmpy_wrapper_figure(0.01))
    figures.append(_fmi3_figure(0.01))
    figures.append({"name": "fmu.compile_s", "value": build.compile_seconds(2), "unit": "s",
                    "what": "one uncached FMI 2 build: model description, cc -O2, zip"})
    return figures


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:28s} {f['value']:10.3f} {f['unit']:3s} {f['what']}")
