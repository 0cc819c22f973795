"""The sim side of a run: the plant FMU, the virtual drives, sensors and events.

Each control step k at sim time t_k = k * control_period:

1. ``outgoing(k)`` applies the scenario events due at t_k, reads the plant's
   outputs, adds the sensor noise (seeded) to the measured v and w, and makes
   the step's Sync and WheelFeedback frames and the pose;
2. the transport carries them to the controller and brings back its frames,
   which ``incoming(k, frames)`` hands to the drives;
3. ``advance(k)`` asks the drives for the torques to apply, adds the torque
   disturbance xi(t), and steps the FMU by one control period.

Nothing here reads a clock: the same scenario gives the same numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import can
import numpy as np

from controller import make_trajectory
from hil.bus_guard import BusGuard
from hil.drives import VirtualDrives
from hil.frames import TORQUE_ID, Decoded, FrameCodec
from hil.node import Pose
from hil.scenario import Scenario, ScenarioError
from logs.topics import DRIVE_STATUS, EVENTS, PLANT_STATE, REFERENCE
from plant_fmu.plant import PARAMETERS, Plant, PlantParameterError

Record = Callable[[str, float, dict], None]
# rows(topic, field_names, kinds) -> writer(t, *values): a topic's records as positional rows
# (logs.recorder.Recorder.row_writer, or the runner's held version of it)
Rows = Callable[[str, Sequence[str], Sequence[type]], Callable[..., None]]

PLANT_STATE_FIELDS = ("t", "x", "y", "psi", "v", "w", "omega_L", "omega_R", "tau_L", "tau_R", "tau_L_actuator",
                      "tau_R_actuator", "xi_L", "xi_R", "scale_mass", "scale_inertia", "scale_friction")
REFERENCE_FIELDS = ("t", "x_ref", "y_ref")


def dict_rows(record: Record) -> Rows:
    """Rows for a plain record function: each row becomes the dict it stands for."""
    def rows(topic: str, names: Sequence[str], kinds: Sequence[type]) -> Callable[..., None]:
        names = tuple(names)

        def write(t: float, *values) -> None:
            record(topic, t, dict(zip(names, values)))
        return write
    return rows


@dataclass
class StepOut:
    step: int
    t: float
    sync: can.Message
    feedback: can.Message
    pose: Pose


class SimSide:
    def __init__(self, scenario: Scenario, record: Record | None = None, *, codec: FrameCodec | None = None,
                 rows: Rows | None = None):
        """record: where the occasional records go (/events); rows: where the per-step ones go
        (/plant/state, /reference, /drive/status), as rows (default: dicts to record)."""
        self.sc = scenario
        self.dt = scenario.control_period
        self._period_us = round(scenario.control_period * 1e6)
        self.record = record or (lambda topic, t, msg: None)
        rows = rows or dict_rows(self.record)
        params = scenario.plant_params()
        try:
            self.plant = Plant(params)
        except PlantParameterError as e:
            raise ScenarioError(scenario.path, f"plant.{getattr(e, 'name', '?')}", getattr(e, "value", None),
                                str(e)) from None
        self.r = float(params.get("r", PARAMETERS["r"].default))
        self.d = float(params.get("L", PARAMETERS["L"].default)) / 2.0
        tau_max = float(params.get("tau_max", PARAMETERS["tau_max"].default))
        self.tau_max = tau_max
        self.codec = codec or FrameCodec()
        self.guard = BusGuard(self.codec)  # the bus faults the runner finds, counted in /drive/status
        self.drives = VirtualDrives(timeout=scenario.drive_timeout, tau_max=tau_max, period=scenario.control_period,
                                    step_modulo=self.codec.step_modulo)
        self.rng = np.random.default_rng(int(scenario.noise["seed"]))
        self.disturbance_on = bool(scenario.disturbance["on"])
        self._events = list(scenario.events)
        self._scales = {k: float(params.get(k, PARAMETERS[k].default)) for k in ("scale_mass", "scale_inertia", "scale_friction")}
        traj = scenario.trajectory
        self.trajectory = make_trajectory(traj["kind"], {k: v for k, v in traj.items() if k != "kind"})
        self._sample_xy = self.trajectory.sample_xy
        self._sigma_v, self._sigma_w = scenario.noise["sigma_v"], scenario.noise["sigma_w"]
        self._out = self.plant.outputs()
        self._out_fresh = True  # _out is the plant's outputs now (as step() returned them)
        self._xi = 0.0
        self._plant_row = rows(PLANT_STATE, PLANT_STATE_FIELDS, (float,) * len(PLANT_STATE_FIELDS))
        self._reference_row = rows(REFERENCE, REFERENCE_FIELDS, (float,) * 3)
        drive_fields = self.drives.status.FIELDS + self.guard.COUNT_FIELDS
        self._drive_row = rows(DRIVE_STATUS, drive_fields, self.drives.status.KINDS + (int,) * len(self.guard.COUNT_FIELDS))

    def close(self) -> None:
        self.plant.close()

    def time(self, k: int) -> float:
        """Sim time of step k: whole microseconds, as the Sync frame carries it, so the
        controller's clock (sim_time_us / 1e6) equals the plant's to the bit."""
        return k * self._period_us / 1e6

    def xi(self, t: float) -> float:
        """Lumped torque disturbance xi(t) = a sin(omega t) + b on both wheels (paper 6.4)."""
        if not self.disturbance_on:
            return 0.0
        d = self.sc.disturbance
        return d["a"] * math.sin(d["omega"] * t) + d["b"]

    def _apply_events(self, t: float) -> None:
        while self._events and self._events[0].t <= t + 1e-9:
            ev = self._events.pop(0)
            for name, value in ev.set.items():
                self.plant.set_tunable(name, value)
                self._scales[name] = value
                self._out_fresh = False  # outputs are read again after a parameter change
            if ev.disturbance:
                self.disturbance_on = ev.disturbance == "on"
            kind = "param_change" if ev.set else f"disturbance_{ev.disturbance}"
            self.record(EVENTS, t, {"t": t, "kind": kind, "detail": ev.describe()})

    def outgoing(self, k: int) -> StepOut:
        t = k * self._period_us / 1e6  # self.time(k)
        if self._events:
            self._apply_events(t)
        if not self._out_fresh:
            self._out = self.plant.outputs()
            self._out_fresh = True
        o = self._out
        sv, sw = self._sigma_v, self._sigma_w
        v_m = o.v + (self.rng.normal(0.0, sv) if sv > 0 else 0.0)
        w_m = o.w + (self.rng.normal(0.0, sw) if sw > 0 else 0.0)
        # the wheel encoders see the noisy body velocities through the true geometry
        omega_L, omega_R = (v_m - self.d * w_m) / self.r, (v_m + self.d * w_m) / self.r
        f_timeout, f_disabled, f_bad, f_saturated = self.drives.feedback_bits()
        sync = self.codec.sync(k, t)
        fb = self.codec.wheel_feedback(omega_L, omega_R, counter=k, fault_timeout=f_timeout,
                                       fault_disabled=f_disabled, fault_bad_command=f_bad,
                                       fault_saturated=f_saturated)
        return StepOut(k, t, sync, fb, Pose(t, o.x, o.y, o.psi, o.v, o.w))

    def incoming(self, k: int, frames: list[can.Message],
                 decode: Callable[[can.Message], Decoded | None] | None = None) -> None:
        """Hand the step's TorqueCommands to the drives; decode: the caller's (decoded once)."""
        t = k * self._period_us / 1e6  # self.time(k)
        decode = decode or self.codec.decode
        for msg in frames:
            if msg.arbitration_id == TORQUE_ID:
                dec = decode(msg)
                if dec is not None:
                    self.drives.on_command(dec, t, k)

    def advance(self, k: int) -> None:
        t = k * self._period_us / 1e6  # self.time(k), inline: three calls a step
        tau_L, tau_R = self.drives.torques(t)
        xi = self._xi = self.xi(t) if self.disturbance_on else 0.0
        o = self._out
        tau_max = self.tau_max
        scales = self._scales
        # in PLANT_STATE_FIELDS order. tau_*: what the drives put into the actuators over
        # [t_k, t_k+1), after the actuator's saturation; tau_*_actuator: the FMU's acting
        # torque at t_k (lag). The saturation as min(max(tau, -tau_max), tau_max) gives, NaN too,
        # written as comparisons (no builtin calls)
        sat_L = tau_max if tau_L > tau_max else -tau_max if tau_L < -tau_max else tau_L
        sat_R = tau_max if tau_R > tau_max else -tau_max if tau_R < -tau_max else tau_R
        self._plant_row(t, t, o.x, o.y, o.psi, o.v, o.w, o.omega_L, o.omega_R, sat_L, sat_R,
                        o.tau_L_applied, o.tau_R_applied, xi, xi,
                        scales["scale_mass"], scales["scale_inertia"], scales["scale_friction"])
        (x_ref, y_ref), _, _ = self._sample_xy(t)  # Python floats: sample()'s values, with no arrays
        self._reference_row(t, t, x_ref, y_ref)
        self._drive_row(t, *self.drives.status.values(t), *self.guard.count_values())
        self._out = self.plant.step(self.dt, tau_L, tau_R, xi_L=xi, xi_R=xi)
