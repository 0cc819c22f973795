"""The wire codecs per call: compiled (hil/wire_native.c) against the pure-Python path.

CAN frames (hil/frames.py's FrameCodec: the three per-step frames built as can.Message,
and a decode) and the MAVLink ODOMETRY pose (hil/mavlink/pose_link.py's PoseCodec),
each through the native path and the Python one in the same run: the Python figure is
the baseline. Without a C compiler (or with DDMR_HIL_NATIVE=off) only the Python
figures are measured.
"""
from __future__ import annotations

import math
import time

import can

from hil.frames import FEEDBACK_ID, FrameCodec
from hil.mavlink.pose_link import PoseCodec

N = 20000


def _per_call_us(fn, n: int = N) -> float:
    best = math.inf
    for _ in range(3):  # best of three: the machine is shared
        t0 = time.perf_counter()
        for k in range(n):
            fn(k)
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def _native_available() -> bool:
    from hil import wire_native

    try:
        wire_native.required()
    except Exception:  # noqa: BLE001 - no compiler, no builder or DDMR_HIL_NATIVE=off: Python only
        return False
    return True


def _can_figures(codec: FrameCodec, label: str, baseline: bool) -> list[dict]:
    fb = codec.wheel_feedback(1.5, -2.5, counter=3)
    raw = can.Message(arbitration_id=FEEDBACK_ID, data=bytes(fb.data), is_extended_id=False)
    calls = {
        "torque_command": lambda k: codec.torque_command(0.001 * k, -0.002 * k, enable=True, step=k),
        "wheel_feedback": lambda k: codec.wheel_feedback(0.01 * k, -0.01 * k, counter=k),
        "sync": lambda k: codec.sync(k, k * 0.01),
        "decode": lambda k: codec.decode(raw),
    }
    figs = []
    for name, fn in calls.items():
        fig = dict(name=f"codec.can.{name}.{label}", value=_per_call_us(fn), unit="us",
                   what=f"FrameCodec.{name}, {label} path ({codec.path})")
        if baseline:
            fig["baseline"] = f"codec.can.{name}.python"
        figs.append(fig)
    return figs


def _pose_figures(pc: PoseCodec, label: str, baseline: bool) -> list[dict]:
    buf = pc.encode(12.5, 1.25, -0.5, 0.7, 0.3, 0.15)
    calls = {
        "encode": lambda k: pc.encode(k * 0.01, 2.0 * math.cos(0.0015 * k), 2.0 * math.sin(0.0015 * k),
                                      0.0015 * k, 0.3, 0.15),
        "decode": lambda k: pc.decode(buf),
    }
    figs = []
    for name, fn in calls.items():
        fig = dict(name=f"codec.pose.{name}.{label}", value=_per_call_us(fn), unit="us",
                   what=f"PoseCodec.{name} of one ODOMETRY, {label} path ({pc.path})")
        if baseline:
            fig["baseline"] = f"codec.pose.{name}.python"
        figs.append(fig)
    return figs


def run() -> list[dict]:
    figs = _can_figures(FrameCodec(native=False), "python", False) + _pose_figures(PoseCodec(native=False),
                                                                                     "python", False)
    if _native_available():
        figs += _can_figures(FrameCodec(native=True), "native", True)
        figs += _pose_figures(PoseCodec(native=True), "native", True)
    return figs


if __name__ == "__main__":
    for f in run():
        print(f"{f['name']:36s} {f['value']:8.3f} {f['unit']:4s} {f['what']}")
