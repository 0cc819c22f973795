"""Build the C broker of ddmr_socket channels (``broker.c``) once per source, into a per-user cache.

    python -m hil.canbus.broker_build      # pre-build; prints which broker nodes will start

:func:`build_broker` compiles ``broker.c`` with ddmr_build, the project's one
compile-and-cache builder (its rules: the compiler is $CC, else ``cc``, else
``gcc``; the cache ``$DDMR_HIL_CACHE``, default ``~/.cache/ddmr-hil``; atomic
builds; old builds cleaned), into ``<cache>/canbus-broker/<key>/ddmr-canbus-broker``,
where the key covers the C source, the wire constants, the flags, this file and
the compiler's identity and version, so any change rebuilds and an unchanged
source never does. Without a C compiler it returns None and the nodes start the
Python broker (``broker.py``).

The wire constants are broker.py's, passed as -D defines: broker.py is their one
source of truth. broker.c packs the struct layouts by hand, so the build stops
(:class:`BrokerBuildError`) if broker.py's struct formats are no longer the ones
broker.c was written for.

:func:`resolve_broker` is the choice the nodes make: ``$DDMR_CANBUS_BROKER`` =
``auto`` (default: C if it builds, else Python), ``c`` or ``python``.
"""
from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import NamedTuple, Optional

import ddmr_build
from ddmr_build import default_cache_root, find_compiler
from hil.canbus import broker as _wire

__all__ = [
    "BROKER_SOURCE", "BROKER_EXE_NAME", "BROKER_ENV", "BrokerBuildError", "BrokerChoice",
    "build_broker", "find_compiler", "resolve_broker", "wire_defines", "default_cache_root",
]

log = logging.getLogger("hil.canbus")

BROKER_SOURCE = Path(__file__).resolve().with_name("broker.c")
PYTHON_BROKER = str(Path(_wire.__file__).resolve())
BROKER_EXE_NAME = "ddmr-canbus-broker"
BROKER_ENV = "DDMR_CANBUS_BROKER"
BROKER_CHOICES = ("auto", "c", "python")
CFLAGS = ("-O2", "-std=c11", "-Wall", "-Wextra")

# The layouts broker.c packs by hand (see its header): a change in broker.py needs broker.c changed too.
_LAYOUTS = {"FRAME": "<dHBBI64s", "STAMP": "<dH", "HELLO": "<8sHB", "WELCOME": "<8sHHI", "HELLO_NAME": "<32s",
            "PEER": "<8sHI32s"}


class BrokerBuildError(ddmr_build.BuildError):
    """broker.c could not be built: compiler error, unwritable cache, or broker.py's layout changed."""


class BrokerChoice(NamedTuple):
    kind: str  # "c" or "python"
    argv: list[str]  # the command that starts a broker for a channel: argv + [channel path]
    why: str  # why this one (for logs and for ``python -m hil.canbus.broker_build``)


def wire_defines() -> list[str]:
    """broker.py's wire constants as the -D defines broker.c is compiled with."""
    for name, fmt in _LAYOUTS.items():
        actual = getattr(_wire, name).format
        if actual != fmt:
            raise BrokerBuildError(
                f"broker.py's {name} layout is {actual!r}; broker.c packs {fmt!r}: update broker.c with broker.py"
            )
    if len(_wire.MAGIC) != 8:
        raise BrokerBuildError(f"broker.py's MAGIC {_wire.MAGIC!r} is not 8 bytes (HELLO packs '8s')")
    if len(_wire.PEER_MAGIC) != 8:
        raise BrokerBuildError(f"broker.py's PEER_MAGIC {_wire.PEER_MAGIC!r} is not 8 bytes (PEER packs '8s')")
    return [
        f"-DWIRE_FRAME_SIZE={_wire.FRAME_SIZE}",
        f"-DWIRE_MAX_FRAMES_PER_RECORD={_wire.MAX_FRAMES_PER_RECORD}",
        "-DWIRE_MAGIC_BYTES=" + ",".join(f"0x{b:02x}" for b in _wire.MAGIC),
        f"-DWIRE_VERSION={_wire.VERSION}",
        f"-DWIRE_HELLO_SIZE={_wire.HELLO.size}",
        f"-DWIRE_WELCOME_SIZE={_wire.WELCOME.size}",
        f"-DWIRE_STAMP_SIZE={_wire.STAMP.size}",
        f"-DWIRE_HELLO_ECHO_OWN={_wire.HELLO_ECHO_OWN}",
        f"-DWIRE_HELLO_SEND_ONLY={_wire.HELLO_SEND_ONLY}",
        f"-DWIRE_HELLO_PEERS={_wire.HELLO_PEERS}",
        f"-DWIRE_HELLO_CLAIM={_wire.HELLO_CLAIM}",
        f"-DWIRE_NAME_SIZE={_wire.HELLO_NAME.size}",
        f"-DWIRE_PEER_SIZE={_wire.PEER.size}",
        "-DWIRE_PEER_MAGIC_BYTES=" + ",".join(f"0x{b:02x}" for b in _wire.PEER_MAGIC),
        f"-DWIRE_SOCKET_BUFFER={_wire.SOCKET_BUFFER}",
        f"-DWIRE_LISTEN_BACKLOG={_wire.LISTEN_BACKLOG}",
        f"-DWIRE_EXIT_RETRY_MS={round(_wire.EXIT_RETRY_SECONDS * 1000)}",
    ]


def build_broker(source: Optional[Path] = None, *, cache_root: Optional[Path] = None) -> Optional[Path]:
    """The C broker's executable, compiled from ``source`` (default broker.c) on first use.

    Returns None when there is no C compiler; raises :class:`BrokerBuildError` when there is
    one and the build fails. An existing build of the same source, constants, flags and
    compiler is returned as it is (no compiler run). Built by ddmr_build (the project's one
    compile-and-cache builder) into ``<cache>/canbus-broker/<key>/``."""
    source = Path(source) if source is not None else BROKER_SOURCE
    cc = find_compiler()
    if cc is None:
        return None
    try:
        text = source.read_bytes()
    except OSError as e:
        raise BrokerBuildError(f"cannot read the C broker's source {source}: {e.strerror}") from None
    flags = [*CFLAGS, *wire_defines()]
    key = ddmr_build.build_key(text, flags, Path(__file__).read_bytes(), cc=cc)

    def compile_into(folder: Path) -> None:
        # The source goes to the compiler on stdin: what is compiled is exactly what was hashed.
        warnings = ddmr_build.run_compiler([*flags, "-x", "c", "-o", str(folder / BROKER_EXE_NAME), "-"],
                                           what=f"compiling the C broker {source}", cc=cc, input=text,
                                           failed=BrokerBuildError)
        if warnings:
            log.warning("C broker %s compiled with warnings: %s", source, warnings)

    folder = ddmr_build.cached_build("canbus-broker", key, compile_into, cache_root=cache_root,
                                     ready=lambda f: os.access(f / BROKER_EXE_NAME, os.X_OK),
                                     failed=BrokerBuildError)
    return folder / BROKER_EXE_NAME


def resolve_broker(choice: Optional[str] = None) -> BrokerChoice:
    """Which broker a node starts for a new channel: ``choice``, else $DDMR_CANBUS_BROKER, else auto.

    ``auto``: the C broker if it builds (silently the Python one without a C compiler; with a
    warning logged if the build fails); ``c``: the C broker or :class:`ValueError` naming the
    variable; ``python``: the Python broker."""
    raw = os.environ.get(BROKER_ENV, "") if choice is None else choice
    value = raw.strip().lower() or "auto"
    if value not in BROKER_CHOICES:
        raise ValueError(f"{BROKER_ENV}={raw!r} is not one of {', '.join(BROKER_CHOICES)}")
    python = BrokerChoice("python", [sys.executable, "-I", "-S", PYTHON_BROKER], f"{BROKER_ENV}={value}")
    if value == "python":
        return python
    try:
        exe = build_broker()
    except BrokerBuildError as e:
        if value == "c":
            raise ValueError(f"{BROKER_ENV}=c but the C broker cannot be built: {e}") from None
        log.warning("the C CAN broker cannot be built, using the Python broker: %s", e)
        return python._replace(why=f"the C broker cannot be built: {e}")
    if exe is None:
        if value == "c":
            raise ValueError(
                f"{BROKER_ENV}=c but there is no C compiler (set $CC, install cc/gcc, "
                f"or set {BROKER_ENV}=python or auto)"
            )
        return python._replace(why="no C compiler (set $CC or install cc/gcc for the C broker)")
    return BrokerChoice("c", [str(exe)], f"{BROKER_ENV}={value}")


def main(argv: Optional[list[str]] = None) -> int:
    """Pre-build the C broker; print which broker new channels will start. Exit 1 if the build fails."""
    try:
        exe = build_broker()
    except BrokerBuildError as e:
        print(f"C broker: build failed: {e}", file=sys.stderr)
        return 1
    print(f"C broker: {exe}" if exe else "C broker: no C compiler, nodes will start the Python broker")
    try:
        chosen = resolve_broker()
    except ValueError as e:
        print(f"broker choice: {e}", file=sys.stderr)
        return 1
    print(f"nodes start: the {chosen.kind} broker ({chosen.why})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
