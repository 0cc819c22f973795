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
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import can
import numpy as np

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


def parse_faults(raw: Any, duration: float, err: Callable[[str, Any, str], Exception]) -> Faults:
    """The [faults] table, validated; err(key, value, reason) builds the error."""
    if raw is None:
        return Faults()
    if not isinstance(raw, Mapping):
        raise err("faults", raw, "must be a table")
    known = {"seed", "frames", "silence", "process", "link"}
    for k in raw:
        if k not in known:
            raise err(f"faults.{k}", raw[k], f"unknown key; known: {', '.join(sorted(known))}")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise err("faults.seed", seed, "must be a whole number >= 0")

    def items(name: str) -> list[tuple[str, Mapping]]:
        v = raw.get(name, [])
        if not isinstance(v, list) or not all(isinstance(x, Mapping) for x in v):
            raise err(f"faults.{name}", v, f"must be an array of tables ([[faults.{name}]])")
        return [(f"faults.{name}[{i}]", x) for i, x in enumerate(v)]

    def number(where: str, tbl: Mapping, key: str, default: float, lo: float = 0.0, hi: float = math.inf) -> float:
        v = tbl.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
            raise err(f"{where}.{key}", v, "must be a number")
        if not lo <= v <= hi:
            raise err(f"{where}.{key}", v, f"must be within [{lo}, {hi}]")
        return float(v)

    def check_keys(where: str, tbl: Mapping, allowed: set[str]) -> None:
        for k in tbl:
            if k not in allowed:
                raise err(f"{where}.{k}", tbl[k], f"unknown key; known: {', '.join(sorted(allowed))}")

    def interval(where: str, tbl: Mapping) -> tuple[float, float]:
        start = number(where, tbl, "start", 0.0, 0.0, duration)
        stop = number(where, tbl, "stop", math.inf, 0.0)
        if stop <= start:
            raise err(f"{where}.stop", stop, f"must be after start ({start})")
        return start, stop

    frames: list[FrameFault] = []
    for where, tbl in items("frames"):
        check_keys(where, tbl, {"frames", "start", "stop", "drop", "duplicate", "corrupt", "delay_steps"})
        names = tbl.get("frames", ["all"])
        if not isinstance(names, list) or not names:
            raise err(f"{where}.frames", names, "must be a list of frame names")
        ids = set()
        for n in names:
            if n == "all":
                ids |= set(FRAME_IDS.values())
            elif n in FRAME_IDS:
                ids.add(FRAME_IDS[n])
            else:
                raise err(f"{where}.frames", n, f"unknown frame; known: all, {', '.join(FRAME_IDS)}")
        start, stop = interval(where, tbl)
        delay = tbl.get("delay_steps", 0)
        if not isinstance(delay, int) or isinstance(delay, bool) or not 0 <= delay <= 1000:
            raise err(f"{where}.delay_steps", delay, "must be a whole number of steps from 0 to 1000")
        ff = FrameFault(frozenset(ids), start, stop, number(where, tbl, "drop", 0.0, 0.0, 1.0),
                        number(where, tbl, "duplicate", 0.0, 0.0, 1.0), number(where, tbl, "corrupt", 0.0, 0.0, 1.0),
                        delay)
        if SYNC_ID in ids and (ff.corrupt or ff.duplicate):
            # the Sync carries no CRC or counter (as CANopen's): such a fault is not detectable
            raise err(f"{where}.frames", "Sync", "Sync frames can be dropped or delayed, not corrupted or duplicated")
        frames.append(ff)
    for where, tbl in items("silence"):
        check_keys(where, tbl, {"node", "start", "stop"})
        node = tbl.get("node")
        if node not in ("controller", "sim"):
            raise err(f"{where}.node", node, 'must be "controller" or "sim"')
        start, stop = interval(where, tbl)
        ids = frozenset(i for i, s in SENDER.items() if s == node)
        frames.append(FrameFault(ids, start, stop, drop=1.0))
    process: list[ProcessFault] = []
    for where, tbl in items("process"):
        check_keys(where, tbl, {"action", "t"})
        action = tbl.get("action")
        if action not in ACTIONS:
            raise err(f"{where}.action", action, f"must be one of {', '.join(ACTIONS)}")
        process.append(ProcessFault(number(where, tbl, "t", 0.0, 0.0, duration), action))
    links: list[LinkFault] = []
    for where, tbl in items("link"):
        check_keys(where, tbl, {"link", "start", "stop"})
        link = tbl.get("link")
        if link not in LINKS:
            raise err(f"{where}.link", link, f"must be one of {', '.join(LINKS)}")
        links.append(LinkFault(link, *interval(where, tbl)))
    return Faults(seed, tuple(frames), tuple(sorted(process, key=lambda p: p.t)), tuple(links))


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

