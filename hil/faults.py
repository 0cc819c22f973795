"""Fault injection, driven by the scenario's ``[faults]`` table and seeded.

A faulty run is as reproducible as a clean one in lockstep: every random
draw comes from one generator seeded by ``faults.seed``, in step order.

::

    [faults]
    seed = 1

    [[faults.frames]]            # on the bus, between the bus and the node that receives
    frames = ["TorqueCommand"]   # frame names of hil/ddmr.dbc, or ["all"]
    start = 10.0                 # s of sim time (default 0)
    stop = 20.0                  # (default: end of the run)
    drop = 0.1                   # probability a frame is lost
    duplicate = 0.0              # probability it arrives twice
    corrupt = 0.0                # probability one random bit of it flips (frames with a CRC only)
    delay_steps = 0              # every frame arrives this many control steps late

    [[faults.silence]]           # one node sends nothing in an interval
    node = "controller"          # or "sim"
    start = 30.0
    stop = 32.0

    [[faults.process]]           # the controller process (separate-process runs)
    action = "kill"              # "kill" (SIGKILL), "hang" (SIGSTOP: it stops answering), "restart"
    t = 40.0

    [[faults.link]]              # MAVLink links
    link = "pose"                # "pose" (sim to controller) or "gcs" (controller to ground stations)
    start = 50.0
    stop = 51.0

Frames the sim sends (Sync, WheelFeedback) are faulted on their way to the
controller; frames the controller sends (TorqueCommand) on their way to the
drives. The log records frames as the receiver got them, and each injected
fault as an ``/events`` entry of kind ``injected``.

The tables' keys are declared once (``FAULTS``, ``FRAMES``, ...); their
reference is generated from the declarations: docs/scenario.md, Faults.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import can
import numpy as np

from controller.params import REQUIRED, Param, Section
from hil.frames import FEEDBACK_ID, SYNC_ID, TORQUE_ID
from logs.topics import EVENTS

FRAME_IDS = {"Sync": SYNC_ID, "TorqueCommand": TORQUE_ID, "WheelFeedback": FEEDBACK_ID}
SENDER = {SYNC_ID: "sim", FEEDBACK_ID: "sim", TORQUE_ID: "controller"}
WITH_CRC = {TORQUE_ID, FEEDBACK_ID}
ACTIONS = ("kill", "hang", "restart")
LINKS = ("pose", "gcs")


@dataclass(frozen=True)
class FrameFault:
    ids: frozenset[int]
    start: float = 0.0
    stop: float = math.inf
    drop: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    delay_steps: int = 0

    def active(self, t: float, fid: int) -> bool:
        return fid in self.ids and self.start <= t < self.stop


@dataclass(frozen=True)
class ProcessFault:
    t: float
    action: str


@dataclass(frozen=True)
class LinkFault:
    link: str
    start: float
    stop: float

    def active(self, t: float) -> bool:
        return self.start <= t < self.stop


@dataclass(frozen=True)
class Faults:
    seed: int = 0
    frames: tuple[FrameFault, ...] = ()
    process: tuple[ProcessFault, ...] = ()
    links: tuple[LinkFault, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.frames or self.process or self.links)

    def link_down(self, link: str, t: float) -> bool:
        return any(f.link == link and f.active(t) for f in self.links)


def _check_interval(tbl: dict[str, Any], err, dot: str) -> None:
    if tbl["stop"] <= tbl["start"]:
        raise err(f"{dot}stop", tbl["stop"], f"must be after start ({tbl['start']})")


def _check_sync(tbl: dict[str, Any], err, dot: str) -> None:
    if "Sync" in tbl["frames"] or "all" in tbl["frames"]:
        if tbl["corrupt"] or tbl["duplicate"]:
            # the Sync carries no CRC or counter (as CANopen's): such a fault is not detectable
            raise err(f"{dot}frames", "Sync", "Sync frames can be dropped or delayed, not corrupted or duplicated")


_PROBABILITY = {"lo": 0.0, "hi": 1.0}
_INTERVAL = (
    Param("start", float, 0.0, "begin (within the run)", "s", lo=0.0),
    Param("stop", float, math.inf, "end", "s", lo=0.0, finite=False, doc_default="the end of the run"),
)
FRAMES = Section("faults.frames", (
    Param("frames", list, ["all"], "frame names of hil/ddmr.dbc, or all", item=str, min_items=1,
          choices=("all", *FRAME_IDS)),
    *_INTERVAL,
    Param("drop", float, 0.0, "probability a frame is lost", **_PROBABILITY),
    Param("duplicate", float, 0.0, "probability it arrives twice", **_PROBABILITY),
    Param("corrupt", float, 0.0, "probability one random bit of it flips (frames with a CRC only)", **_PROBABILITY),
    Param("delay_steps", int, 0, "every frame arrives this many control steps late", "steps", lo=0, hi=1000),
), "on the bus, between the bus and the node that receives", (_check_interval, _check_sync))
SILENCE = Section("faults.silence", (
    Param("node", str, REQUIRED, "the node that sends nothing", choices=("controller", "sim")),
    *_INTERVAL,
), "one node sends nothing in an interval", (_check_interval,))
PROCESS = Section("faults.process", (
    Param("action", str, REQUIRED, "kill (SIGKILL), hang (SIGSTOP: it stops answering), restart", choices=ACTIONS),
    Param("t", float, 0.0, "when (within the run)", "s", lo=0.0),
), "the controller process (separate-process runs)")
LINK = Section("faults.link", (
    Param("link", str, REQUIRED, "pose (sim to controller) or gcs (controller to ground stations)", choices=LINKS),
    *_INTERVAL,
), "MAVLink links down in an interval", (_check_interval,))
FAULTS = Section("faults", (
    Param("seed", int, 0, "seed of the one generator every fault draws from, in step order", lo=0),
    Param("frames", list, [], "frame faults", item=FRAMES),
    Param("silence", list, [], "silent nodes", item=SILENCE),
    Param("process", list, [], "controller process faults", item=PROCESS),
    Param("link", list, [], "MAVLink link faults", item=LINK),
), "the generator's seed and the faults, each an array of tables")


def parse_faults(raw: Any, duration: float, err: Callable[[str, Any, str], Exception]) -> Faults:
    """The [faults] table, validated against FAULTS; err(key, value, reason) builds the error."""
    if raw is None:
        return Faults()
    f = FAULTS.validate(raw, err)

    def within_run(kind: str, key: str) -> list[dict[str, Any]]:
        for i, tbl in enumerate(f[kind]):
            if tbl[key] > duration:
                raise err(f"faults.{kind}[{i}].{key}", tbl[key], f"must be within the run [0, {duration:g}]")
        return f[kind]

    frames: list[FrameFault] = []
    for tbl in within_run("frames", "start"):
        ids = frozenset(set(FRAME_IDS.values()) if "all" in tbl["frames"] else {FRAME_IDS[n] for n in tbl["frames"]})
        frames.append(FrameFault(ids, tbl["start"], tbl["stop"], tbl["drop"], tbl["duplicate"], tbl["corrupt"],
                                 tbl["delay_steps"]))
    for tbl in within_run("silence", "start"):
        ids = frozenset(i for i, s in SENDER.items() if s == tbl["node"])
        frames.append(FrameFault(ids, tbl["start"], tbl["stop"], drop=1.0))
    process = [ProcessFault(tbl["t"], tbl["action"]) for tbl in within_run("process", "t")]
    links = [LinkFault(tbl["link"], tbl["start"], tbl["stop"]) for tbl in within_run("link", "start")]
    return Faults(f["seed"], tuple(frames), tuple(sorted(process, key=lambda p: p.t)), tuple(links))


@dataclass
class _Held:
    due: int
    msg: can.Message


class FrameInjector:
    """Applies the frame faults to the frames crossing the bus in one direction."""

    def __init__(self, faults: Faults, record: Callable[[str, float, dict], None], direction: str):
        self.faults = [f for f in faults.frames]
        # one generator per direction, both from the seed: the draws of one never shift the other's
        self.rng = np.random.default_rng([faults.seed, 0 if direction == "to_controller" else 1])
        self.record = record
        self.direction = direction
        self._held: list[_Held] = []
        self.injected: dict[str, int] = {"drop": 0, "duplicate": 0, "corrupt": 0, "delay": 0}

    def _event(self, t: float, what: str, msg: can.Message) -> None:
        self.injected[what] += 1
        self.record(EVENTS, t, {"t": t, "kind": "injected",
                                   "detail": f"{what} 0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}"})

    def __call__(self, k: int, t: float, frames: list[can.Message]) -> list[can.Message]:
        out: list[can.Message] = []
        for msg in frames:
            fid = msg.arbitration_id
            copies = [msg]
            delay = 0
            for f in self.faults:
                if not f.active(t, fid):
                    continue
                if f.drop and self.rng.random() < f.drop:
                    self._event(t, "drop", msg)
                    copies = []
                    break
                if f.corrupt and fid in WITH_CRC and self.rng.random() < f.corrupt:
                    bit = int(self.rng.integers(0, 8 * len(msg.data)))
                    data = bytearray(msg.data)
                    data[bit // 8] ^= 1 << (bit % 8)
                    copies = [can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=msg.is_extended_id)]
                    self._event(t, "corrupt", copies[0])
                if f.duplicate and self.rng.random() < f.duplicate:
                    copies = copies + copies[:1]
                    self._event(t, "duplicate", msg)
                delay = max(delay, f.delay_steps)
            if delay and copies:
                self._event(t, "delay", msg)
                self._held.extend(_Held(k + delay, c) for c in copies)
            else:
                out.extend(copies)
        due = [h for h in self._held if h.due <= k]
        if due:
            self._held = [h for h in self._held if h.due > k]
            out = [h.msg for h in due] + out
        return out


def process_actions(faults: Faults, t_prev: float, t: float) -> list[str]:
    """Process faults whose time falls in (t_prev, t], or at t == 0 for the first step."""
    return [p.action for p in faults.process if t_prev < p.t <= t or (p.t == 0.0 and t == 0.0 and t_prev < 0)]


def link_changes(faults: Faults, t_prev: float, t: float) -> list[str]:
    """Link faults that begin or end in (t_prev, t] (a start at 0 on the first step): "pose down", "gcs up", ..."""
    first = t_prev < 0
    out = []
    for f in faults.links:
        if t_prev < f.start <= t or (first and f.start <= t < f.stop):
            out.append(f"{f.link} down")
        if t_prev < f.stop <= t and not (first and f.stop <= 0):
            out.append(f"{f.link} up")
    return out

