"""The controller node's step on received frames compiled: ``StepCore`` in hil/node_native.c.

    python -m hil.node_native      # build (``make setup`` does); prints which path is active

ControllerNode.on_message (hil/node.py) runs ``StepCore.on_message`` when DDMR_HIL_NATIVE
selects it (``auto``: if built; ``on``: compiled if needed; ``off``: never), else its Python
twin ``ControllerNode._on_message_py`` (the frame decoded, then ``on_frame``), to which the C
side also hands every frame but a step's ordinary ones. Both give the same commands and leave
the node in the same state (tests/test_node_native.py runs both on the same frames).
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

import ddmr_build

SOURCE = Path(__file__).resolve().with_name("node_native.c")
MODULE = "hil._node_native"


def module(*, build: bool = False) -> ModuleType | None:
    """hil._node_native as DDMR_HIL_NATIVE selects it, or None for the Python twin."""
    return ddmr_build.native_module(MODULE, [SOURCE], build=build)


def main() -> int:
    return ddmr_build.say_native("controller node step", lambda: module(build=True), SOURCE)


if __name__ == "__main__":
    raise SystemExit(main())
