"""A synthetic run with known numbers, recorded through the real Recorder.

For tests and benchmarks of the reading side (metrics, reports) without the
plant, the controller or a bus: the reference is the project's default
circle (radius 2 m at 0.15 rad/s), and the "plant" sits exactly
``error(t)`` metres outside it, radially, so the position error is known in
closed form. Every topic of the contract in logs/README.md is written, with
the field names the runner uses.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

from .recorder import Recorder
from .topics import (CAN_RAW, CONTROLLER_STATE, DRIVE_STATUS, EVENTS, PLANT_STATE, REFERENCE,
                     RUN_SUMMARY, can_topic)

__all__ = ["write_synthetic_run"]

SCENARIO_TOML = """# synthetic run (logs.synthetic)
[trajectory]
kind = "circle"
radius_m = 2.0
omega_rad_s = 0.15
"""


def write_synthetic_run(
    path: str | Path,
    *,
    duration_s: float = 20.0,
    dt: float = 0.01,
    error: Callable[[float], float] = lambda t: 0.01,
    torque: Callable[[float], tuple[float, float]] = lambda t: (0.5, 0.5),
    events: Sequence[tuple[float, str, str]] = (),
    velocity_error: tuple[float, float] = (0.0, 0.0),
    saturated: Callable[[float], bool] = lambda t: False,
    controller: str = "fo_sta_ac",
    with_bus: bool = True,
    with_summary: bool = True,
    chunk_size: int = 64 * 1024,
    radius: Callable[[float], float] = lambda t: 2.0,
) -> Path:
    """Record a run of round(duration_s / dt) + 1 steps at t_k = k dt.

    error(t): the position error (m) at t; torque(t): applied = commanded
    (tau_L, tau_R) in N m; events: (t, kind, detail) rows of /events;
    velocity_error: constant (v - v_ref, w - w_ref); saturated(t): the
    controller's saturated flag; radius(t): the reference circle's radius
    (m), a step in it is a jump of the reference. Returns the path.
    """
    omega = 0.15
    steps = int(round(duration_s / dt)) + 1
    pending = sorted(events)
    metadata = {
        "scenario": {"toml": SCENARIO_TOML, "path": "synthetic.toml"},
        "run": {"version": "synthetic", "controller": controller, "bus": "none", "mode": "lockstep",
                "fmu_sha256": "0" * 64, "dbc_sha256": "0" * 64},
    }
    attachments = {"scenario.toml": SCENARIO_TOML, "settings.json": json.dumps({"dt": dt})}
    counter = 0
    crc_failures = 0
    with Recorder(path, metadata=metadata, attachments=attachments, chunk_size=chunk_size) as rec:
        for k in range(steps):
            t = k * dt
            theta = omega * t
            r = float(radius(t))
            x_ref, y_ref = r * math.cos(theta), r * math.sin(theta)
            err = float(error(t))
            x, y = x_ref + err * math.cos(theta), y_ref + err * math.sin(theta)
            v_ref, w_ref = r * omega, omega
            v, w = v_ref + velocity_error[0], w_ref + velocity_error[1]
            tau_l, tau_r = (float(a) for a in torque(t))
            while pending and pending[0][0] <= t + 1e-12:
                te, kind, detail = pending.pop(0)
                rec.write(EVENTS, te, {"t": float(te), "kind": kind, "detail": detail})
            rec.write(REFERENCE, t, {"t": t, "x_ref": x_ref, "y_ref": y_ref})
            rec.write(PLANT_STATE, t, {
                "t": t, "x": x, "y": y, "psi": theta + math.pi / 2, "v": v, "w": w,
                "omega_L": (v - 0.25 * w) / 0.1, "omega_R": (v + 0.25 * w) / 0.1,
                "tau_L": tau_l, "tau_R": tau_r, "xi_L": 0.0, "xi_R": 0.0,
                "scale_mass": 1.0, "scale_inertia": 1.0, "scale_friction": 1.0,
            })
            ex, ey = x_ref - x, y_ref - y
            rec.write(CONTROLLER_STATE, t, {
                "t": t, "x_ref": x_ref, "y_ref": y_ref, "ex": ex, "ey": ey,
                "v_ref": v_ref, "w_ref": w_ref, "dv_ref": 0.0, "dw_ref": 0.0,
                "e_v": v_ref - v, "e_w": w_ref - w, "s_v": 0.1 * err, "s_w": -0.1 * err,
                "nu_v": 0.0, "nu_w": 0.0,
                "KA_hat_00": 1.0 + 0.01 * t, "KA_hat_01": 0.0, "KA_hat_10": 0.0, "KA_hat_11": 1.0 - 0.01 * t,
                "KB_hat_00": 2.0, "KB_hat_01": 0.0, "KB_hat_10": 0.0, "KB_hat_11": 2.0 + 0.005 * t,
                "tau_L": tau_l, "tau_R": tau_r, "saturated": bool(saturated(t)), "fault": False,
                "lyapunov": 0.5 * err * err,
            })
            if with_bus:
                rec.write(can_topic("Sync"), t, {"t": t, "step": k})
                rec.write(CAN_RAW, t, {"t": t, "wall_time": 0.0, "arbitration_id": 0x080, "is_extended": False,
                                       "is_fd": False, "dlc": 8, "data": f"{k & 0xFFFFFFFF:08x}00000000",
                                       "sender": "plant", "direction": "tx"})
                rec.write(CAN_RAW, t, {"t": t, "wall_time": 0.0, "arbitration_id": 0x110, "is_extended": False,
                                       "is_fd": False, "dlc": 8, "data": "0000000000000000",
                                       "sender": "controller", "direction": "tx"})
                rec.write(CAN_RAW, t, {"t": t, "wall_time": 0.0, "arbitration_id": 0x110, "is_extended": False,
                                       "is_fd": False, "dlc": 8, "data": "0000000000000000",
                                       "sender": "controller", "direction": "rx"})
                rec.write(can_topic("TorqueCommand"), t, {"t": t, "tau_L": tau_l, "tau_R": tau_r, "enable": 1,
                                                    "step": counter, "crc": 0})
                counter = (counter + 1) % 4096
                if k and k % 500 == 0:
                    crc_failures += 1
                rec.write(DRIVE_STATUS, t, {"t": t, "cmd_age": 0.0, "timeout": 0, "enable": 1,
                                            "crc_failures": crc_failures, "counter_gaps": 0,
                                            "duplicates": 0, "timeouts": 0})
        if with_summary:
            sim_time = (steps - 1) * dt
            rec.write(RUN_SUMMARY, sim_time, {"real_time_factor": 4.0, "steps": steps,
                                              "wall_time_s": sim_time / 4.0, "sim_time_s": sim_time,
                                              "exit_reason": "completed"})
    return Path(path)
