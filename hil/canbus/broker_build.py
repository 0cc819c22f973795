"""Build the C broker of ddmr_socket channels (``broker.c``) once per source, into a per-user cache.

    python -m hil.canbus.broker_build      # pre-build; prints which broker nodes will start

:func:`build_broker` compiles ``broker.c`` with the system C compiler ($CC,
else ``cc``, else ``gcc``; ``-O2`` with warnings on) into
``$DDMR_HIL_CACHE/canbus-broker/<sha>/ddmr-canbus-broker`` (default cache root
``~/.cache/ddmr-hil``, as the FMU build's), where sha covers the C source, the
wire constants, the compiler command, the flags and this file, so any change
rebuilds and an unchanged source never does. Each builder compiles to a file of
its own and renames it into place (atomic), so two processes building at once
both end with a complete executable. Without a C compiler it returns None and
the nodes start the Python broker (``broker.py``).

The wire constants are broker.py's, passed as -D defines: broker.py is their one
source of truth. broker.c packs the struct layouts by hand, so the build stops
(:class:`BrokerBuildError`) if broker.py's struct formats are no longer the ones
broker.c was written for.

:func:`resolve_broker` is the choice the nodes make: ``$DDMR_CANBUS_BROKER`` =
``auto`` (default: C if it builds, else Python), ``c`` or ``python``.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shlex
import shutil
import subprocess
import sys
import uuid
from pathlib import Path
from typing import NamedTuple, Optional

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


class BrokerBuildError(RuntimeError):
    """broker.c could not be built: compiler error, unwritable cache, or broker.py's layout changed."""


class BrokerChoice(NamedTuple):
    kind: str  # "c" or "python"
    argv: list[str]  # the command that starts a broker for a channel: argv + [channel path]
    why: str  # why this one (for logs and for ``python -m hil.canbus.broker_build``)


def default_cache_root() -> Path:
    """``$DDMR_HIL_CACHE`` if set, else ``~/.cache/ddmr-hil`` (the same root as plant_fmu.build's).

    A copy of plant_fmu.build.default_cache_root: importing plant_fmu imports the Plant (and
    fmpy's ctypes glue) into every bus node; a test checks that the two agree."""
    env = os.environ.get("DDMR_HIL_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "ddmr-hil"


def find_compiler() -> Optional[list[str]]:
    """The C compiler command: $CC (may carry arguments, e.g. "ccache gcc"), else cc, else gcc; None if none."""
    env = os.environ.get("CC", "").strip()
    candidates = [shlex.split(env)] if env else [["cc"], ["gcc"]]
    for argv in candidates:
        exe = shutil.which(argv[0])
        if exe:
            return [exe, *argv[1:]]
    return None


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


def _build_key(source_text: bytes, command: list[str]) -> str:
    h = hashlib.sha256()
    h.update(source_text + b"\0")
    h.update("\0".join(command).encode() + b"\0")
    h.update(Path(__file__).read_bytes())
    return h.hexdigest()[:24]


def build_broker(source: Optional[Path] = None, *, cache_root: Optional[Path] = None) -> Optional[Path]:
    """The C broker's executable, compiled from ``source`` (default broker.c) on first use.

    Returns None when there is no C compiler; raises :class:`BrokerBuildError` when there is
    one and the build fails. An existing build of the same source, constants and command is
    returned as it is (no compiler run)."""
    source = Path(source) if source is not None else BROKER_SOURCE
    cc = find_compiler()
    if cc is None:
        return None
    try:
        text = source.read_bytes()
    except OSError as e:
        raise BrokerBuildError(f"cannot read the C broker's source {source}: {e.strerror}") from None
    flags = [*CFLAGS, *wire_defines()]
    out_dir = Path(cache_root or default_cache_root()) / "canbus-broker" / _build_key(text, [*cc, *flags])
    exe = out_dir / BROKER_EXE_NAME
    if os.access(exe, os.X_OK):
        return exe
    tmp = out_dir / f".{BROKER_EXE_NAME}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        # The source goes to the compiler on stdin: what is compiled is exactly what was hashed.
        cmd = [*cc, *flags, "-x", "c", "-o", str(tmp), "-"]
        proc = subprocess.run(cmd, input=text, capture_output=True, timeout=300)
        if proc.returncode != 0:
            raise BrokerBuildError(
                f"the C broker {source} did not compile ({shlex.join(cmd)}): "
                + proc.stderr.decode(errors="replace").strip()
            )
        if proc.stderr.strip():
            log.warning("C broker %s compiled with warnings: %s", source, proc.stderr.decode(errors="replace").strip())
        os.replace(tmp, exe)  # atomic: a concurrent builder's identical file may be replaced, never torn
    except OSError as e:
        raise BrokerBuildError(f"cannot build the C broker into {out_dir}: {e}") from None
    except subprocess.TimeoutExpired:
        raise BrokerBuildError(f"the C compiler {cc[0]} did not finish building {source} within 300 s") from None
    finally:
        try:
            tmp.unlink()
        except OSError:
            pass
    return exe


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
