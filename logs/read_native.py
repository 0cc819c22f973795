"""The reader's compiled hot paths: logs/read_native.c, loaded as ``logs._read_native``.

    python -m logs.read_native     # build (``make setup`` does); prints which path is active

logs/reader.py scans a chunk's records (``index_chunk``: each channel's log times) and decodes a
channel's rows of logs.protorow's layout (``decode_rows``: straight into column buffers) with it,
and does the same in Python without it: its pure-Python twin is the reader's own path (mcap's
record parser, RowCodec.decode), which reads every file the C one declines. ``DDMR_HIL_NATIVE``
selects (read by ddmr_build): ``auto`` (default) the C module if built, else Python; ``on``
compiles it if needed and fails without a compiler; ``off`` Python. Both give the same columns
bit for bit (tests/test_logs_read_native.py reads the same files both ways).
"""
from __future__ import annotations

from pathlib import Path
from types import ModuleType

import ddmr_build

__all__ = ["SOURCE", "MODULE", "module", "build", "KIND_CODE"]

SOURCE = Path(__file__).resolve().with_name("read_native.c")
MODULE = "logs._read_native"
KIND_CODE = {float: 0, int: 1, bool: 2, str: 3}  # as read_native.c numbers them


def module(*, build: bool = False) -> ModuleType | None:
    """logs._read_native as DDMR_HIL_NATIVE selects it, or None for the pure-Python path
    (ddmr_build.BuildError under DDMR_HIL_NATIVE=on when it cannot be built)."""
    return ddmr_build.native_module(MODULE, [SOURCE], build=build)


def build() -> str:
    """Build (or find cached) logs._read_native; returns which path the reader takes."""
    mod = module(build=True)
    where = f"C extension {getattr(mod, '__file__', '')}" if mod is not None else "pure Python"
    return f"{MODULE}: {where} (DDMR_HIL_NATIVE={ddmr_build.native_mode()})"


if __name__ == "__main__":
    print(build())
