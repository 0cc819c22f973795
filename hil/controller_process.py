"""The controller as its own OS process: ``ddmr-hil controller``.

It opens the CAN bus (any bus specification), listens for the robot's pose on
a MAVLink link, and answers every Sync frame with a TorqueCommand computed by
the controller node. Toward ground stations it is a MAVLink ground rover
(heartbeat, state, arm/disarm, parameter protocol). Pointed at a real
``can0`` and a real localisation source, nothing in it changes.

Step protocol (lockstep or real time alike): for step k the sim side sends the
pose (MAVLink), then WheelFeedback k, then Sync k on the bus. On Sync k the
controller takes the newest feedback (its counter must be k mod 16, else it is
stale) and the pose stamped t_k, and answers TorqueCommand k.

With ``--telemetry-fd N`` it writes one JSON line per record to that file
descriptor (the runner's pipe): ``{"topic", "t", "msg"}`` for every event and
ground-station MAVLink message, and a first line ``{"topic": "/ready", ...}``
once its bus and links are open. Its internal state each step
(/controller/state) goes as such an object line when its fields differ from
the previous state line's, else as the compact JSON array ``[t, *values]`` in
those fields' order (a third of the bytes; no field names to write or parse).
"""
from __future__ import annotations

import collections
import os
import signal
import sys
import time
from typing import TYPE_CHECKING, Any

import orjson

from hil import package_version
from hil.frames import FEEDBACK_ID, SYNC_ID, Decoded, FrameCodec
from hil.node import ControllerNode, Pose, build_controller
from logs.topics import (BUS_DROPS, CONTROLLER_EVENTS, CONTROLLER_STATE, CONTROLLER_SUMMARY, EVENTS, READY,
                         mavlink_topic)

if TYPE_CHECKING:
    import can

STATE_EVERY = 10  # steps between ground-station state messages
HEARTBEAT_PERIOD = 1.0  # s of sim time
PENDING_LINES = 256  # telemetry lines held at most before they are written without a step's flush


class Telemetry:
    """JSON lines to the runner's pipe (orjson: exact float round trip, ~1 us a record).

    Lines are held until :meth:`flush` and go out together in one write system call (the
    controller flushes once a step, with its state line): no buffered-file layer between."""

    def __init__(self, fd: int | None):
        self._fd = fd
        self._pending: list[bytes] = []
        self._state_fields: tuple[str, ...] | None = None  # those of the last /controller/state object line

    def emit(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        if self._fd is not None:
            self._pending.append(orjson.dumps({"topic": topic, "t": t, "msg": msg}, option=orjson.OPT_APPEND_NEWLINE))
            if len(self._pending) >= PENDING_LINES:  # idle, a ground station talking: as a full buffer would
                self.flush()

    def emit_state(self, t: float, msg: dict[str, Any]) -> None:
        """The step's /controller/state: ``[t, *values]`` when its fields are the last object
        line's, in order (the runner reads them by those names), else an object line."""
        self.emit_state_values(t, tuple(msg), list(msg.values()))

    def emit_state_values(self, t: float, fields: tuple[str, ...], values: list) -> None:
        """emit_state of the record dict(zip(fields, values)), the same bytes, without the dict
        when the fields are the last object line's (ControllerNode.state_values: the step's path)."""
        if self._fd is not None:
            if fields == self._state_fields:
                self._pending.append(orjson.dumps([t, *values], option=orjson.OPT_APPEND_NEWLINE))
            else:
                self._state_fields = fields
                self.emit(CONTROLLER_STATE, t, dict(zip(fields, values)))

    def flush(self) -> None:
        """Write the held lines, in order, in one system call (more only if the pipe takes part)."""
        pending = self._pending
        if pending:
            data = pending[0] if len(pending) == 1 else b"".join(pending)
            pending.clear()
            n = os.write(self._fd, data)
            while n < len(data):  # a blocking pipe takes all but on a signal; the rest, then
                data = data[n:]
                n = os.write(self._fd, data)

    def close(self) -> None:
        if self._fd is not None:
            try:
                self.flush()
            except OSError:
                pass
            finally:
                try:
                    os.close(self._fd)
                except OSError:
                    pass
                self._fd = None


def run_controller(*, scenario, bus_spec: str, pose_url: str, gcs_url: str | None, armed: bool,
                   telemetry_fd: int | None, sysid: int = 1, pose_wait: float = 0.05,
                   gcs_allow_remote: bool = False, signing_key: bytes | None = None) -> int:
    from hil.canbus.socketcan_rx import DropWatch
    from hil.canbus.spec import open_bus
    from hil.mavlink import PoseReceiver  # without pymavlink: the ground-station link imports it, if asked for

    # SIGTERM (the runner ending the run) leaves through the finally below: bus closed cleanly
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    parent = os.getppid()
    telemetry = Telemetry(telemetry_fd)
    ctrl = build_controller(scenario.controller_name, scenario.controller_settings, scenario.trajectory,
                            scenario.control_period)
    t_now = 0.0
    realtime = scenario.mode == "realtime"
    # Lockstep: the sim side sends the step's pose before its Sync, so the controller steps
    # only with the pose stamped with the Sync's time, however late it comes; the answer
    # timeout (after which the sim side gives up anyway) is the one wall-clock bound. Real
    # time never waits long: a pose not there within pose_wait is stale and the previous is used.
    wait_for_pose = pose_wait if realtime else scenario.answer_timeout

    def status(text: str) -> None:
        telemetry.emit(EVENTS, t_now, {"t": t_now, "kind": "controller", "detail": text})
        if gcs is not None and not scenario.faults.link_down("gcs", t_now):
            gcs.send_statustext(text, 4)

    def operator_event(kind: str, detail: str) -> None:
        # before_step: how many steps the controller had answered when the change arrived,
        # so that `replay --check` applies it where it took effect
        telemetry.emit(CONTROLLER_EVENTS, t_now, {"t": t_now, "kind": kind, "detail": detail,
                                                      "before_step": frames_sent})

    gcs = None
    frames_sent = 0
    node = ControllerNode(ctrl, armed=armed, stale_after=scenario.drive_timeout, on_state_change=status)
    codec = FrameCodec()
    bus = open_bus(bus_spec, node_name="controller")  # the name other nodes see (the pid is the kernel's)
    drops = DropWatch(bus, "controller")  # frames a SocketCAN receive queue dropped: logged as events

    def check_drops() -> None:
        if not drops.counting:  # a bus that cannot drop (socket:): nothing to check a step
            return
        drop = drops.check(t_now)
        if drop is not None:
            telemetry.emit(EVENTS, t_now, drop[0])
            telemetry.emit(BUS_DROPS, t_now, drop[1])

    pose_rx = PoseReceiver(pose_url)
    try:
        if gcs_url and gcs_url != "none":
            from hil.mavlink import GroundStationLink, ParamTable

            def set_param(name: str, value: float) -> None:
                ctrl.set_param(name, value)
                operator_event("param_set", f"{name}={value!r}")

            def on_arm(arm: bool) -> bool:
                node.armed = arm
                operator_event("mode", "armed" if arm else "disarmed")
                return True

            # upper-case ids: MAVProxy upper-cases a name before looking it up
            by_id = {n.upper(): n for n in ctrl.tunable}
            params = ParamTable({pid: ctrl.get_param(n) for pid, n in by_id.items()},
                                lambda pid, value: set_param(by_id[pid], value))
            gcs = GroundStationLink(gcs_url, sysid=sysid, params=params, on_arm=on_arm,
                                    allow_remote=gcs_allow_remote, signing_key=signing_key,
                                    sw_version=package_version(),
                                    a0=float(ctrl.settings.a0) if "a0" in ctrl.settings else 0.0)
            gcs.set_armed(armed)
            gcs.on_message(lambda ev: telemetry.emit(
                mavlink_topic(ev.msg_type), t_now, {"direction": ev.direction, "link": "gcs", **_scalars(ev.fields)}))
        host, port = pose_rx.local_address
        telemetry.emit(READY, 0.0, {"pid": os.getpid(), "pose_url": f"udpin:{host}:{port}"})
        telemetry.flush()
        next_heartbeat = 0.0
        frames_sent = 0
        backlog: collections.deque = collections.deque()
        last_heartbeat_wall = -HEARTBEAT_PERIOD

        pose_faults = any(f.link == "pose" for f in scenario.faults.links)  # else no step asks link_down

        def pose_for(t: float) -> Pose | None:
            nonlocal t_now
            t_now = t  # the step's sim time, for the records this step makes
            if pose_faults and scenario.faults.link_down("pose", t):  # the sim side sends none (fault injection)
                return _pose_for(pose_rx, t, 0.0)
            return _pose_for(pose_rx, t, wait_for_pose)

        while True:
            if backlog:  # frames taken off the bus while looking for a stall, in their order
                frame = backlog.popleft()
                msg = None
            else:
                msg = bus.recv(timeout=0.2)
                frame = None
            if msg is None and frame is None:
                gcs_up = gcs is not None and not scenario.faults.link_down("gcs", t_now)
                if gcs_up:
                    gcs.poll()
                if telemetry_fd is not None and os.getppid() != parent:  # the runner that started us is gone
                    return 0
                if gcs_up and time.monotonic() - last_heartbeat_wall >= HEARTBEAT_PERIOD:
                    # idle (no sim stepping): a vehicle still announces itself once a second
                    gcs.send_heartbeat()
                    last_heartbeat_wall = time.monotonic()
                continue
            if frame is None and not realtime:
                # lockstep: each frame as it came, nothing queued (on_message: the step compiled, or its twin)
                cmd = node.on_message(msg, pose_for)
            else:
                if frame is None:
                    frame = codec.decode(msg) if msg.arbitration_id in (FEEDBACK_ID, SYNC_ID) else None
                if frame is None:
                    continue
                cmd, stalled_at = _step_on_frame(frame, node, pose_for, bus, codec, backlog, telemetry, realtime)
                if stalled_at is not None:
                    t_now = stalled_at
            if cmd is None:
                continue
            t = node.t
            check_drops()
            telemetry.emit_state_values(t, *node.state_values())
            telemetry.flush()
            frames_sent += 1  # before the send: the runner may end this process as soon as the frame is out
            bus.send(cmd)
            # Ground-station work after the torque is out, off the step's critical path;
            # what it changes (arm, gains) takes effect from the next step (before_step).
            if gcs is not None and not scenario.faults.link_down("gcs", t):
                gcs.poll()
                if t >= next_heartbeat or t == 0.0:
                    gcs.send_heartbeat()
                    next_heartbeat = t + HEARTBEAT_PERIOD
                    last_heartbeat_wall = time.monotonic()
                last_pose = node.last_pose
                if round(t / scenario.control_period) % STATE_EVERY == 0 and last_pose is not None:
                    st = ctrl.state()
                    gcs.send_state(t, last_pose.x, last_pose.y, last_pose.psi, last_pose.v, last_pose.w,
                                   {"err_x": st.get("ex", 0.0), "err_y": st.get("ey", 0.0),
                                    "s_v": st.get("s_v", 0.0), "s_w": st.get("s_w", 0.0)},
                                   sensors_healthy=not node.health.stale)
    except KeyboardInterrupt:
        return 0
    finally:
        # what this process sent, so the runner's log can be checked against it
        check_drops()
        summary: dict[str, Any] = {"frames_sent": frames_sent, "rx_dropped": drops.seen,
                                   "backwards_syncs": node.health.backwards_syncs}
        if gcs is not None:
            summary.update({f"gcs_sent_{k}": v for k, v in gcs.messages_sent.items()})
            summary.update({f"gcs_received_{k}": v for k, v in gcs.messages_received.items()})
        telemetry.emit(CONTROLLER_SUMMARY, t_now, summary)
        telemetry.close()
        bus.shutdown()
        pose_rx.close()
        if gcs is not None:
            gcs.close()


def _step_on_frame(frame: Decoded, node: ControllerNode, pose_for, bus, codec: FrameCodec,
                   backlog: collections.deque, telemetry, realtime: bool) -> tuple[can.Message | None, float | None]:
    """The node's step on a decoded frame: its TorqueCommand if it answers one, and the sim time of
    a stall it reported (else None; the process's clock for its records moves there). In real time
    a Sync first looks at what else is queued on the bus (a stall: see below); frames taken off the
    bus but not answered now go to ``backlog``, to be handed in next, in their order."""
    rest = []
    t_now = None
    if frame.name == "Sync" and realtime:
        # After a stall (the process stopped, the machine busy) Syncs have piled up:
        # answer only the newest, never the backlog, whose answers would all be stale
        # (older than the drive timeout). A shorter lag is answered frame by frame.
        queued = [*backlog, *_queued_frames(bus, codec)]
        backlog.clear()
        last = max((i for i, f in enumerate(queued) if f.name == "Sync"), default=None)
        span = node.peek_time(queued[last]) - node.peek_time(frame) if last is not None else 0.0
        if not span > node.stale_after:  # a step or two behind (or a Sync from the past): answer each
            backlog.extend(queued)
            queued = []
        elif last is not None:
            skipped = [frame] + [f for f in queued[:last] if f.name == "Sync"]
            for f in queued[:last]:
                if f.name == "WheelFeedback":
                    node.on_frame(f, pose_for)  # the newest feedback before the newest Sync wins
            frame, rest = queued[last], queued[last + 1:]
            steps = [int(f.signals["step"]) for f in skipped]
            if max(steps) < int(frame.signals["step"]):  # not just repeats of one step
                t_now = node.peek_time(frame)
                telemetry.emit(EVENTS, t_now, {
                    "t": t_now, "kind": "stall",
                    "detail": f"{len(skipped)} Syncs (steps {min(steps)}..{max(steps)}) were queued: "
                              f"answered only the newest, step {int(frame.signals['step'])}"})
        else:
            rest = queued
    cmd = node.on_frame(frame, pose_for)
    for f in rest:  # what came after the newest Sync: the next step's feedback, at most
        node.on_frame(f, pose_for)
    return cmd, t_now


def _queued_frames(bus, codec: FrameCodec) -> list:
    """The Sync and WheelFeedback frames already waiting on the bus, decoded, without waiting."""
    out = []
    while True:
        msg = bus.recv(timeout=0)
        if msg is None:
            return out
        if msg.arbitration_id in (FEEDBACK_ID, SYNC_ID):
            frame = codec.decode(msg)
            if frame is not None:
                out.append(frame)


def _pose_for(rx, t: float, wait: float) -> Pose | None:
    """The pose stamped t: normally already queued, since it is sent before the Sync. The
    receiver's PoseSample as it is: it has Pose's fields (t, x, y, psi, v, w), all the node reads."""
    try:
        return rx.recv(wait, at_time=t)
    except TimeoutError:
        return None


def _scalars(fields: dict[str, Any]) -> dict[str, Any]:
    """MAVLink fields as JSON scalars: arrays split, bytes as hex, NaN as None."""
    out: dict[str, Any] = {}
    for k, v in fields.items():
        if isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                out[f"{k}_{i}"] = None if isinstance(x, float) and x != x else x
        elif isinstance(v, (bytes, bytearray)):
            out[k] = v.hex()
        elif isinstance(v, float) and v != v:
            out[k] = None
        else:
            out[k] = v
    return out


def main(argv: list[str] | None = None) -> int:
    from hil.cli import main as cli_main

    return cli_main(["controller", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    from hil.cli import exit_now, exit_status

    # the bus, links and telemetry are closed by now: the interpreter's teardown (~80 ms) would
    # only keep the runner waiting at the end of every run (SIGTERM ends it through sys.exit(0))
    exit_now(exit_status(main))
