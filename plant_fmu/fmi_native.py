"""The Plant's per-step FMI 2 calls compiled: setReal + doStep + getReal in one C call.

    python -m plant_fmu.fmi_native      # build (``make setup`` does); prints which path is active

``fmi_native.c`` is compiled by :mod:`ddmr_build` into the per-user cache as
``plant_fmu._fmi_native``. It calls the FMU's own fmi2 functions through the addresses
fmpy resolved (plant.py hands them over), so it is the same library, the same doubles:
the outputs are bit for bit those of plant.py's ctypes path (tests/test_fmu_plant.py
steps both). FMI 3 instances keep the ctypes path.

``DDMR_HIL_NATIVE`` selects, as for the wire codecs (hil/wire_native.py): ``auto``
(default) the compiled step if built, ``on`` compile if needed, ``off`` ctypes.
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

import ddmr_build

SOURCE = Path(__file__).resolve().with_name("fmi_native.c")
MODULE = "plant_fmu._fmi_native"


def module(*, build: bool = False) -> ModuleType | None:
    """plant_fmu._fmi_native as DDMR_HIL_NATIVE selects it, or None for the ctypes path."""
    return ddmr_build.native_module(MODULE, [SOURCE], build=build)


def main() -> int:
    return ddmr_build.say_native("plant step", lambda: module(build=True), SOURCE, twin="ctypes")


if __name__ == "__main__":
    raise SystemExit(main())
