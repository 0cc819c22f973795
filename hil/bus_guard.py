"""What the sim side checks on every frame it receives (issue 14, items 2-3).

CAN has no authentication: any node on a bus may send any id, and a receiver
cannot tell who sent a frame. A CRC and a step echo only say that a frame is
whole and fresh, not that the controller sent it. So:

- On the default bus (``socket:``) the broker tells receivers the true sender
  of each frame (node id, the kernel's pid, the name it gave:
  ``hil.canbus.unix_socket.Frame.sender``). A frame with one of the
  controller's ids (the DBC's CONTROLLER messages: TorqueCommand) from any
  node other than the controller is a ``foreign_sender`` fault. The
  controller is the process the runner started (its pid); a controller
  started elsewhere (``ddmr-hil plant``) is the first node whose command
  answers a step.
- On every bus, a second, different TorqueCommand answering a step already
  answered is a ``conflicting_command`` fault: two nodes are commanding the
  wheels (an identical copy is only a duplicate, which the drives drop).
- Frames with the sim side's ids (Sync, WheelFeedback) are never sent to the
  sim side by itself: receiving one means another sim side (or a replay) is on
  the channel, a ``foreign_sync`` fault.

The runner stops a lockstep run on the first fault (zero torque, the log
closed, exit status 1 naming it); a real-time run counts them (``/drive/status``
``foreign_frames``, ``conflicting_commands``, ``foreign_syncs``, and the
metrics), records each kind of fault as an event the first time and drops the
foreign frames before the drives.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import can

from hil.frames import TORQUE_ID, FrameCodec, answered_step, dbc_layout

FOREIGN_SENDER, CONFLICTING_COMMAND, FOREIGN_SYNC = "foreign_sender", "conflicting_command", "foreign_sync"
COUNT_NAMES = {FOREIGN_SENDER: "foreign_frames", CONFLICTING_COMMAND: "conflicting_commands",
               FOREIGN_SYNC: "foreign_syncs"}
_COUNT_KINDS = tuple(COUNT_NAMES)
_ZEROS = (0,) * len(_COUNT_KINDS)
_KEEP_STEPS = 64  # answered steps remembered for the second-command check


@dataclass(frozen=True)
class BusFault:
    kind: str  # one of FOREIGN_SENDER, CONFLICTING_COMMAND, FOREIGN_SYNC
    detail: str


def sender_of(msg: can.Message):
    """The frame's true sender where the bus knows it (the default bus), else None."""
    return getattr(msg, "sender", None)


class BusGuard:
    def __init__(self, codec: FrameCodec):
        self.codec = codec
        #: how a received frame is decoded: the runner sets its per-step decode here, so that
        #: each frame is decoded once for the guard, the frame log and the drives
        self.decode = codec.decode
        dbc = dbc_layout(codec._dbc_path)  # the cached layout: no cantools import in the runner
        self.controller_ids = frozenset(m.frame_id for m in dbc.messages if "CONTROLLER" in m.senders)
        self.sim_ids = frozenset(m.frame_id for m in dbc.messages if {"SIM", "DRIVES"} & set(m.senders))
        self.controller_pid: int | None = None
        self._started_pids: set[int] = set()  # every controller process of this run (restarts)
        self.controller_node: int | None = None
        self._answers: dict[int, bytes] = {}
        self._answers_ascending = True  # every step went into _answers after a smaller one (see check)
        self._sent_frames: list[can.Message] = []
        self._sent: set[tuple[int, bytes]] | None = set()  # of _sent_frames; None: not made yet
        self.counts: Counter[str] = Counter()

    def controller_started(self, pid: int | None) -> None:
        """A controller process (re)started with this pid (None: started elsewhere, unknown)."""
        self.controller_pid = pid
        if pid is not None:
            self._started_pids.add(pid)  # a late frame of the one it replaced is not foreign
        self.controller_node = None

    def sent(self, frames: list[can.Message]) -> None:
        """The frames the sim side just put on the bus: a bus that echoes them unmarked
        (udp_multicast) must not make them look foreign."""
        # the set is made when a received frame needs it (one with the sim side's ids), not each step
        self._sent_frames, self._sent = frames, None

    def _sent_set(self) -> set[tuple[int, bytes]]:
        if self._sent is None:
            self._sent = {(m.arbitration_id, bytes(m.data)) for m in self._sent_frames}
        return self._sent

    def is_controller(self, sender) -> bool:
        """Whether a known sender is the controller (True when the bus cannot tell)."""
        if sender is None:
            return True
        if self.controller_pid is not None:
            return sender.pid in self._started_pids
        return self.controller_node is None or sender.node_id == self.controller_node

    def label(self, msg: can.Message, default: str) -> str:
        """The sender name for the log: ``default`` for the expected node, ``foreign`` else."""
        if msg.arbitration_id in self.sim_ids and not msg.is_extended_id:
            return default if (msg.arbitration_id, bytes(msg.data)) in self._sent_set() else "foreign"
        sender = getattr(msg, "sender", None)  # sender_of(msg), inline: once a received frame
        if sender is not None and self.controller_pid is not None:  # is_controller, inline for a pid
            return default if sender.pid in self._started_pids else "foreign"
        return default if self.is_controller(sender) else "foreign"

    def check(self, msg: can.Message, newest_step: int) -> BusFault | None:
        """A fault this received frame shows, or None; counts it."""
        if msg.is_extended_id or not msg.is_rx:
            return None
        fid = msg.arbitration_id
        sender = getattr(msg, "sender", None)  # sender_of(msg), inline: once a received frame
        if fid in self.sim_ids:
            if (fid, bytes(msg.data)) in self._sent_set():
                return None  # our own frame, echoed by the bus
            dec = self.decode(msg)
            name = dec.name if dec is not None else f"0x{fid:03X}"
            return self._fault(FOREIGN_SYNC, f"a {name} frame from {sender or 'another node'}: another sim side "
                                             "(or a replay) is on this channel")
        if fid not in self.controller_ids:
            return None
        if sender is not None and not (sender.pid in self._started_pids if self.controller_pid is not None
                                       else self.is_controller(sender)):  # is_controller, inline for a pid
            who = (f"the controller process (pid {self.controller_pid})" if self.controller_pid is not None
                   else f"the controller (node {self.controller_node})")
            return self._fault(FOREIGN_SENDER, f"TorqueCommand from {sender}, not from {who}")
        if fid != TORQUE_ID:
            return None
        dec = self.decode(msg)
        if dec is None or not dec.crc_ok:
            return None  # the drives count it
        if sender is not None and self.controller_node is None:
            self.controller_node = sender.node_id  # trust on first use (an external controller)
        step = answered_step(newest_step, int(dec.signals["step"]), self.codec.step_modulo)
        data = bytes(msg.data)
        first = self._answers.get(step)
        if first is None:
            answers = self._answers
            if answers and self._answers_ascending and step < next(reversed(answers)):
                self._answers_ascending = False  # an older step answered late: the order is lost
            answers[step] = data
            if len(answers) > _KEEP_STEPS:
                oldest_kept = newest_step - _KEEP_STEPS
                if self._answers_ascending:
                    # in step order: the steps to forget are the first ones (one a step,
                    # instead of a pass over all _KEEP_STEPS of them)
                    while answers and (k := next(iter(answers))) < oldest_kept:
                        del answers[k]
                else:
                    for k in [k for k in answers if k < oldest_kept]:
                        del answers[k]
            return None
        if first != data:
            return self._fault(CONFLICTING_COMMAND, f"a second, different TorqueCommand for step {step}"
                                                    f"{f' from {sender}' if sender is not None else ''}: "
                                                    "two nodes are commanding the wheels")
        return None

    def _fault(self, kind: str, detail: str) -> BusFault:
        self.counts[kind] += 1
        return BusFault(kind, detail)

    def count_record(self) -> dict[str, int]:
        """The running counts, for /drive/status."""
        return {name: self.counts[kind] for kind, name in COUNT_NAMES.items()}

    COUNT_FIELDS = tuple(COUNT_NAMES.values())  # count_record's keys, in order

    def count_values(self) -> tuple[int, ...]:
        """count_record()'s values, for a row writer."""
        if not self.counts:  # no fault counted (a clean run: every step): no lookups
            return _ZEROS
        return tuple(map(self.counts.get, _COUNT_KINDS, _ZEROS))  # get, not []: no __missing__ call
