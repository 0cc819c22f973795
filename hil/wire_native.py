"""The per-step wire codecs compiled: CAN frame layouts and MAVLink framing in C.

    python -m hil.wire_native      # build (``make setup`` does); prints which path is active

``wire_native.c`` is compiled by :mod:`ddmr_build` into the per-user cache as the
extension module ``hil._wire_native``. It holds no layout of its own: hil/frames.py
hands it each DBC message's layout (the one its generated codec is written from) and
hil/mavlink/wire.py pymavlink's struct format of ODOMETRY, at load time, so the DBC and
the MAVLink dialect stay the one source. Two receive helpers of the controller process's
step sit beside them, each with its Python twin: ``can_frames`` builds a socket bus
record's frames (twin: ``UnixSocketBus._decode``), ``recv_datagrams`` reads every queued
UDP datagram in one recvmmsg call (twin: ``hil.mavlink.transport.recv_datagrams``). One of
the runner's step: ``frame_rows`` writes the CAN frame log's raw and DBC-decoded rows of a
step's frames to the log's row writers (twin: ``hil.runner._FrameLog._rows_py``, which also
takes each frame it leaves: a frame id first seen, data that is neither bytes nor bytearray).
Two of the sim side's step (hil/sim.py, each with its Python twin there; tests/test_sim_native.py):
``sim_frames`` makes the step's WheelFeedback and Sync (encoders, both encodes, both
can.Message), ``sim_outgoing`` the step's StepOut around them (its Pose too), ``sim_rows``
writes advance's /plant/state, /reference and /drive/status rows.

``DDMR_HIL_NATIVE`` selects (read by ddmr_build): ``auto`` (default) the compiled codecs
if built, else the pure-Python ones; ``on`` compiles them if needed and fails without a
compiler; ``off`` the pure-Python path. Both paths give the same bytes and values bit
for bit (tests/test_wire_native.py runs random values through both, and a whole
lockstep run each way). :func:`path` says which one a codec built now would use; the
runner records it in the run metadata (``wire_codec``).
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

import ddmr_build

SOURCE = Path(__file__).resolve().with_name("wire_native.c")
MODULE = "hil._wire_native"
ENV = "DDMR_HIL_NATIVE"

def module(*, build: bool = False) -> ModuleType | None:
    """hil._wire_native as DDMR_HIL_NATIVE selects it, or None for the pure-Python path.

    Raises ddmr_build.BuildError when DDMR_HIL_NATIVE=on and it cannot be built.
    """
    return ddmr_build.native_module(MODULE, [SOURCE], build=build)


def required() -> ModuleType:
    """hil._wire_native compiled if needed (a codec made with native=True); raises
    ddmr_build.BuildError if it cannot be built, RuntimeError under DDMR_HIL_NATIVE=off."""
    mod = module(build=True)
    if mod is None:
        raise RuntimeError(f"native wire codecs asked for, but {ENV}=off or no ddmr_build")
    return mod


def path() -> str:
    """"native" or "python": the wire codecs a FrameCodec or PoseCodec made now runs."""
    return "python" if module() is None else "native"


def build() -> ModuleType | None:
    """Compile (if not cached) and load; None when DDMR_HIL_NATIVE=off or no builder."""
    return module(build=True)


def main() -> int:
    return ddmr_build.say_native("wire codecs", build, SOURCE)


if __name__ == "__main__":
    raise SystemExit(main())
