"""The co-simulation runner: one scenario, one run, one MCAP file.

Lockstep (default): each step the sim side sends the pose and the step's
frames, waits for the controller's TorqueCommand for that step, applies it and
steps the FMU. Nothing depends on wall-clock timing, so the same scenario
gives the same frames and states on every bus and under any load.

Real time: the same loop paced to the wall clock times ``speed``; it never
waits for the controller: the drives apply the newest command and zero the
torque once it is older than their timeout. The recorder compresses and
writes its chunks on a writer thread (logs.recorder ``background``), the loop
thread's timed waits have a 1 ns timer slack, each step's parts are timed
into /run/summary (hil.pacing.PartTimes), and DDMR_HIL_RT_PRIORITY=1-99 runs
the loop thread and the writer thread under SCHED_FIFO where permitted (the
tail of the lateness on a shared machine is preemption: hil.pacing.fifo_priority).

The controller runs as its own OS process (``ProcessTransport``) or, for
sweeps and for the equivalence test, called in this process through the same
frame and MAVLink encodings (``InProcessTransport``): both give bit-identical
torques and states. A controller started elsewhere (``ddmr-hil plant``) is
driven over the same bus and pose link by ``ExternalTransport``.

When the controller dies or stops answering, the runner keeps stepping the
plant for ``SAFE_STOP_S`` of sim time with no command (the drives time out and
zero the torque), records it, closes the log and reports the cause.
"""
from __future__ import annotations

import gc
import json
import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import can
import orjson

from ddmr_errors import RunFailedError
from hil import package_version
from hil.bus_guard import CONFLICTING_COMMAND, FOREIGN_SENDER, FOREIGN_SYNC, BusGuard
from hil.controller_launch import EarlyController, mark as _mark, open_sim_bus, resolve_bus, spawn_controller
from hil.canbus.unix_socket import BrokerLostError
from hil.faults import FrameInjector, link_changes, process_actions
from hil.frames import SYNC_ID, TORQUE_ID, Decoded, FrameCodec, dbc_sha256
from hil.node import ControllerNode, Pose, build_controller
from hil.outdir import lock_out_dir
from hil.pacing import (Lateness, Pacer, PartTimes, fifo_priority, priority_setting, restore_scheduling,
                        timer_slack)
from hil.scenario import DEFAULT_BUS, Scenario
from hil.sim import Rows, SimSide, StepOut, dict_rows
from logs.topics import (BUS_DROPS, CAN_PREFIX, CAN_RAW, CONTROLLER_STATE, DRIVE_STATUS, EVENTS, MAVLINK_ODOMETRY,
                         PLANT_STATE, READY, REFERENCE, RUN_SUMMARY, SCHEMA_VERSION, can_topic)

Record = Callable[[str, float, dict], None]
SAFE_STOP_S = 1.0  # s of sim time recorded after a controller failure
START_TIMEOUT_S = 60.0  # wall s a controller may take to come up (or, external, to answer step 0)
# An external controller (``ddmr-hil plant``) may join the bus after the plant's first
# step went out (CAN keeps no history for late joiners): step 0 is sent again this often
# until it is answered, for up to the start timeout.
FIRST_STEP_RESEND_S = 0.5


CPU_ENV = "DDMR_HIL_CPU"  # lockstep CPU pinning: "auto" (default), "off", or a CPU number


def _current_cpu() -> int | None:
    """The CPU this process last ran on (/proc/self/stat field 39), or None."""
    try:
        stat = Path("/proc/self/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[36])
    except (OSError, ValueError, IndexError):
        return None


def choose_cpu(setting: str | int | None) -> int | None:
    """The one CPU a lockstep run's processes share, or None for no pinning.

    In lockstep the sim side, the controller process and the bus broker run one after
    another; on one CPU a hand-over is a wake-up on the same core (a socketpair round trip
    ~4 us here) instead of a cross-core one (~120 us). setting: None (the DDMR_HIL_CPU
    variable, default "auto"), "auto" (the CPU this process runs on now, so parallel runs
    of a pool spread as the scheduler placed them), "off" / "none", or a CPU number.
    """
    if setting is None:
        setting = os.environ.get(CPU_ENV, "auto") or "auto"
    if not hasattr(os, "sched_setaffinity"):
        return None
    text = str(setting).strip().lower()
    if text in ("off", "none", "no", "false"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    if text == "auto":
        cpu = _current_cpu()
        return cpu if cpu in allowed else allowed[os.getpid() % len(allowed)]
    try:
        cpu = int(text)
    except ValueError:
        raise ValueError(f"{CPU_ENV}={setting!r}: must be auto, off or a CPU number") from None
    if cpu not in allowed:
        raise ValueError(f"{CPU_ENV}={setting!r}: CPU {cpu} is not one this process may use "
                         f"({', '.join(map(str, allowed))})")
    return cpu


class _Pinned:
    """This process (its stepping thread), the controller process and the bus broker on one
    CPU once all are up (they start in parallel, on every CPU); this thread's previous mask
    back at the end (a sweep or test process runs on). A controller process started later
    (a restart fault) inherits the mask."""

    def __init__(self, cpu: int | None):
        self.cpu = cpu
        self._before: set[int] | None = None

    def apply(self, pids: list[int]) -> None:
        if self.cpu is None:
            return
        self._before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {self.cpu})
        for pid in pids:
            try:
                os.sched_setaffinity(pid, {self.cpu})
            except OSError:  # gone already: the run will say so
                pass

    def describe(self) -> str:
        return "off" if self.cpu is None else str(self.cpu)

    def others(self) -> set[int] | None:
        """The CPUs this process could use before the pinning, but the run's one (None: not pinned)."""
        if self.cpu is None or self._before is None:
            return None
        return self._before - {self.cpu}

    def restore(self) -> None:
        if self._before is not None:
            try:
                os.sched_setaffinity(0, self._before)
            except OSError:
                pass
            self._before = None


class RunProbe:
    """A profiler's hook into a run (``run_scenario(probe=...)``); every method is a no-op.

    The runner names the callables that make up each part of a step (probe_points) and
    hands each to ``wrap`` before the run builds its objects; the parts that exist only
    once the transport is up (the bus, the pose sender, the FMU's doStep) follow after its
    start. A point whose name the code no longer has is an error here, not a part that
    silently drops out of a profile (tests/test_runner_probe.py resolves every point).
    """

    def wrap(self, owner: Any, attr: str, part: str, *, absorb: bool = False, cpu: bool = False) -> None:
        """Time owner.attr (a class's own method, a module's function or an instance's
        attribute) as part of `part`; absorb: charge everything under the call to it; cpu:
        also measure this process's CPU inside the call."""

    def loop_started(self, transport: Any) -> None:
        """The transport is up: the first step comes next (start-up ends here)."""

    def loop_ended(self, transport: Any) -> None:
        """The last step is done; the transport is about to close."""

    def unwrap(self) -> None:
        """The run is over: put back what wrap replaced."""


def probe_points(in_process: bool) -> list[tuple[Any, str, str, dict[str, bool]]]:
    """(owner, attribute, part, options) of every callable of a step's parts.

    Parts: fmu, can_codec, sim_side, pose_codec, controller_node, controller_law, recording,
    frame_log, runner_glue, telemetry, and startup (absorbing: what the run does before its
    first step). bench/bench_stack.py documents what each covers.
    """
    import controller.base as cbase
    import hil.faults as faults
    from hil.mavlink.pose_link import PoseCodec
    from logs.recorder import Recorder
    from plant_fmu.plant import Plant

    this = sys.modules[__name__]
    absorb = {"absorb": True}
    pts: list[tuple[Any, str, str, dict[str, bool]]] = [(Plant, "step", "fmu", {}), (Plant, "outputs", "fmu", {})]
    pts += [(FrameCodec, n, "can_codec", {}) for n in ("encode", "decode", "sync", "torque_command", "wheel_feedback")]
    pts += [(SimSide, n, "sim_side", {}) for n in ("outgoing", "incoming", "advance")]
    pts += [(SimSide, "__init__", "startup", absorb), (InProcessTransport, "__init__", "startup", absorb),
            (InProcessTransport, "start", "startup", absorb), (ProcessTransport, "start", "startup", absorb),
            (ExternalTransport, "start", "startup", absorb)]
    pts += [(PoseCodec, n, "pose_codec", {}) for n in ("encode", "decode")]
    if not in_process:  # the pose decoded only for the log
        pts.append((this, "_record_pose", "recording", absorb))
    pts += [(_Deferred, n, "recording", {}) for n in ("record", "flush")]  # held until the wait
    pts += [(ControllerNode, n, "controller_node", {}) for n in ("on_frame", "step", "step_at", "sync_time",
                                                                   "state_record", "state_values")]
    pts += [(cbase.Controller, "step", "controller_law", {}), (Recorder, "write", "recording", {}),
            (_FrameLog, "__call__", "frame_log", absorb), (faults.FrameInjector, "__call__", "runner_glue", {}),
            (InProcessTransport, "exchange", "runner_glue", {}), (_BusTransport, "exchange", "runner_glue", {}),
            (_BusTransport, "_send", "runner_glue", {}), (ProcessTransport, "_drain_telemetry", "telemetry", {})]
    return pts


def _instance_points(sim: SimSide, transport: Any) -> list[tuple[Any, str, str, dict[str, bool]]]:
    """The parts that exist once the run is up: the FMU's doStep, the bus, the pose sender."""
    # the compiled plant step calls doStep inside C, where no probe reaches: a probed run steps
    # through ctypes (the same FMU functions on the same doubles) to time the doStep apart
    sim.plant.use_ctypes_step()
    pts: list[tuple[Any, str, str, dict[str, bool]]] = [(sim.plant, "_do_step", "fmu_dostep", {})]
    if isinstance(transport, _BusTransport):
        cpu = {"cpu": True}
        pts.append((transport.bus, "send", "bus_send", cpu))
        if hasattr(transport.bus, "send_many"):  # the socket bus: a step's frames in one record
            pts.append((transport.bus, "send_many", "bus_send", cpu))
        pts += [(transport.bus, "recv", "bus_wait", cpu), (transport.pose_tx, "send", "pose_send", cpu)]
    return pts


def _install(probe: RunProbe, points) -> None:
    for owner, attr, part, opts in points:
        has = attr in vars(owner) if isinstance(owner, type) else hasattr(owner, attr)
        if not has:
            raise RuntimeError(f"probe point {getattr(owner, '__name__', type(owner).__name__)}.{attr} "
                               "does not exist (renamed?): update hil.runner.probe_points")
        probe.wrap(owner, attr, part, **opts)


class RunError(RuntimeError):
    """A run that could not finish: says what happened and at what sim time.

    frames: what was received from the bus in the failing step, for the log."""

    def __init__(self, message: str, *, sim_time: float | None = None, reason: str = "error",
                 frames: list[can.Message] | None = None):
        self.sim_time, self.reason, self.frames = sim_time, reason, frames or []
        super().__init__(message if sim_time is None else f"{message} (at sim time {sim_time:.3f} s)")


# Faults after which the runner steps the plant on with no command before closing the log.
SAFE_STOP_REASONS = ("controller_died", "controller_hung", FOREIGN_SENDER, CONFLICTING_COMMAND, FOREIGN_SYNC)


@dataclass
class RunResult:
    out_dir: Path | None
    mcap_path: Path | None
    steps: int
    sim_time: float
    wall_time: float
    exit_reason: str
    error: str | None = None
    counts: dict[str, int] = field(default_factory=dict)
    signum: int | None = None  # the signal (SIGINT, SIGTERM) that ended the run, if one did

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("inf")


class _Decodes:
    """Each frame of a step decoded once: the frame log, the runner's answer check, the
    drives and the in-process controller read the same Decoded.

    Keyed by the message object (a fault injector's corrupted copy is a new object, so it
    decodes anew); forgotten at the next step.
    """

    def __init__(self, codec: FrameCodec):
        self._decode = codec.decode
        # (frame, decoded) of this step: a handful, found by identity in a scan (no id() and
        # dict lookup for each of a step's ~7 asks)
        self._memo: list[tuple[can.Message, Decoded | None]] = []

    def __call__(self, msg: can.Message) -> Decoded | None:
        for m, dec in self._memo:
            if m is msg:
                return dec
        dec = self._decode(msg)
        self._memo.append((msg, dec))
        return dec

    def next_step(self) -> None:
        self._memo.clear()


CAN_RAW_FIELDS = ("t", "wall_time", "arbitration_id", "is_extended", "is_fd", "dlc", "data", "sender", "sender_pid",
                  "sender_node", "direction")
CAN_RAW_KINDS = (float, float, int, bool, bool, int, str, str, int, int, str)
ODOMETRY_FIELDS = ("t", "direction", "link", "raw", "time_usec", "x", "y", "psi", "v", "w")
ODOMETRY_KINDS = (float, str, str, str, int, float, float, float, float, float)


class _FrameLog:
    """Records each CAN frame raw and DBC-decoded, as its receiver got it.

    rows: the row writers' factory (hil.sim.Rows; default: dicts to record). codec: the
    FrameCodec behind decode; where its frames are the compiled ones (hil/wire_native.c),
    the compiled frame_rows logs a call's frames with the same values to the same writers
    (its twin: _rows_py, which also takes each frame it leaves, e.g. a frame id first seen)."""

    def __init__(self, record: Record | None, decode: Callable[[can.Message], Decoded | None],
                 guard: BusGuard | None = None, rows: Rows | None = None, codec: FrameCodec | None = None):
        self.record, self.decode, self.guard = record, decode, guard
        self.sent = 0
        self.received = 0
        self._rows = rows or (dict_rows(record) if record is not None else None)
        self._raw: Callable[..., None] | None = None  # made with the first frame (after _Deferred.direct is set)
        self._decoded: dict[str, tuple[tuple[str, ...], Callable[..., None]]] = {}  # frame name -> (signals, writer)
        self._codec = codec
        self._native = None
        if codec is not None and codec.path == "native":
            from hil import wire_native

            mod = wire_native.module()
            self._native = getattr(mod, "frame_rows", None)
        # frame id -> (FrameLayout, decoded writer, frame name), or None for an id the DBC lacks: what
        # frame_rows logs itself
        self._by_id: dict[int, Any] = {}
        # the step's decode memo, which frame_rows fills with the frames it decodes (decoded once a
        # step, as the twin's decode(msg) does): where decode is this codec's _Decodes
        self._memo = (decode._memo if isinstance(decode, _Decodes) and codec is not None
                      and decode._decode == codec.decode else None)

    def _decoded_writer(self, dec: Decoded) -> tuple[tuple[str, ...], Callable[..., None]]:
        names = tuple(dec.signals)
        fields = ("t", *names, "crc_ok", "direction")
        entry = (names, self._rows(can_topic(dec.name), fields, (float,) * (len(names) + 1) + (int, str)))
        self._decoded[dec.name] = entry
        return entry

    def __call__(self, frames: list[can.Message], t: float, sender: str, direction: str) -> None:
        """sender: who sent them as far as the link knows; a received frame whose true
        sender the bus tells (the default bus) is logged as ``foreign`` if not that one."""
        if direction == "tx":
            self.sent += len(frames)
        else:
            self.received += len(frames)
        if self.record is None:
            return
        label = self.guard.label if direction == "rx" and self.guard is not None else None
        raw = self._raw
        if raw is None:
            raw = self._raw = self._rows(CAN_RAW, CAN_RAW_FIELDS, CAN_RAW_KINDS)
        wall = time.time()  # the frames of one call are logged at one wall instant
        native = self._native
        if native is None or frames.__class__ is not list:
            self._rows_py(frames, t, wall, sender, direction, label, raw)
            return
        i, n = 0, len(frames)
        while True:
            i = native(frames, i, t, wall, sender, direction, label, raw, self._by_id, self._memo, Decoded)
            if i >= n:
                return
            self._rows_py(frames[i:i + 1], t, wall, sender, direction, label, raw)
            i += 1

    def _rows_py(self, frames: list[can.Message], t: float, wall: float, sender: str, direction: str,
                 label: Callable[[can.Message, str], str] | None, raw: Callable[..., None]) -> None:
        decoded, decode = self._decoded, self.decode
        for msg in frames:
            node = getattr(msg, "sender", None)  # the bus's word on who sent it, where it knows
            data = msg.data
            raw(t, t, wall, msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_fd), msg.dlc,
                data.hex() if data.__class__ is bytearray else bytes(data).hex(),
                label(msg, sender) if label is not None else sender,
                node.pid if node is not None else 0, node.node_id if node is not None else 0, direction)
            dec = decode(msg)
            if dec is not None:
                signals = dec.signals
                entry = decoded.get(dec.name)
                # every decoder gives a frame's signals in the DBC's order: a writer is made anew
                # only for a frame name first seen (or one whose signal count differs)
                if entry is None or len(entry[0]) != len(signals):
                    entry = self._decoded_writer(dec)
                entry[1](t, t, *map(float, signals.values()), int(dec.crc_ok), direction)
            if self._native is not None and not msg.is_extended_id:
                self._learn(msg.arbitration_id, dec, decoded.get(dec.name) if dec is not None else None)

    def _learn(self, frame_id: int, dec: Decoded | None, entry) -> None:
        """What frame_rows may log itself from now on for this frame id: a compiled layout and the
        writer the twin used for it, or nothing but the raw row for an id the DBC lacks."""
        c = self._codec.codecs.get(frame_id)
        if c is None:
            self._by_id[frame_id] = None
            return
        layout = getattr(c, "layout", None)
        if layout is not None and dec is not None and entry is not None \
                and tuple(layout.names) == entry[0] == tuple(dec.signals):
            self._by_id[frame_id] = (layout, entry[1], dec.name)


def _record_pose(write: Callable[..., None], codec, t: float, buf: bytes):
    """Log the pose frame as sent (raw, for replay) and as the controller decodes it; the
    decoded pose (a PoseSample) back. write: the /mavlink/ODOMETRY row writer (ODOMETRY_FIELDS)."""
    p = codec.decode(buf)
    write(t, t, "tx", "pose", buf.hex(), round(p.t * 1e6), p.x, p.y, p.psi, p.v, p.w)
    return p


class _DictRows:
    """One topic's dict records as row-writer calls, for records whose fields are known only
    from the first one (the controller's state: a baseline leaves some out): while a record
    has exactly the first one's fields, in its order, it goes as a row; else as the dict
    (write()'s checks, and its error for a field the channel does not have)."""

    def __init__(self, topic: str, record: Record, rows: Rows):
        self.topic, self.record, self.rows = topic, record, rows
        self.fields: tuple[str, ...] | None = None
        self.write: Callable[..., None] | None = None

    def __call__(self, t: float, msg: dict) -> None:
        if self.fields is None:
            self.fields = tuple(msg)
            kinds = tuple(map(type, msg.values()))
            if all(k in (float, int, bool, str) for k in kinds):  # else (numpy scalars) write() derives them
                try:
                    self.write = self.rows(self.topic, self.fields, kinds)
                except ValueError:  # the channel is open with other fields or types: write() checks each
                    self.write = None
        if self.write is not None and tuple(msg) == self.fields:
            self.write(t, *msg.values())
        else:
            self.record(self.topic, t, msg)

    def row(self, t: float, fields: tuple[str, ...], values: Sequence[Any]) -> None:
        """The record dict(zip(fields, values)), without making the dict when it goes as a row."""
        if self.write is not None and fields == self.fields:
            self.write(t, *values)
        else:
            self(t, dict(zip(fields, values)))


def _state_values(line: bytes) -> list[Any]:
    """The values of a compact /controller/state line ``[t, *values]``; null (orjson's
    non-finite float) back to NaN, as it was sent."""
    values = orjson.loads(line)
    if None in values:
        values = [math.nan if v is None else v for v in values]
    return values


def _expected_answers(decode: Callable[[can.Message], Decoded | None], frames: list[can.Message],
                      newest: int | None, step_modulo: int) -> tuple[list[int], int | None]:
    """Step echoes of the TorqueCommands that answer the Syncs among frames, and the newest
    step sent. A Sync older than one sent before (a delayed frame) gets no answer: the
    controller ignores Syncs from the past. decode: the runner's (each frame decoded once)."""
    out = []
    for m in frames:
        if m.arbitration_id == SYNC_ID:
            step = int(decode(m).signals["step"])
            if newest is None or step > newest or step == 0:
                out.append(step % step_modulo)
                newest = step
    return out, newest


class InProcessTransport:
    """The controller node called directly, through the same frame and pose encodings."""

    name = "in-process"

    def __init__(self, scenario: Scenario, record: Record, rows: Rows | None = None):
        from hil.mavlink import PoseCodec

        self.sc = scenario
        self.pose_codec = PoseCodec()
        self.decode: Callable[[can.Message], Decoded | None] = FrameCodec().decode  # the runner's, per step
        self.record = record
        rows = rows or dict_rows(record)
        self._odometry = rows(MAVLINK_ODOMETRY, ODOMETRY_FIELDS, ODOMETRY_KINDS)
        self._state = _DictRows(CONTROLLER_STATE, record, rows)
        self.node: ControllerNode | None = None
        self._pose: Pose | None = None

    def start(self) -> None:
        ctrl = build_controller(self.sc.controller_name, self.sc.controller_settings, self.sc.trajectory,
                                self.sc.control_period)
        self.node = ControllerNode(ctrl, armed=True, stale_after=self.sc.drive_timeout)

    def fault(self, action: str, t: float) -> None:
        if action == "restart":
            self.start()
        elif action == "kill":
            raise RunError("controller killed by fault injection", sim_time=t, reason="controller_died")
        else:
            raise RunError("controller hung by fault injection", sim_time=t, reason="controller_hung")

    def exchange(self, so: StepOut, frames: list[can.Message], send_pose: bool,
                 while_waiting: Callable[[], None] = lambda: None) -> list[can.Message]:
        while_waiting()
        self._pose = None
        if send_pose:
            buf = self.pose_codec.encode(so.t, so.pose.x, so.pose.y, so.pose.psi, so.pose.v, so.pose.w)
            p = _record_pose(self._odometry, self.pose_codec, so.t, buf)
            self._pose = Pose(p.t, p.x, p.y, p.psi, p.v, p.w)
        answers = []
        for m in frames:
            dec = self.decode(m)
            if dec is None:
                continue
            cmd = self.node.on_frame(dec, self._pose_for)
            if cmd is not None:  # the record state_record() makes, as its values: no dict a step
                fields, values = self.node.state_values()
                self._state.row(self.node.t, fields, values)
                answers.append(cmd)
        return answers

    exchange_realtime = None  # in-process runs are lockstep only

    def _pose_for(self, t: float) -> Pose | None:
        return self._pose if self._pose is not None and abs(self._pose.t - t) < 1e-7 else None

    def close(self) -> None:
        pass


def _drop_watch(bus):
    """Frames a SocketCAN receive queue dropped; a bus that cannot count them (the lossless
    socket: bus) has no watch, so no per-step check that can only say None."""
    from hil.canbus.socketcan_rx import DropWatch

    watch = DropWatch(bus, "sim")
    return watch if watch.counting else None


class _BusTransport:
    """The controller on a real python-can bus and a MAVLink pose link, as seen from here:
    what a controller process this runner starts (ProcessTransport) and one started
    elsewhere (ExternalTransport) share: the step's frames and pose sent, the wait for the
    answer, the bus's drop counts. launch() opens the bus; start() makes the pose link."""

    name = "bus"
    who = "controller"  # what stopped answering, in the error that says so

    def __init__(self, scenario: Scenario, record: Record, *, bus: str, start_timeout: float = START_TIMEOUT_S,
                 guard: BusGuard | None = None, rows: Rows | None = None):
        from hil.mavlink import PoseCodec

        self.sc, self.record = scenario, record
        self._odometry = (rows or dict_rows(record))(MAVLINK_ODOMETRY, ODOMETRY_FIELDS, ODOMETRY_KINDS)
        self.guard = guard
        self.bus_spec = bus
        self.start_timeout = start_timeout
        self.bus = None
        self.pose_tx = None
        self._answered = False  # the controller has answered a step of this run
        self._newest_sent: int | None = None  # the newest step whose Sync went out
        self.stalls = 0  # stall events the controller reported (real time)
        self.parts: PartTimes | None = None  # real time: exchange_realtime's parts timed (hil.pacing)
        codec = FrameCodec()
        self.decode: Callable[[can.Message], Decoded | None] = codec.decode  # the runner's, per step
        self.step_modulo = codec.step_modulo
        self.pose_codec = PoseCodec()
        self._drops = None
        self._t_last = 0.0
        self.end_time = 0.0  # set by run_scenario before close(): the sim time the run ended at

    def launch(self) -> None:
        """Open the bus (once)."""
        if self.bus is None:
            self.bus = open_sim_bus(self.bus_spec)
            self._drops = _drop_watch(self.bus)

    def _answer_wait(self) -> tuple[float, float]:
        """(s to wait for the answers to the step just sent, s after which to send it again)."""
        return self.sc.answer_timeout, math.inf

    def _check_alive(self, t: float) -> None:
        """Raise RunError if the controller is known dead; here nothing tells."""

    def _drain_telemetry(self, t: float, *, states: int) -> None:
        """Record the controller's telemetry, where it sends any (a process this runner started)."""

    # -- per step ---------------------------------------------------------
    def _send(self, so: StepOut, frames: list[can.Message], send_pose: bool) -> None:
        if send_pose:
            buf = self.pose_tx.send(so.t, so.pose.x, so.pose.y, so.pose.psi, so.pose.v, so.pose.w)
            _record_pose(self._odometry, self.pose_codec, so.t, buf)
        send_many = getattr(self.bus, "send_many", None)
        if send_many is not None and len(frames) > 1:
            send_many(frames)  # the step's frames back to back: one broker hop, not one per frame
        else:
            for m in frames:
                self.bus.send(m)

    def exchange(self, so: StepOut, frames: list[can.Message], send_pose: bool,
                 while_waiting: Callable[[], None] = lambda: None) -> list[can.Message]:
        self._send(so, frames, send_pose)
        while_waiting()  # the sim side's bookkeeping overlaps the controller's step
        self._check_drops(so.t)
        expected, self._newest_sent = _expected_answers(self.decode, frames, self._newest_sent, self.step_modulo)
        got: list[can.Message] = []
        wait, resend_every = self._answer_wait()
        now = time.monotonic()
        deadline, resend_at = now + wait, now + resend_every
        guard, decode, recv = self.guard, self.decode, self.bus.recv
        while expected:
            if now >= resend_at:
                self.record(EVENTS, so.t, {"t": so.t, "kind": "resend",
                                           "detail": f"step {so.step} sent again: no controller has answered yet"})
                self._send(so, frames, send_pose)
                while_waiting()  # the copies are logged as sent, like the first
                resend_at = now + resend_every
            left = (deadline if deadline < resend_at else resend_at) - now
            msg = recv(timeout=0.5 if left > 0.5 else left if left > 0.0 else 0.0)
            if msg is not None:
                got.append(msg)
                fault = guard.check(msg, so.step) if guard is not None else None
                if fault is not None:
                    raise RunError(f"{fault.kind.replace('_', ' ')}: {fault.detail}", sim_time=so.t,
                                   reason=fault.kind, frames=got)
                if msg.arbitration_id == TORQUE_ID and (dec := decode(msg)) is not None \
                        and dec.signals["step"] == expected[0]:
                    expected.pop(0)
                    self._answered = True
                    self._drain_telemetry(so.t, states=1)
                if expected:
                    now = time.monotonic()
                continue
            self._check_alive(so.t)
            now = time.monotonic()
            if now > deadline:
                raise RunError(f"{self.who} stopped answering: no TorqueCommand "
                               f"for step {so.step} within {wait:g} s", sim_time=so.t,
                               reason="controller_hung")
        return got

    def exchange_realtime(self, so: StepOut, frames: list[can.Message], send_pose: bool,
                          until: float, while_waiting: Callable[[], None] = lambda: None) -> list[can.Message]:
        parts = self.parts
        if parts is not None:
            t0 = time.perf_counter_ns()
        self._send(so, frames, send_pose)
        if parts is not None:
            t1 = time.perf_counter_ns()
            parts.add("send", t1 - t0)
        while_waiting()
        if parts is not None:
            parts.add("while_waiting", time.perf_counter_ns() - t1)
        got = []
        while True:
            called = time.monotonic()
            msg = self.bus.recv(timeout=max(0.0, until - called))
            if msg is None:
                break
            got.append(msg)
        if parts is not None:
            t2 = time.perf_counter_ns()
            # the last wait's wake-up: how long after its timeout (the window's end, or its call
            # if the window was over already) the wait gave up
            parts.add("window_overrun", round((time.monotonic() - max(until, called)) * 1e9))
        self._check_alive(so.t)
        self._drain_telemetry(so.t, states=0)
        self._check_drops(so.t)
        if parts is not None:
            parts.add("after_window", time.perf_counter_ns() - t2)
        return got

    def _check_drops(self, t: float) -> None:
        self._t_last = t
        drop = self._drops.check(t) if self._drops is not None else None
        if drop is not None:
            self.record(EVENTS, t, drop[0])
            self.record(BUS_DROPS, t, drop[1])

    def close(self) -> None:
        if self.pose_tx is not None:
            self.pose_tx.close()
        if self.bus is not None:
            self._check_drops(max(self._t_last, self.end_time))  # drops after the last frame received count too
            self.bus.shutdown()


class ProcessTransport(_BusTransport):
    """The controller as its own OS process, started by this runner: its telemetry comes
    back on a pipe and is recorded; process faults (kill, hang, restart) act on it."""

    name = "process"
    who = "controller process"

    def __init__(self, scenario: Scenario, record: Record, *, bus: str, gcs: str | None,
                 scenario_path: Path | None, start_timeout: float = START_TIMEOUT_S,
                 guard: BusGuard | None = None, record_late: Record | None = None, rows: Rows | None = None):
        super().__init__(scenario, record, bus=bus, start_timeout=start_timeout, guard=guard, rows=rows)
        self.record_late = record_late or record  # for the controller's telemetry (see _Deferred.record_late)
        self.late_rows: Rows | None = None  # its rows (_Deferred.late_row_writer), set with record_late
        self._late_state: _DictRows | None = None
        self.gcs = gcs
        self.scenario_path = scenario_path
        self.proc: subprocess.Popen | None = None
        self._tele_fd: int | None = None
        self._launched = False  # launch() spawned the process; start() waits for it
        self._buf = b""
        self._state_fields: tuple[str, ...] = ()  # of the last /controller/state object line (see _parse)

    # -- start-up and process faults ----------------------------------------
    def launch(self) -> None:
        """Open the bus and spawn the controller process without waiting for it: its start-up
        (interpreter, imports, bus join) overlaps the runner's own (FMU load, recorder).
        start() then waits for its /ready line."""
        super().launch()
        if self.proc is not None:
            return
        self.proc, self._tele_fd = spawn_controller(self.scenario_path, self.bus_spec, self.gcs)
        _mark("controller_spawned")
        self._buf = b""
        self._launched = True

    def adopt(self, early: EarlyController) -> None:
        """Take over a controller process spawned before this runner was imported (ddmr-hil run)."""
        self.bus, self.proc, self._tele_fd = early.take()
        self._drops = _drop_watch(self.bus)
        self._buf = b""
        self._launched = True

    def start(self) -> None:
        from hil.mavlink import PoseSender

        if not self._launched:
            self.launch()
        self._launched = False  # a restart (fault) launches again
        if self.guard is not None:  # set after launch(): the runner's guard exists once the sim side does
            self.guard.controller_started(self.proc.pid)
        _mark("waiting_for_controller")
        ready = self._read_record(self.start_timeout, waiting_for="start-up")
        if ready["topic"] != READY:
            raise RunError(f"controller process sent {ready['topic']} before {READY}")
        _mark("controller_ready")
        if self.pose_tx is not None:
            self.pose_tx.close()
        self.pose_tx = PoseSender(ready["msg"]["pose_url"].replace("udpin:", "udpout:"))

    def fault(self, action: str, t: float) -> None:
        if action == "kill":
            self.proc.send_signal(signal.SIGKILL)
        elif action == "hang":
            self.proc.send_signal(signal.SIGSTOP)
        else:  # restart: a fresh process on the same bus
            self._stop_process()
            self.start()

    # -- the controller's telemetry pipe ----------------------------------
    def _check_alive(self, t: float) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            err = self._stderr_tail()
            raise RunError(f"controller process exited with status {self.proc.returncode}" + (f": {err}" if err else ""),
                           sim_time=t, reason="controller_died")

    def _stderr_tail(self) -> str:
        try:
            data = self.proc.stderr.read() if self.proc.stderr else b""
        except Exception:
            data = b""
        lines = data.decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else ""

    def _read_record(self, timeout: float, *, waiting_for: str, t: float | None = None) -> dict[str, Any]:
        return self._parse(self._read_line(timeout, waiting_for=waiting_for, t=t))

    def _read_line(self, timeout: float, *, waiting_for: str, t: float | None = None) -> bytes:
        """The next telemetry line (the pipe is non-blocking: see launch)."""
        deadline = None
        while b"\n" not in self._buf:
            try:
                # what the pipe holds, without a select first: in a step the line is there already
                # (the controller writes it before its TorqueCommand)
                chunk = os.read(self._tele_fd, 1 << 16)
            except BlockingIOError:
                if deadline is None:
                    deadline = time.monotonic() + timeout
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RunError(f"controller process silent during {waiting_for} for {timeout} s", sim_time=t,
                                   reason="controller_hung") from None
                ready, _, _ = select.select([self._tele_fd], [], [], min(left, 0.5))
                if not ready and self.proc.poll() is not None:
                    self._check_alive(t if t is not None else 0.0)
                continue
            if not chunk:
                self.proc.wait(timeout=5)
                self._check_alive(t if t is not None else 0.0)
                raise RunError("controller process closed its telemetry", sim_time=t, reason="controller_died")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line

    def _parse(self, line: bytes) -> dict[str, Any]:
        """One telemetry line as its record {"topic", "t", "msg"} (orjson.JSONDecodeError if cut)."""
        if line[:1] == b"[":  # a /controller/state in the fields of the last object line of the topic
            values = _state_values(line)
            return {"topic": CONTROLLER_STATE, "t": values[0], "msg": dict(zip(self._state_fields, values[1:]))}
        rec = orjson.loads(line)
        # orjson writes a non-finite float as null: it comes back as NaN, as it was sent
        msg = rec.get("msg")
        if msg and None in msg.values():
            rec["msg"] = msg = {k: math.nan if v is None else v for k, v in msg.items()}
        if rec.get("topic") == CONTROLLER_STATE:
            self._state_fields = tuple(msg)
        return rec

    def _drain_telemetry(self, t: float, *, states: int) -> None:
        """Record the controller's telemetry: at least `states` state records, then what is there.

        After a lockstep step's state (states > 0) only what the reads brought is taken, with no
        select for more: the controller writes a step's telemetry in one write before its
        TorqueCommand, so what it writes after comes with the next step's (one system call a
        step less; the pipe keeps the order)."""
        if self._tele_fd is None:
            return
        stepped = states > 0
        if states == 1 and not self._buf and self._late_state is not None:
            # the usual lockstep step: the pipe holds the step's state line alone, taken in one read
            try:
                chunk = os.read(self._tele_fd, 1 << 16)
            except BlockingIOError:
                chunk = b""  # not there yet: the general path below waits for it
            if chunk[:1] == b"[" and chunk.find(b"\n") == len(chunk) - 1:
                values = _state_values(chunk)  # the newline is JSON whitespace
                self._late_state.row(values[0], self._state_fields, values[1:])
                return
            self._buf = chunk  # more (or less) than that line: line by line below
        while True:
            if states <= 0 and b"\n" not in self._buf:
                if stepped:
                    return
                ready, _, _ = select.select([self._tele_fd], [], [], 0)
                if not ready:
                    return
            line = self._read_line(self.sc.answer_timeout, waiting_for="a step", t=t)
            if line[:1] == b"[" and self._late_state is not None:  # the step's state, as a row at once
                values = _state_values(line)
                self._late_state.row(values[0], self._state_fields, values[1:])
                states -= 1
                continue
            rec = self._parse(line)
            self._take(rec)
            if rec["topic"] == CONTROLLER_STATE:
                states -= 1

    def _take(self, rec: dict[str, Any]) -> None:
        """Record one telemetry record of the controller. One stamped before what the log holds
        on its topic (the controller answered another sim side's Sync, or the run stopped at a
        fault meanwhile) is dropped and counted, not a crash of the recorder."""
        topic, t = rec["topic"], rec["t"]
        if topic == CONTROLLER_STATE and self.late_rows is not None:  # one a step: as a row
            if self._late_state is None:
                self._late_state = _DictRows(topic, self.record_late, self.late_rows)
            self._late_state(t, rec["msg"])
            return
        if topic == EVENTS and rec["msg"].get("kind") == "stall":
            self.stalls += 1
        self.record_late(topic, t, rec["msg"])

    def _stop_process(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)  # a hung (stopped) process must run to end
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._tele_fd is not None:
            self._record_rest()
            try:
                os.close(self._tele_fd)
            except OSError:
                pass
            self._tele_fd = None
        if self.proc is not None and self.proc.stderr:
            self.proc.stderr.close()
        self.proc = None

    def _record_rest(self) -> None:
        """The telemetry still in the pipe after the process ended (its summary), recorded."""
        try:
            while True:
                ready, _, _ = select.select([self._tele_fd], [], [], 0)
                chunk = os.read(self._tele_fd, 1 << 16) if ready else b""
                if not chunk:
                    break
                self._buf += chunk
        except OSError:
            pass
        *lines, self._buf = self._buf.split(b"\n")
        for line in lines:
            try:
                rec = self._parse(line)
            except orjson.JSONDecodeError:  # a line cut by a killed process
                continue
            if rec["topic"] == BUS_DROPS or (rec["topic"] == EVENTS and rec["msg"].get("kind") == "bus_drop"):
                # the controller's last drop count, read as it ended: logged when the run ends, since a
                # safe stop may have logged later events meanwhile (a late record would not be kept)
                rec["t"] = rec["msg"]["t"] = max(rec["t"], self.end_time)
            self._take(rec)

    def close(self) -> None:
        self._stop_process()
        super().close()


class ExternalTransport(_BusTransport):
    """A controller started elsewhere (``ddmr-hil plant``: another process, a C controller,
    an ECU on a real bus): nothing is spawned, the pose goes to ``pose_url``. It may join the
    bus after the first step went out (CAN keeps no history for late joiners), so that step
    is sent again every FIRST_STEP_RESEND_S until answered, for up to the start timeout."""

    def __init__(self, scenario: Scenario, record: Record, *, bus: str, pose_url: str,
                 start_timeout: float = START_TIMEOUT_S, guard: BusGuard | None = None, rows: Rows | None = None):
        super().__init__(scenario, record, bus=bus, start_timeout=start_timeout, guard=guard, rows=rows)
        self.pose_url = pose_url
        self.name = f"external controller on {bus}"

    def start(self) -> None:
        from hil.mavlink import PoseSender

        self.launch()
        if self.guard is not None:
            self.guard.controller_started(None)  # no process of ours: the bus's senders tell
        self.pose_tx = PoseSender(self.pose_url)

    def fault(self, action: str, t: float) -> None:
        raise RunError(f"process fault {action!r} needs a controller process the runner started", sim_time=t)

    def _answer_wait(self) -> tuple[float, float]:
        if self._answered:
            return super()._answer_wait()
        return self.start_timeout, FIRST_STEP_RESEND_S


def _fractional_operator(scenario: Scenario) -> str:
    """The D^alpha operator the scenario's controller uses, as one line (controller.fractional)."""
    from controller.fractional import operator_summary
    from controller.settings import SCHEMAS

    try:
        settings = SCHEMAS[scenario.controller_name].parse(scenario.controller_settings)
    except Exception:  # a plugin's schema the runner cannot read: the run still records
        return "unknown"
    return operator_summary(settings, scenario.control_period)


def run_scenario(scenario: Scenario, *, out_dir: str | Path | None = None, in_process: bool = False,
                 gcs: str | None = None, record: bool = True, progress: bool = False,
                 report: bool = False, mode: str | None = None, external_pose_url: str | None = None,
                 cpu: str | int | None = None, probe: RunProbe | None = None,
                 sinks: Sequence[Any] = (), early: EarlyController | None = None) -> RunResult:
    """Run one scenario; writes out_dir/run.mcap (and report.html with report=True).

    sinks: live copies of the log (logs.recorder.Recorder's sinks, e.g. hil.foxglove_live.FoxgloveLive).

    external_pose_url: drive a controller started elsewhere (``ddmr-hil plant``) on the
    scenario's bus instead of spawning one; the pose is sent to that MAVLink URL.
    cpu: a lockstep run with a controller process puts this process, the bus broker and
    the controller process on one CPU (see choose_cpu; None: the DDMR_HIL_CPU variable,
    default auto; "off": no pinning); recorded in the run metadata as cpu_affinity.
    probe: a profiler's hook (RunProbe): the parts of a step to time, the loop's start and end.
    out_dir is made, and locked while the run writes it: a second run given the same
    folder meanwhile is refused (OutDirError, exit 2) instead of writing over the first.
    early: the controller process already spawned for this scenario and out_dir
    (hil.controller_launch.EarlyController, with the folder's lock): taken over, not spawned again.
    """
    if early is not None and (in_process or external_pose_url is not None or out_dir is None
                              or Path(out_dir) / "scenario.toml" != early.scenario_path
                              or (mode or scenario.mode) != early.mode):
        raise ValueError("run_scenario: early= is a controller process spawned for this run's scenario and out_dir")
    lock = early.take_lock() if early is not None else lock_out_dir(out_dir) if out_dir is not None else None
    try:
        if probe is not None:
            _install(probe, probe_points(in_process))
        try:
            return _run_scenario(scenario, out_dir=out_dir, in_process=in_process, gcs=gcs, record=record,
                                 progress=progress, report=report, mode=mode, external_pose_url=external_pose_url,
                                 cpu=cpu, probe=probe, sinks=sinks, early=early)
        finally:
            if probe is not None:
                probe.unwrap()
    finally:
        if lock is not None:
            lock.release()


def _run_scenario(scenario: Scenario, *, out_dir: str | Path | None, in_process: bool, gcs: str | None, record: bool,
                  progress: bool, report: bool, mode: str | None, external_pose_url: str | None,
                  cpu: str | int | None, probe: RunProbe | None, sinks: Sequence[Any] = (),
                  early: EarlyController | None = None) -> RunResult:
    from logs.recorder import Recorder
    from logs.scene import FoxgloveTopics

    mode = mode or scenario.mode
    out = Path(out_dir) if out_dir is not None else None
    recorder = None
    mcap_path = None
    spawned = not in_process and external_pose_url is None  # the controller is a process this run starts
    bus = (early.bus_spec if early is not None else resolve_bus(scenario.bus) if external_pose_url is None
           else scenario.bus)
    transport_name = ("in-process" if in_process else f"external controller on {bus}" if external_pose_url
                      else f"process on {bus}")
    rt_wanted = priority_setting() if mode == "realtime" else 0  # bad input before anything starts
    if record and out is not None:
        mcap_path = out / "run.mcap"
        settings = {"controller": scenario.controller, "trajectory": scenario.trajectory, "plant": scenario.plant_params(),
                    "noise": scenario.noise, "disturbance": scenario.disturbance, "control_period": scenario.control_period,
                    "duration": scenario.duration, "drive_timeout": scenario.drive_timeout}
        # real time: zstd and the file writes on the recorder's writer thread, never in a step
        # (a chunk's took up to 1.4 ms inside the receive window at 1 kHz)
        recorder = Recorder(mcap_path, attachments={"scenario.toml": scenario.text,
                                                    "settings.json": json.dumps(settings, indent=2)}, sinks=sinks,
                            background=mode == "realtime")
    deferred = _Deferred(FoxgloveTopics(recorder) if recorder is not None else None)  # + Foxglove's 3D topics
    rec: Record = deferred.record

    sim = None
    transport = None
    looping = False
    pinned = _Pinned(None)
    lateness: Lateness | None = None  # real time only
    pacer: Pacer | None = None
    parts: PartTimes | None = None  # real time: each step's parts timed, for /run/summary
    slack_before: int | None = None  # real time: this thread's timer slack before the loop
    sched_before: tuple[int, int] | None = None  # real time: its scheduling before (DDMR_HIL_RT_PRIORITY)
    writer_sched: tuple[int, tuple[int, int] | None] | None = None  # the recorder's writer thread's: (id, before)
    rt_priority = 0
    ahead = None  # the report's writer, started ahead (hil.report_ahead)
    frozen = False  # the GC's generations frozen for a real-time loop
    tmp_scenario: Path | None = None
    stop = _Stop().install()
    k = 0
    t0 = time.perf_counter()
    exit_reason = "completed"
    error: str | None = None
    codec = FrameCodec()
    decode = _Decodes(codec)
    rows: Rows = deferred.row_writer
    frame_log = _FrameLog(rec if recorder is not None else None, decode, rows=rows if recorder is not None else None,
                          codec=codec)
    faults = scenario.faults
    if faults.frames:
        to_controller = FrameInjector(faults, rec, "to_controller")
        to_drives = FrameInjector(faults, rec, "to_drives")
    else:  # no frame faults: the frames pass as they are (no per-step pass through an idle injector)
        to_controller = to_drives = _pass_frames
    try:
        if spawned and mode != "realtime":
            pinned = _Pinned(choose_cpu(cpu))
        # lockstep on one CPU, or in this process: no wait for the held rows to overlap
        deferred.direct = pinned.cpu is not None or in_process
        if spawned:
            if early is not None:  # spawned before this module was imported: its start-up is well on
                spath, gcs = early.scenario_path, early.gcs
            elif out is not None:  # the controller process starts while this one loads the FMU
                spath = out / "scenario.toml"
            else:  # a file the controller process reads; removed when the run ends
                fd, name = tempfile.mkstemp(suffix=".toml")
                os.close(fd)
                spath = tmp_scenario = Path(name)
            if early is None:
                # the controller waits for each step's pose in lockstep only: it must know the mode run here
                spath.write_text(scenario.text if mode == scenario.mode else scenario.with_overrides(mode=mode).text)
            transport = ProcessTransport(scenario, rec, bus=bus, gcs=gcs, scenario_path=spath, rows=rows)
            if early is not None:
                transport.adopt(early)
            else:
                transport.launch()
        sim = SimSide(scenario, rec, codec=codec, rows=rows)
        if recorder is not None:
            recorder.add_metadata("scenario", {"path": str(scenario.path), "name": scenario.name, "toml": scenario.text})
            recorder.add_metadata("run", {"version": package_version(), "controller": scenario.controller_name,
                                          "fractional_operator": _fractional_operator(scenario),
                                          "bus": "in-process" if in_process else bus, "mode": mode,
                                          "transport": transport_name, "fmu_sha256": sim.plant.fmu_sha256,
                                          "dbc_sha256": dbc_sha256(), "schema_version": str(SCHEMA_VERSION),
                                          # which ran: the frame codec (native, generated, cantools), the plant
                                          # step, the sim side's step (native: wire_native's sim_outgoing and
                                          # sim_rows), the recorder's rows (native: logs._row_native; python: its twin)
                                          "wire_codec": codec.path, "plant_step": sim.plant.step_path,
                                          "sim_step": sim.step_path,
                                          "record_rows": "native" if recorder.native else "python",
                                          "control_period": repr(scenario.control_period),
                                          "cpu_affinity": pinned.describe()})
        guard = frame_log.guard = sim.guard
        guard.decode = decode  # the guard reads the step's frames decoded once, as the rest does
        if in_process:
            transport = InProcessTransport(scenario, rec, rows)
        elif external_pose_url is not None:
            transport = ExternalTransport(scenario, rec, bus=bus, pose_url=external_pose_url, guard=guard, rows=rows)
        else:  # launched above
            transport.guard, transport.record_late = guard, deferred.record_late
            transport.late_rows = deferred.late_row_writer
        realtime = mode == "realtime" and transport.exchange_realtime is not None
        transport.decode = decode
        with stop.interruptible():  # waiting for the controller to start: a signal ends it at once
            transport.start()
        if pinned.cpu is not None:
            # the broker too when it is this run's own (the default bus: a fresh channel)
            own_broker = getattr(transport.bus, "broker_pid", None) if scenario.bus == DEFAULT_BUS else None
            pinned.apply([p for p in (getattr(transport.proc, "pid", None), own_broker) if p])
        if probe is not None:
            _install(probe, _instance_points(sim, transport))
            probe.loop_started(transport)
        if report and mcap_path is not None and not realtime:
            from hil.report_ahead import ReportAhead

            ahead = ReportAhead()  # its imports run on another CPU while this run steps
            ahead.start(pinned.others())
        looping = True
        steps = scenario.steps
        bar = _progress(progress, steps, scenario.name)
        wall0 = time.monotonic()
        if realtime:
            lateness = Lateness(wall0, scenario.control_period / scenario.speed)
            parts = PartTimes(("wake", "spin", "send", "while_waiting", "record_flush", "window_overrun",
                               "after_window", "step_work"))
            pacer = Pacer(wall0, scenario.control_period / scenario.speed, parts=parts)
            transport.parts = parts
            slack_before = timer_slack(1)  # the sleeps and the windows' ends wake when asked (hil.pacing)
            sched_before, rt_priority = fifo_priority(rt_wanted)  # opt-in: SCHED_FIFO for this thread (hil.pacing)
            writer_id = recorder.writer_thread_id if recorder is not None else None
            if rt_priority and writer_id is not None:
                # the writer thread too: a neighbour preempting it while it holds the GIL held the loop
                # (a priority inversion: the loop waited for the GIL up to ms after each timed wait)
                writer_sched = (writer_id, fifo_priority(rt_priority, writer_id)[0])
        t_prev = -1.0
        if realtime:
            # start-up's objects (imports, FMU, codecs: ~10^5) out of the cyclic GC's reach for the
            # loop: a full collection there would walk them all (tens of ms; the first gen-1 one took
            # 1.6 ms at 1 kHz). Given back at the end (unfreeze): nothing frozen outlives the run.
            gc.freeze()
            frozen = True
        _mark("first_step")
        try:
            for k in range(steps):
                stop.check()  # a signal during the last step ends the run here, between steps
                decode.next_step()
                so = sim.outgoing(k)
                for action in process_actions(faults, t_prev, so.t) if faults.process else ():
                    rec(EVENTS, so.t, {"t": so.t, "kind": "injected", "detail": f"controller {action}"})
                    if action == "restart":
                        rec(EVENTS, so.t, {"t": so.t, "kind": "controller_restart", "detail": "by fault injection"})
                    transport.fault(action, so.t)
                # the gcs link is cut in the controller process
                for change in link_changes(faults, t_prev, so.t) if faults.links else ():
                    rec(EVENTS, so.t, {"t": so.t, "kind": "injected", "detail": f"link {change}"})
                t_prev = so.t
                out_frames = to_controller(k, so.t, [so.feedback, so.sync])
                guard.sent(out_frames)

                def while_waiting(frames=out_frames, t=so.t) -> None:
                    with stop.deferred():  # the log is written whole: a signal waits for it
                        frame_log(frames, t, "sim", "tx")
                        if parts is None:
                            deferred.flush()
                        else:
                            t_flush = time.perf_counter_ns()
                            deferred.flush()
                            parts.add("record_flush", time.perf_counter_ns() - t_flush)

                send_pose = not (faults.links and faults.link_down("pose", so.t))
                with stop.interruptible():  # only the wait for the answer: a signal ends it at once
                    if realtime:  # out when due; the window closes early enough for the advance
                        lateness.mark(k, pacer.wait_due(k))
                        got = transport.exchange_realtime(so, out_frames, send_pose, pacer.window_end(k),
                                                          while_waiting)
                    else:
                        got = transport.exchange(so, out_frames, send_pose, while_waiting)
                if realtime:
                    t_work = time.perf_counter_ns()
                    got = _guard_realtime(guard, got, so, rec, frame_log)
                got = to_drives(k, so.t, got)
                frame_log(got, so.t, "controller", "rx")
                sim.incoming(k, got, decode)
                sim.advance(k)
                if parts is not None:
                    parts.add("step_work", time.perf_counter_ns() - t_work)
                if bar is not None and k % 200 == 0:
                    bar(k)
            k = steps
            stalls = getattr(transport, "stalls", 0)
            if realtime and (stalls or sum(guard.counts.values())):
                exit_reason = "completed_with_faults"  # see /events: the run went on, but not cleanly
        finally:
            if bar is not None:
                bar(k, done=True)
    except KeyboardInterrupt:
        by = signal.Signals(stop.signum).name if stop.signum else "the user"
        exit_reason, error = "interrupted", f"interrupted by {by} at sim time {k * scenario.control_period:.3f} s"
    except RunFailedError as e:  # e.g. the bus's broker vanished: a failed run, with its log and its report
        exit_reason = "bus_lost" if isinstance(e, BrokerLostError) else "failed"
        error = f"{e} (at sim time {k * scenario.control_period:.3f} s)"
    except RunError as e:
        exit_reason, error = e.reason, str(e)
        if sim is not None and e.frames:
            frame_log(e.frames, sim.time(k), "controller", "rx")  # the offending frames too, never applied
        if sim is not None and e.reason in SAFE_STOP_REASONS:
            rec(EVENTS, sim.time(k), {"t": sim.time(k), "kind": "fault", "detail": error})
            k = _safe_stop(sim, k, scenario, rec, zero_now=e.reason not in ("controller_died", "controller_hung"))
    except Exception as e:  # a bus that does not open, a bad setting found late: the log says so, then it goes up
        exit_reason, error = "error", f"{type(e).__name__}: {e}"
        if ahead is not None:
            ahead.close()  # no report: the error goes up
        raise
    finally:
        wall = time.perf_counter() - t0
        if looping:
            _mark("last_step")
        if frozen:
            gc.unfreeze()
        if slack_before is not None:
            timer_slack(slack_before)
        restore_scheduling(sched_before)
        if writer_sched is not None:
            restore_scheduling(writer_sched[1], writer_sched[0])
        if probe is not None and transport is not None and looping:
            probe.loop_ended(transport)
        if transport is not None:
            transport.end_time = k * scenario.control_period  # the last drop counts are logged at the end
            transport.close()
        if tmp_scenario is not None:
            tmp_scenario.unlink(missing_ok=True)
        pinned.restore()
        if sim is not None:
            sim.close()
        sim_time = k * scenario.control_period
        counts: dict[str, int] = {}
        deferred.flush()
        if recorder is not None:
            if error and exit_reason not in SAFE_STOP_REASONS:
                recorder.write(EVENTS, sim_time, {"t": sim_time, "kind": "fault", "detail": error})
            recorder.write(RUN_SUMMARY, sim_time, {"real_time_factor": sim_time / wall if wall > 0 else 0.0, "steps": k,
                                           "wall_time_s": wall, "sim_time_s": sim_time, "exit_reason": exit_reason,
                                           "frames_sent": frame_log.sent, "frames_received": frame_log.received,
                                           "stalls": getattr(transport, "stalls", 0),
                                           "telemetry_dropped": deferred.dropped_late,
                                           **(lateness.summary() if lateness is not None else {}),
                                           **(pacer.summary() if pacer is not None else {}),
                                           **(parts.summary() if parts is not None else {}),
                                           **({"rt_priority": rt_priority} if pacer is not None else {}),
                                           **(sim.guard.count_record() if sim is not None else {})})
            counts = recorder.counts()
            recorder.close()
        stop.restore()
    result = RunResult(out, mcap_path, k, sim_time, wall, exit_reason, error, counts, signum=stop.signum)
    if report and mcap_path is not None:
        from logs.reader import LogError

        if ahead is None:
            from hil.report_ahead import ReportAhead

            ahead = ReportAhead()  # not started: writes the report in this process
        try:
            ahead.write([mcap_path], out)
        except LogError as e:
            if result.ok:
                raise
            # a run that failed before its first step has nothing to plot: the failure is the news
            result.error = f"{result.error}; no report: {e}"
    return result


class _Stop:
    """SIGINT and SIGTERM during a run: noted, and acted on between steps.

    The plant's step and the log's writes are never cut in the middle: the
    run ends at the next step boundary (each step's cost is bounded: see
    plant.h_max), with the log closed holding every step taken. Only where the
    runner waits (the controller's start, its answer) does a signal end the
    wait at once. A second signal ends the run wherever it is. Installed only
    in the main thread (where Python runs signal handlers).
    """

    def __init__(self):
        self.signum: int | None = None
        self._interruptible = False
        self._old: dict[int, Any] = {}
        self._interruptible_block = _Interruptible(self)
        self._deferred_block = _SignalDeferred(self)

    def install(self) -> "_Stop":
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handler)
        return self

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()

    def _handler(self, signum, frame) -> None:
        again = self.signum is not None
        self.signum = self.signum or signum
        if self._interruptible or again:
            raise KeyboardInterrupt

    def check(self) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt

    def interruptible(self) -> "_Interruptible":
        """A block a signal ends at once (a wait)."""
        return self._interruptible_block

    def deferred(self) -> "_SignalDeferred":
        """A block inside an interruptible one that a signal does not cut (a log write): it acts
        at the block's end."""
        return self._deferred_block


# Plain context managers, not contextlib's: two blocks a step, and a generator-based one costs
# ~1.5 us of Python on each entry and exit.
class _Interruptible:
    __slots__ = ("stop",)

    def __init__(self, stop: _Stop):
        self.stop = stop

    def __enter__(self) -> None:
        self.stop.check()
        self.stop._interruptible = True

    def __exit__(self, *exc) -> bool:
        self.stop._interruptible = False
        return False


class _SignalDeferred:
    __slots__ = ("stop", "_was")

    def __init__(self, stop: _Stop):
        self.stop = stop
        self._was: list[bool] = []  # a stack: the blocks may nest

    def __enter__(self) -> None:
        stop = self.stop
        self._was.append(stop._interruptible)
        stop._interruptible = False

    def __exit__(self, exc_type, exc, tb) -> bool:
        stop = self.stop
        was = stop._interruptible = self._was.pop()
        if was and exc_type is None:  # the signal that came meanwhile acts now
            stop.check()
        return False


def _guard_realtime(guard: BusGuard, got: list[can.Message], so: StepOut, rec: Record,
                    frame_log: _FrameLog) -> list[can.Message]:
    """Real time never stops for a bus fault: count it, record each kind once, and keep
    the frames that showed it from the drives (they are still logged, as ``foreign``)."""
    kept, dropped = [], []
    for msg in got:
        fault = guard.check(msg, so.step)
        if fault is None:
            kept.append(msg)
            continue
        dropped.append(msg)
        if guard.counts[fault.kind] == 1:
            rec(EVENTS, so.t, {"t": so.t, "kind": "fault", "detail": f"{fault.kind.replace('_', ' ')}: "
                                  f"{fault.detail} (counted in /drive/status from now on)"})
    if dropped:
        frame_log(dropped, so.t, "controller", "rx")
    return kept


def _pass_frames(k: int, t: float, frames: list[can.Message]) -> list[can.Message]:
    return frames


class _Deferred:
    """Holds the sim side's records until the next wait for the controller, then writes them.

    In a separate-process run that wait is idle time of this process: recording
    there overlaps the controller's step instead of adding to it. Order per topic
    is kept, so log times stay monotone.
    """

    def __init__(self, write: Any | None):
        """write: the record function (topic, t, msg), with row_writer(topic, fields, kinds)
        (logs.scene.FoxgloveTopics over the Recorder); None: nothing is recorded."""
        self._write = write
        # (topic, t, msg or row values, how): how False: a record, True: a late record,
        # else the topic's row writer (the values are its row)
        self._held: list[tuple[str, float, Any, Any]] = []
        self._last: dict[str, float] = {}
        self.dropped_late = 0
        #: the sim side's own per-step rows (DIRECT_TOPICS) go to the recorder at once instead of
        #: being held: set when nothing overlaps the wait (one CPU for all processes, or the
        #: controller in this process), where holding them only costs a call and a tuple a row.
        #: Row writers made after it is set follow it; per topic the records are the same.
        self.direct = False

    def record(self, topic: str, t: float, msg: dict) -> None:
        if self._write is not None:
            self._held.append((topic, t, msg, False))

    def record_late(self, topic: str, t: float, msg: dict) -> None:
        """A record of the controller's, which may come after this process recorded a later
        time on its topic (the run stopped at a fault meanwhile): then it is dropped, counted."""
        if self._write is not None:
            self._held.append((topic, t, msg, True))

    def row_writer(self, topic: str, fields: Sequence[str], kinds: Sequence[type]) -> Callable[..., None]:
        """hil.sim.Rows: the recorder's row writer of the topic, its rows held like records."""
        if self._write is None:
            return _ignore_row
        writer = self._write.row_writer(topic, fields, kinds)
        if self.direct and (topic in DIRECT_TOPICS or topic.startswith(CAN_PREFIX)):
            return writer
        append = self._held.append

        def hold(t: float, *values) -> None:
            append((topic, t, values, writer))
        return hold

    def late_row_writer(self, topic: str, fields: Sequence[str], kinds: Sequence[type]) -> Callable[..., None]:
        """row_writer for the controller's records: a row stamped before what the log holds on
        its topic is dropped and counted, as record_late does."""
        if self._write is None:
            return _ignore_row
        late = _Late(self._write.row_writer(topic, fields, kinds))
        append = self._held.append

        def hold(t: float, *values) -> None:
            append((topic, t, values, late))
        return hold

    def flush(self) -> None:
        held = self._held
        if held:
            items = held.copy()
            held.clear()  # the same list: the row writers' hold() append to it
            write, last = self._write, self._last
            for topic, t, msg, how in items:
                if how is False:
                    write(topic, t, msg)
                elif how is True:
                    if t < last.get(topic, -math.inf):
                        self.dropped_late += 1
                        continue
                    write(topic, t, msg)
                elif how.__class__ is _Late:
                    if t < last.get(topic, -math.inf):
                        self.dropped_late += 1
                        continue
                    how.write(t, *msg)
                else:
                    how(t, *msg)
                last[topic] = t


# The sim side's per-step topics (and every /can/ topic: the frame log's), which the controller's
# telemetry never writes, so that no late record of its needs their last time (_Deferred.direct)
DIRECT_TOPICS = frozenset((PLANT_STATE, REFERENCE, DRIVE_STATUS))


class _Late:
    """A held row of the controller's (see _Deferred.late_row_writer)."""

    __slots__ = ("write",)

    def __init__(self, write: Callable[..., None]):
        self.write = write


def _ignore_row(t: float, *values) -> None:
    pass


def _safe_stop(sim: SimSide, k: int, scenario: Scenario, rec: Record, *, zero_now: bool = False) -> int:
    """Step the plant with no command for SAFE_STOP_S: the drives time out and zero the torque.

    zero_now: the held command is not trusted (another node commanded the wheels): zero at once."""
    n = max(1, round(SAFE_STOP_S / scenario.control_period))
    end = min(scenario.steps, k + n)
    if zero_now:
        sim.drives.stop()
    rec(EVENTS, sim.time(k), {"t": sim.time(k), "kind": "safe_stop",
                                 "detail": "commands not trusted: torque zeroed at once" if zero_now else
                                 f"no controller: drives time out after {scenario.drive_timeout} s"})
    for j in range(k, end):
        sim.outgoing(j)
        sim.incoming(j, [])
        sim.advance(j)
    return end


def _progress(enabled: bool, total: int, label: str):
    """A progress bar on a terminal, for runs of more than a few seconds."""
    if not enabled or not sys.stderr.isatty() or total < 500:
        return None
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    p = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
                 TimeRemainingColumn(), transient=True)
    task = p.add_task(label, total=total)
    p.start()

    def update(k: int, done: bool = False) -> None:
        p.update(task, completed=k)
        if done:
            p.stop()

    return update
