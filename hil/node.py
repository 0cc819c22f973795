"""The controller node: what the controller process does each step, with no I/O.

It takes the step's frames (Sync, WheelFeedback, decoded from the bus) and the
pose (decoded from MAVLink), turns wheel speeds into (v, w) with the
controller's own nominal r and d, steps the control law, and returns the
TorqueCommand frame. The process shell (``hil.controller_process``) feeds it
from the real bus; the runner's in-process mode calls it directly with the
same frames, so both give bit-identical torques. The process takes frames as they came off
the bus through ``on_message``: compiled (hil/node_native.c) for a step's ordinary frames,
else its Python twin ``_on_message_py`` (decode, then ``on_frame``), the same commands and state.

Safety: it commands torque (enable bit on) only while armed and while both
feedback and pose are fresh; stale inputs (older than ``stale_after`` seconds
of sim time) turn the enable bit off and raise ``ctrl_fault``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import can

from controller import make_controller, make_trajectory, wheel_to_body
from hil.frames import COUNTER_MODULO, FEEDBACK_ID, SYNC_ID, Decoded, FrameCodec


@dataclass
class Pose:
    t: float
    x: float
    y: float
    psi: float
    v: float = 0.0
    w: float = 0.0


@dataclass
class NodeHealth:
    feedback_age: float = 0.0
    pose_age: float = 0.0
    stale: bool = False
    bad_feedback: int = 0
    backwards_syncs: int = 0  # Syncs older than the newest (a replayed capture, a delayed frame): ignored
    faults: list[str] = field(default_factory=list)


def build_controller(name: str, settings: dict[str, Any], trajectory: dict[str, Any], dt: float):
    traj = make_trajectory(trajectory["kind"], {k: v for k, v in trajectory.items() if k != "kind"})
    return make_controller(name, settings, traj, dt)


class ControllerNode:
    def __init__(self, controller, *, armed: bool = False, stale_after: float = 0.05,
                 on_state_change: Callable[[str], None] | None = None):
        self.controller = controller
        self.codec = FrameCodec()
        self.armed = armed
        self.stale_after = stale_after
        self.health = NodeHealth()
        self._on_state_change = on_state_change
        settings = controller.settings
        self.r = float(settings.r)
        self.d = float(settings.L) / 2.0
        self._last_fb: tuple[float, float, float] | None = None  # (t, omega_L, omega_R)
        self._last_pose: Pose | None = None
        self._was_stale = False
        self._stepped = False
        self._pending_fb: Decoded | None = None
        self._state: dict[str, float] | None = None  # the controller's state after this step
        self.t = 0.0
        self._wraps = 0
        self._last_us = 0
        self._last_step: int | None = None
        self._period_us = round(float(controller.dt) * 1e6)
        self._last_answer: tuple[int, int, can.Message] | None = None  # (step, us, command)
        # state_values' field order, for the controller's state keys it was made from
        self._line_keys: tuple[str, ...] | None = None
        self._line_fields: tuple[str, ...] = ()
        self._line_at = (0, 0, 0)  # indices of t, armed, stale in _line_fields
        #: on_message(msg, pose_for): the step on a received frame, compiled (hil/node_native.c) when
        #: DDMR_HIL_NATIVE selects it and the codec's layouts are ones it codes, else _on_message_py
        #: state_values(): the same, compiled with on_message, else _state_values_py
        core = self._native_core()
        self.on_message = core.on_message if core is not None else self._on_message_py
        self.state_values = core.state_values if core is not None else self._state_values_py

    def _native_core(self):
        from hil import node_native

        mod = node_native.module()
        codec = self.codec
        sync, fb = codec.codecs[SYNC_ID], codec.codecs[FEEDBACK_ID]
        fb_layout, sync_layout = getattr(fb, "layout", None), getattr(sync, "layout", None)
        if mod is None or fb_layout is None or sync_layout is None:
            return None  # the Python codecs (DDMR_HIL_NATIVE=off, cantools): the twin
        names = tuple(fb_layout.names)
        layout = _sync_layout(codec)
        if layout is None or not {"omega_L", "omega_R", "counter"} <= set(names):
            return None
        try:
            core = mod.StepCore(self, self._on_message_py, self._state_values_py, fb_layout.decode_values,
                                wheel_to_body, Decoded,
                                SYNC_ID, FEEDBACK_ID, 8, 8, COUNTER_MODULO, *layout,
                                (names.index("omega_L"), names.index("omega_R"), names.index("counter")))
        except ValueError:  # a layout the C side does not take
            return None
        return core

    def _on_message_py(self, msg, pose_for: Callable[[float], Pose | None]) -> can.Message | None:
        """on_frame of a frame as it came off the bus: a Sync or WheelFeedback decoded, anything else
        (or a frame the codec does not decode) None. The Python twin of StepCore.on_message."""
        if msg.arbitration_id not in (FEEDBACK_ID, SYNC_ID):
            return None
        frame = self.codec.decode(msg)
        return None if frame is None else self.on_frame(frame, pose_for)

    @property
    def last_pose(self) -> Pose | None:
        """The newest pose received (what the ground station is shown)."""
        return self._last_pose

    def reset(self) -> None:
        """Forget the run: controller state, last inputs, clock (live-tuned gains stay)."""
        self.controller.reset()
        self._state = None
        self._last_answer = None
        self._last_fb = self._last_pose = None
        self._was_stale = False
        self.health = NodeHealth()

    def _unwrap(self, step: int, us32: int) -> tuple[int, int] | None:
        """(wraps, microseconds) of a Sync, unwrapping its 32-bit microsecond clock (71 min);
        None for a Sync that goes back in time.

        The clock wraps only where the step counter agrees: a Sync of a later step whose time
        is earlier is a wrap if the unwrapped time advanced about as many control periods as
        the step did (within a factor of two); an older Sync (a capture played onto the bus,
        a delayed frame) is not a wrap but a Sync from the past."""
        if step == 0 or self._last_step is None:  # a run starts (or we join one): no wraps yet
            return 0, us32
        us = us32 + (self._wraps << 32)
        if step < self._last_step or (step == self._last_step and us != self._last_us):
            return None
        if us >= self._last_us:
            return self._wraps, us
        wrapped = us + (1 << 32)
        expect = (step - self._last_step) * self._period_us
        if step > self._last_step and expect / 2 <= wrapped - self._last_us <= 2 * expect:
            return self._wraps + 1, wrapped
        return None

    def peek_time(self, sync: Decoded) -> float:
        """The sim time a Sync stands for (s), without taking it (NaN if it goes back in time)."""
        got = self._unwrap(int(sync.signals["step"]), int(sync.signals["sim_time_us"]))
        return got[1] / 1e6 if got is not None else math.nan

    def sync_time(self, sync: Decoded) -> float | None:
        """Sim time of a Sync (s), taking it as the newest; None (and counted) if it goes back
        in time, which moves no clock."""
        step = int(sync.signals["step"])
        got = self._unwrap(step, int(sync.signals["sim_time_us"]))
        if got is None:
            self.health.backwards_syncs += 1
            return None
        self._wraps, us = got
        self._last_us, self._last_step = us, step
        return us / 1e6

    def on_frame(self, frame: Decoded, pose_for: Callable[[float], Pose | None]) -> can.Message | None:
        """Take one decoded frame off the bus; a Sync returns the TorqueCommand answering it.

        The step's WheelFeedback precedes its Sync; one whose counter is not the Sync's
        step (mod 16) is stale and not used. pose_for(t) gives the pose stamped t, or None.
        """
        if frame.name == "WheelFeedback":
            self._pending_fb = frame
            return None
        if frame.name != "Sync":
            return None
        k = int(frame.signals["step"])
        fb = self._pending_fb
        self._pending_fb = None
        if fb is not None and fb.__class__ is not Decoded:  # a frame on_message held as it came
            fb = self.codec.decode(fb)
        us = int(frame.signals["sim_time_us"])
        last = self._last_answer
        if last is not None and last[0] == k and last[1] % (1 << 32) == us:
            # the same Sync again (a plant resends step 0 until a controller answers): the same
            # answer, the controller does not step twice. A new run's step 0 follows later steps.
            return last[2]
        t = self.sync_time(frame)
        if t is None:
            if self._on_state_change:
                self._on_state_change(f"Sync of step {k} (sim_time_us {us}) is older than step {self._last_step}: "
                                      f"ignored ({self.health.backwards_syncs} so far)")
            return None
        if fb is not None and int(fb.signals["counter"]) != k % COUNTER_MODULO:
            fb = None
        cmd = self.step_at(k, t, fb, pose_for(t))
        self._last_answer = (k, self._last_us, cmd)
        return cmd

    def step(self, sync: Decoded, feedback: Decoded | None, pose: Pose | None) -> can.Message | None:
        """The TorqueCommand answering the Sync of step k (None for a Sync from the past)."""
        t = self.sync_time(sync)
        return None if t is None else self.step_at(int(sync.signals["step"]), t, feedback, pose)

    def step_at(self, step: int, t: float, feedback: Decoded | None, pose: Pose | None) -> can.Message:
        if step == 0 and self._stepped:  # a Sync counting from 0 again: a new run starts
            self.reset()
        self._stepped = True
        self._state = None
        self.t = t
        h = self.health
        if feedback is not None and feedback.crc_ok:
            self._last_fb = (t, float(feedback.signals["omega_L"]), float(feedback.signals["omega_R"]))
        elif feedback is not None:
            h.bad_feedback += 1
        if pose is not None:
            self._last_pose = pose
        fb, ps = self._last_fb, self._last_pose
        h.feedback_age = t - fb[0] if fb else math.inf
        h.pose_age = t - ps.t if ps else math.inf
        stale = h.feedback_age > self.stale_after + 1e-12 or h.pose_age > self.stale_after + 1e-12
        h.stale = stale
        if stale != self._was_stale and self._on_state_change:
            self._on_state_change("stale inputs: torque disabled" if stale else "inputs fresh again")
        self._was_stale = stale
        if fb is None or ps is None:
            return self.codec.torque_command(0.0, 0.0, enable=False, step=step, ctrl_fault=True)
        v, w = wheel_to_body(fb[1], fb[2], self.r, self.d)
        tau_L, tau_R = self.controller.step(t, (ps.x, ps.y, ps.psi), (v, w))
        state = self._state = self.controller.state()  # one copy a step: state_record reads it too
        fault = bool(state.get("fault", 0)) or stale
        enable = self.armed and not fault
        return self.codec.torque_command(tau_L, tau_R, enable=enable, step=step, ctrl_fault=fault)

    def state_record(self) -> dict[str, float]:
        """The controller's internal state after the last step, stamped with its Sync time."""
        state = self._state if self._state is not None else self.controller.state()
        rec = {k: float(v) for k, v in state.items()}
        rec["t"] = self.t
        rec["armed"] = int(self.armed)
        rec["stale"] = int(self.health.stale)
        return rec

    def _state_values_py(self) -> tuple[tuple[str, ...], list]:
        """state_record() as (its field names, its values in their order), without the dict:
        the controller process writes a step's state as a line of values only. (The Python
        twin of StepCore.state_values, which ``state_values`` is when on_message is compiled.)"""
        state = self._state if self._state is not None else self.controller.state()
        keys = tuple(state)
        if keys != self._line_keys:  # where t, armed and stale go among the fields (as state_record puts them)
            fields = list(keys)
            for name in ("t", "armed", "stale"):
                if name not in fields:
                    fields.append(name)
            self._line_keys, self._line_fields = keys, tuple(fields)
            self._line_at = tuple(fields.index(name) for name in ("t", "armed", "stale"))
        values = list(map(float, state.values()))
        values.extend((None,) * (len(self._line_fields) - len(values)))
        i_t, i_armed, i_stale = self._line_at
        values[i_t] = self.t
        values[i_armed] = int(self.armed)
        values[i_stale] = int(self.health.stale)
        return self._line_fields, values

    state_values = _state_values_py  # a node with the compiled step has the compiled one (__init__)


def _sync_layout(codec: FrameCodec):
    """((step's shift, bits), (sim_time_us's shift, bits)) of the Sync in the DBC, for the compiled
    step, if both are unsigned identity signals of an 8-byte little-endian frame (else None)."""
    from hil.frames import _conversion_kind, dbc_layout

    try:
        m = dbc_layout(codec._dbc_path).get_message_by_frame_id(SYNC_ID)
        out = []
        for name in ("step", "sim_time_us"):
            sig = m.get_signal_by_name(name)
            if (sig.byte_order != "little_endian" or sig.is_signed or _conversion_kind(sig.conversion) != "identity"
                    or sig.conversion.is_float or m.length != 8):
                return None
            out.append((sig.start, sig.length))
        return tuple(out)
    except KeyError:
        return None
