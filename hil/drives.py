"""Virtual wheel drives: the sim side's end of the torque command frame.

They accept a TorqueCommand only when its CRC is right and the step it
answers (its 12-bit ``step`` echo, unwrapped against the newest step the sim
side sent: :func:`hil.frames.answered_step`) moved forward and is not older
than ``timeout`` (a repeat, an older or a too old frame is counted and dropped;
a skip is counted and the fresh frame applied). A command's age is that of the
Sync it answers, not of its arrival: a command delayed in transit is as old as
its step. They apply the newest valid command, and zero the torque when it is
older than ``timeout`` seconds of sim time or its enable bit is off, flagging
why in the next WheelFeedback.
Saturation at the torque limit is the plant's actuator (the FMU); the drives
only flag a command beyond it.
"""
from __future__ import annotations

from dataclasses import dataclass

from hil.frames import STEP_MODULO, Decoded, answered_step


# the WheelFeedback fault bits, in the order feedback_bits gives them
FAULT_BITS = ("fault_timeout", "fault_disabled", "fault_bad_command", "fault_saturated")


@dataclass
class DriveStatus:
    cmd_age: float = float("inf")
    timeout: bool = True
    enable: bool = False
    saturated: bool = False
    bad_command: bool = False
    crc_failures: int = 0
    counter_gaps: int = 0
    duplicates: int = 0
    stale_frames: int = 0
    timeouts: int = 0
    accepted: int = 0

    # /drive/status's own fields, in record order (as_record's keys; values(t) in this order)
    FIELDS = ("t", "cmd_age", "timeout", "enable", "saturated", "crc_failures", "counter_gaps", "duplicates",
              "stale_frames", "timeouts", "accepted")
    KINDS = (float, float) + (int,) * 9

    def values(self, t: float) -> tuple:
        """as_record(t)'s values, for a row writer."""
        return (t, min(self.cmd_age, 1e9), int(self.timeout), int(self.enable), int(self.saturated),
                self.crc_failures, self.counter_gaps, self.duplicates, self.stale_frames, self.timeouts,
                self.accepted)

    def as_record(self, t: float) -> dict[str, float]:
        return {"t": t, "cmd_age": min(self.cmd_age, 1e9), "timeout": int(self.timeout), "enable": int(self.enable),
                "saturated": int(self.saturated), "crc_failures": self.crc_failures,
                "counter_gaps": self.counter_gaps, "duplicates": self.duplicates,
                "stale_frames": self.stale_frames, "timeouts": self.timeouts, "accepted": self.accepted}


class VirtualDrives:
    def __init__(self, *, timeout: float, tau_max: float, period: float, step_modulo: int = STEP_MODULO):
        self.timeout = timeout
        self.tau_max = tau_max
        self.period = period
        self.step_modulo = step_modulo
        self.status = DriveStatus()
        self._last_step: int | None = None
        self._cmd: tuple[float, float, bool] | None = None
        self._cmd_time = -float("inf")
        self._bad_since_feedback = False

    def on_command(self, frame: Decoded, t: float, step: int) -> bool:
        """Take a decoded TorqueCommand received at sim time t, when the newest Sync sent
        was that of ``step``; True if accepted."""
        st = self.status
        if not frame.crc_ok:
            st.crc_failures += 1
            self._bad_since_feedback = True
            return False
        answered = answered_step(step, int(frame.signals["step"]), self.step_modulo)
        last = self._last_step
        if last is not None and answered == last:
            st.duplicates += 1
            self._bad_since_feedback = True
            return False
        age = (step - answered) * self.period
        if (last is not None and answered < last) or age > self.timeout + 1e-12:
            st.stale_frames += 1  # behind the newest, or older than the timeout: delayed or replayed
            self._bad_since_feedback = True
            return False
        if last is not None and answered > last + 1:
            st.counter_gaps += 1
            self._bad_since_feedback = True
        self._last_step = answered
        s = frame.signals
        self._cmd = (float(s["tau_L"]), float(s["tau_R"]), bool(s["enable"]))
        self._cmd_time = t - age if answered != step else t
        st.accepted += 1
        return True

    def stop(self) -> None:
        """Forget the held command (it is not trusted): zero torque from now on, as on a timeout."""
        self._cmd = None

    def torques(self, t: float) -> tuple[float, float]:
        """Torques to apply at sim time t, with the status updated."""
        st = self.status
        st.cmd_age = t - self._cmd_time
        was_timeout = st.timeout
        st.timeout = self._cmd is None or st.cmd_age > self.timeout + 1e-12
        if st.timeout and not was_timeout:
            st.timeouts += 1
        if st.timeout:
            st.enable = False
            st.saturated = False
            return 0.0, 0.0
        tau_L, tau_R, enable = self._cmd
        st.enable = enable
        st.saturated = max(abs(tau_L), abs(tau_R)) > self.tau_max
        if not enable:
            return 0.0, 0.0
        return tau_L, tau_R

    def feedback_faults(self) -> dict[str, bool]:
        """Fault bits for the next WheelFeedback; the bad-command bit latches until reported."""
        return dict(zip(FAULT_BITS, self.feedback_bits()))

    def feedback_bits(self) -> tuple[bool, bool, bool, bool]:
        """feedback_faults()'s values, in FAULT_BITS order (the sim side's step: no dict)."""
        st = self.status
        timeout, bad = st.timeout, self._bad_since_feedback
        self._bad_since_feedback = False
        st.bad_command = bad
        return timeout, not timeout and not st.enable, bad, st.saturated
