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

Where the frame codec is the compiled one (DDMR_HIL_NATIVE: auto, on), step 1's frames and
step 3's rows are one C call each (hil/wire_native.c sim_outgoing, sim_rows); the Python lines
beside each call are their twin, taken with DDMR_HIL_NATIVE=off or for a value the C path
does not take (tests/test_sim_native.py steps both). The sensor noise is numpy's stream,
drawn NOISE_BLOCK steps at a time.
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
from hil.frames import COUNTER_MODULO, FEEDBACK_ID, SYNC_ID, TORQUE_ID, Decoded, FrameCodec
from hil.node import Pose
from hil.scenario import Scenario, ScenarioError
from logs.topics import DRIVE_STATUS, EVENTS, PLANT_STATE, REFERENCE
from plant_fmu.plant import PARAMETERS, Plant, PlantParameterError

Record = Callable[[str, float, dict], None]
# rows(topic, field_names, kinds) -> writer(t, *values): a topic's records as positional rows
# (logs.recorder.Recorder.row_writer, or the runner's held version of it)
Rows = Callable[[str, Sequence[str], Sequence[type]], Callable[..., None]]

NOISE_BLOCK = 256  # steps of sensor noise drawn from numpy at once (SimSide._noise)
# the slots can.Message.__init__ sets: what sim_outgoing sets (else the Python twin makes the frames)
_MESSAGE_SLOTS = frozenset(("arbitration_id", "bitrate_switch", "channel", "data", "dlc", "error_state_indicator",
                            "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame", "is_rx", "timestamp"))

PLANT_STATE_FIELDS = ("t", "x", "y", "psi", "v", "w", "omega_L", "omega_R", "tau_L", "tau_R", "tau_L_actuator",
                      "tau_R_actuator", "xi_L", "xi_R", "scale_mass", "scale_inertia", "scale_friction")
REFERENCE_FIELDS = ("t", "x_ref", "y_ref")


def _native_layouts(codec: FrameCodec):
    """(Sync layout, WheelFeedback layout) for the compiled sim step where the codec is the compiled
    one and can.Message is the one it knows how to make; else (None, None)."""
    if codec.path != "native" or set(can.Message.__slots__) - {"__weakref__"} != _MESSAGE_SLOTS:
        return None, None
    layouts = [getattr(codec.codecs.get(i), "layout", None) for i in (SYNC_ID, FEEDBACK_ID)]
    return (None, None) if None in layouts else (layouts[0], layouts[1])


def _native_fn(name: str):
    from hil import wire_native

    return getattr(wire_native.module(), name, None)


def _plain_dataclass(cls, names: tuple[str, ...]) -> bool:
    """cls is a dataclass of these fields whose __init__ only sets them, in order, with object's
    __new__ and __setattr__: sim_outgoing makes it as that __init__ does."""
    import dataclasses

    if not dataclasses.is_dataclass(cls) or "__slots__" in vars(cls) or hasattr(cls, "__post_init__"):
        return False
    fs = dataclasses.fields(cls)
    return (tuple(f.name for f in fs) == names and all(f.init for f in fs) and cls.__new__ is object.__new__
            and cls.__setattr__ is object.__setattr__ and not cls.__dataclass_params__.frozen)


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


_STEP_OUT_FIELDS = ("step", "t", "sync", "feedback", "pose")
_POSE_FIELDS = ("t", "x", "y", "psi", "v", "w")
_PLAIN = _plain_dataclass(StepOut, _STEP_OUT_FIELDS) and _plain_dataclass(Pose, _POSE_FIELDS)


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
        self._noisy = self._sigma_v > 0 or self._sigma_w > 0
        self._noise_block: list[tuple[float, float]] = []
        self._noise_at = 0
        # where the codec is the compiled one (DDMR_HIL_NATIVE: auto, on): outgoing's StepOut (the
        # Sync and WheelFeedback, the pose) in one C call (hil/wire_native.c sim_outgoing), and
        # advance's three rows in another (sim_rows); else None: the Python twin
        self._sync_layout, self._feedback_layout = _native_layouts(self.codec)
        compiled = self._sync_layout is not None
        self._sim_outgoing = _native_fn("sim_outgoing") if compiled and _PLAIN else None
        self._sim_rows = _native_fn("sim_rows") if compiled else None
        #: which step ran, for the run metadata: "native" (the C calls above), else "python"
        self.step_path = "native" if self._sim_rows is not None else "python"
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
        noise_v, noise_w = self._noise() if self._noisy else (0.0, 0.0)
        f_timeout, f_disabled, f_bad, f_saturated = self.drives.feedback_bits()
        step_out = self._sim_outgoing
        if step_out is not None:
            so = step_out(self._sync_layout, self._feedback_layout, can.Message, k, t, o.v, o.w, noise_v, noise_w,
                          self.d, self.r, COUNTER_MODULO, f_timeout, f_disabled, f_bad, f_saturated, o.x, o.y, o.psi,
                          StepOut, _STEP_OUT_FIELDS, Pose, _POSE_FIELDS)
            if so is not None:
                return so
        # the twin of the compiled sim_outgoing (hil/wire_native.c): the same doubles, frames and bytes
        v_m = o.v + noise_v
        w_m = o.w + noise_w
        # the wheel encoders see the noisy body velocities through the true geometry
        omega_L, omega_R = (v_m - self.d * w_m) / self.r, (v_m + self.d * w_m) / self.r
        sync = self.codec.sync(k, t)
        fb = self.codec.wheel_feedback(omega_L, omega_R, counter=k, fault_timeout=f_timeout,
                                       fault_disabled=f_disabled, fault_bad_command=f_bad,
                                       fault_saturated=f_saturated)
        return StepOut(k, t, sync, fb, Pose(t, o.x, o.y, o.psi, o.v, o.w))

    def _noise(self) -> tuple[float, float]:
        """This step's sensor noise on the measured (v, w): 0.0 where its sigma is 0.

        numpy's stream as one rng.normal(0.0, sigma) a step for v, then one for w (only those
        whose sigma > 0), drawn NOISE_BLOCK steps at a time: an array draw with the per-element
        scales gives the same doubles in the same order (tests/test_sim_native.py)."""
        block = self._noise_block
        i = self._noise_at
        if i >= len(block):
            self._noise_block = block = self._draw_noise()
            i = 0
        self._noise_at = i + 1
        return block[i]

    def _draw_noise(self) -> list[tuple[float, float]]:
        sv, sw = self._sigma_v, self._sigma_w
        n = NOISE_BLOCK
        if sv > 0 and sw > 0:
            z = self.rng.normal(0.0, np.tile(np.array([sv, sw]), n)).tolist()
            return list(zip(z[0::2], z[1::2]))
        if sv > 0:
            return [(x, 0.0) for x in self.rng.normal(0.0, sv, n).tolist()]
        return [(0.0, x) for x in self.rng.normal(0.0, sw, n).tolist()]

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
        rows = self._sim_rows
        if rows is not None and rows(self._plant_row, self._reference_row, self._drive_row, self._sample_xy,
                                     self.drives.status.values, self.guard.count_values, o, t, tau_L, tau_R, xi,
                                     tau_max, scales["scale_mass"], scales["scale_inertia"],
                                     scales["scale_friction"]) is None:
            self._out = self.plant.step(self.dt, tau_L, tau_R, xi_L=xi, xi_R=xi)
            return
        # the twin of the compiled sim_rows (hil/wire_native.c): the same rows, values and order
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
