"""One compile-and-cache builder for every C artefact of the project.

The FMU's shared library (plant_fmu.build), the CAN bus broker's executable
(hil.canbus.broker_build) and the native hot paths (C extension modules with a
pure-Python twin, :func:`native_module`) are all built here, with one set of
rules:

- the compiler: ``$CC`` (may carry arguments, e.g. "ccache gcc"), else ``cc``,
  else ``gcc``; none found is :class:`CompilerNotFoundError` (a user error,
  exit 2, naming $CC) or, where a pure-Python path exists, "not built";
- the cache: ``$DDMR_HIL_CACHE`` (default ``~/.cache/ddmr-hil``), one folder
  per artefact family (``fmu``, ``canbus-broker``, ``native/<module>``), one subfolder
  per build key. A key covers everything the output depends on: the sources'
  bytes, the flags, the caller's extra parts and the compiler's identity (its
  resolved path and the first line of ``--version``), so a compiler upgrade
  rebuilds instead of reusing objects of the old one;
- atomic builds: each builder writes into a temporary folder of its own and
  renames it into place, so concurrent builders (parallel test workers, a
  sweep's processes) all end with a complete artefact and none sees a torn one;
- old builds cleaned: after a new build, the family's builds not used for
  :data:`KEEP_DAYS` days are removed, and beyond :data:`KEEP_BUILDS` the least
  recently used ones not used within the last hour. A build is "used" when a
  lookup finds it (a stamp file's mtime). Several checkouts share the cache,
  which is why the policy is by age and not "every other key": two worktrees
  of different sources would otherwise delete each other's build in turn.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
import uuid
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable, Sequence

from ddmr_errors import UserError

__all__ = [
    "BuildError", "CompilerNotFoundError", "default_cache_root", "find_compiler", "compiler_identity",
    "build_key", "run_compiler", "cached_build", "native_module", "native_mode", "NATIVE_ENV",
    "KEEP_DAYS", "KEEP_BUILDS",
]

KEEP_DAYS = 7.0  # a build not used for this long is removed when its family builds anew
KEEP_BUILDS = 8  # at most this many builds a family (beyond it, the least recently used go)
_RECENT_S = 3600.0  # never removed: a build used within the last hour (another checkout's, a running process's)
_STAMP = ".last-used"
NATIVE_ENV = "DDMR_HIL_NATIVE"  # auto (default) | on | off
NATIVE_MODES = ("auto", "on", "off")
NATIVE_CFLAGS = ("-O2", "-std=c11", "-Wall", "-Wextra", "-fPIC", "-shared", "-fvisibility=hidden")


class BuildError(RuntimeError):
    """A C artefact could not be built (compiler error, unwritable cache): a bug, with its traceback."""


class CompilerNotFoundError(UserError, BuildError):
    """There is no C compiler ($CC, cc, gcc): the user's machine to fix, exit 2."""


def default_cache_root() -> Path:
    """``$DDMR_HIL_CACHE`` if set, else ``~/.cache/ddmr-hil``."""
    env = os.environ.get("DDMR_HIL_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "ddmr-hil"


def find_compiler() -> list[str] | None:
    """The C compiler command: $CC (may carry arguments), else cc, else gcc; None if none is found."""
    env = os.environ.get("CC", "").strip()
    candidates = [shlex.split(env)] if env else [["cc"], ["gcc"]]
    for argv in candidates:
        exe = shutil.which(argv[0]) if argv else None
        if exe:
            return [exe, *argv[1:]]
    return None


def _require_compiler(not_found: type[Exception]) -> list[str]:
    cc = find_compiler()
    if cc is None:
        value = os.environ.get("CC", "").strip() or "cc"
        raise not_found(f"C compiler {value!r} not found (install gcc, or set $CC to one)", key="$CC", value=value)
    return cc


@functools.lru_cache(maxsize=8)
def _identity(cc: tuple[str, ...]) -> str:
    real = os.path.realpath(cc[0])
    # `cc --version` costs 5-30 ms, at every process's first native module: a lone compiler
    # binary's answer is kept on disk under its path, size and times (an upgrade replaces the
    # file, so they change). A wrapper with arguments ("ccache gcc") is asked every time: its
    # own file does not change when the compiler behind it does.
    memo = None
    if len(cc) == 1:
        try:
            st = os.stat(real)
            stamp = f"{real}\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_ctime_ns}\0{st.st_ino}"
            memo = default_cache_root() / "compilers" / hashlib.sha256(stamp.encode()).hexdigest()[:24]
            return memo.read_text()
        except OSError:
            pass
    try:
        out = subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=30)
        first = (out.stdout or out.stderr).strip().splitlines()[:1]
    except (OSError, subprocess.TimeoutExpired):
        first = []
    identity = f"{real} {shlex.join(cc[1:])} | {first[0] if first else 'unknown version'}"
    if memo is not None and first:
        try:
            memo.parent.mkdir(parents=True, exist_ok=True)
            tmp = memo.with_name(f".{memo.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
            tmp.write_text(identity)
            os.replace(tmp, memo)
        except OSError:
            pass
    return identity


def compiler_identity(cc: Sequence[str] | None = None) -> str:
    """What names the compiler in a build key: its resolved path, its extra arguments and the
    first line of its ``--version`` (e.g. "cc (Debian 12.2.0-14) 12.2.0"); asked once per process
    and, for a lone compiler binary, once per binary (kept in ``<cache>/compilers/``)."""
    cc = list(cc) if cc is not None else find_compiler()
    return "no compiler" if cc is None else _identity(tuple(cc))


def build_key(*parts: bytes | str | Iterable[str], cc: Sequence[str] | None = None) -> str:
    """A build's cache key: SHA-256 (24 hex digits) of its parts and the compiler's identity."""
    h = hashlib.sha256()
    for part in (*parts, compiler_identity(cc)):
        if isinstance(part, str):
            part = part.encode()
        elif not isinstance(part, (bytes, bytearray)):
            part = "\0".join(part).encode()
        h.update(bytes(part) + b"\0\1")
    return h.hexdigest()[:24]


def run_compiler(args: Sequence[str], *, what: str, cc: Sequence[str] | None = None, input: bytes | None = None,
                 failed: type[Exception] = BuildError, not_found: type[Exception] = CompilerNotFoundError,
                 timeout: float = 300.0) -> str:
    """Run the C compiler with ``args``; its warnings (stderr) are returned. A failed compile raises
    ``failed`` with the command and the compiler's messages, no compiler ``not_found``."""
    cc = list(cc) if cc is not None else _require_compiler(not_found)
    cmd = [*cc, *args]
    try:
        proc = subprocess.run(cmd, input=input, capture_output=True, timeout=timeout)
    except FileNotFoundError:
        raise not_found(f"C compiler {cc[0]!r} not found (install gcc, or set $CC to one)",
                        key="$CC", value=cc[0]) from None
    except subprocess.TimeoutExpired:
        raise failed(f"the C compiler {cc[0]} did not finish {what} within {timeout:.0f} s") from None
    if proc.returncode != 0:
        raise failed(f"{what} failed ({shlex.join(cmd)}):\n" + proc.stderr.decode(errors="replace").strip())
    return proc.stderr.decode(errors="replace").strip()


def _touch(path: Path) -> None:
    try:
        path.touch()
    except OSError:  # a read-only cache still serves its builds
        pass


def _last_used(build: Path) -> float:
    try:
        return (build / _STAMP).stat().st_mtime
    except OSError:
        try:
            return build.stat().st_mtime
        except OSError:
            return 0.0


def clean_old_builds(family_dir: Path, keep: Path, *, now: float | None = None) -> list[Path]:
    """Remove ``family_dir``'s builds not used for KEEP_DAYS, and beyond KEEP_BUILDS the least
    recently used ones not used in the last hour; ``keep`` (the build just made) stays. Returns
    what was removed."""
    now = time.time() if now is None else now
    builds = [p for p in family_dir.iterdir() if p.is_dir() and not p.name.startswith(".") and p != keep]
    builds.sort(key=_last_used, reverse=True)  # newest first
    removed = []
    for i, build in enumerate(builds):
        age = now - _last_used(build)
        if age > KEEP_DAYS * 86400 or (i + 1 >= KEEP_BUILDS and age > _RECENT_S):
            shutil.rmtree(build, ignore_errors=True)
            removed.append(build)
    return removed


def cached_build(family: str, key: str, build: Callable[[Path], None], *, ready: Callable[[Path], bool],
                 sub: str | None = None, cache_root: Path | None = None,
                 failed: type[Exception] = BuildError) -> Path:
    """The folder ``<cache>/<family>/<key>[/<sub>]`` holding a finished build, made on first use.

    ``ready(folder)`` says whether a folder holds a finished build; ``build(folder)`` fills an
    empty temporary folder, which is then renamed into place (the first of concurrent builders
    wins, the others discard theirs)."""
    family_dir = Path(cache_root or default_cache_root()) / family
    key_dir = family_dir / key
    final = key_dir / sub if sub else key_dir
    if ready(final):
        _touch(key_dir / _STAMP)
        return final
    parent = final.parent  # the temporary folder is renamed onto final: it must be its sibling
    try:
        parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=f".{sub or key}-{uuid.uuid4().hex[:8]}-", dir=parent))
    except OSError as e:
        raise failed(f"cannot build into the cache {key_dir}: {e}") from None
    try:
        build(work)
        try:
            os.rename(work, final)  # atomic; fails if another builder got there first
        except OSError:
            if not ready(final):
                raise
    except OSError as e:
        raise failed(f"cannot build into the cache {key_dir}: {e}") from None
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
    _touch(key_dir / _STAMP)
    clean_old_builds(family_dir, key_dir)
    return final


# ---------------------------------------------------------------------------
# native hot paths: C extension modules with a pure-Python twin


_LOADED: dict[tuple[str, str, str], ModuleType] = {}  # (name, build key, cache root) -> the loaded module
_ASKED: dict[tuple, ModuleType | None] = {}  # native_module's answers, by what decides them (see there)


def native_mode() -> str:
    """``$DDMR_HIL_NATIVE``: ``auto`` (default: the native module if it is built), ``on`` (build it
    if needed; an error if it cannot be) or ``off`` (the pure-Python path everywhere)."""
    raw = os.environ.get(NATIVE_ENV, "").strip().lower() or "auto"
    aliases = {"1": "on", "yes": "on", "true": "on", "0": "off", "no": "off", "false": "off"}
    mode = aliases.get(raw, raw)
    if mode not in NATIVE_MODES:
        raise UserError(f"${NATIVE_ENV} = {os.environ.get(NATIVE_ENV)!r}: must be one of {', '.join(NATIVE_MODES)}",
                        key=f"${NATIVE_ENV}", value=os.environ.get(NATIVE_ENV))
    return mode


def _extension_key(name: str, sources: Sequence[Path], extra_key: str, cc: Sequence[str] | None) -> str:
    texts = [Path(s).read_bytes() for s in sources]
    abi = sysconfig.get_config_var("SOABI") or sys.implementation.cache_tag
    return build_key(name, *texts, " ".join(NATIVE_CFLAGS), abi, sysconfig.get_paths()["include"], extra_key, cc=cc)


def native_module(name: str, sources: Sequence[Path], *, build: bool = False, extra_key: str = "",
                  cache_root: Path | None = None) -> ModuleType | None:
    """The C extension module ``name`` (dotted; init function PyInit_<last part>) compiled from
    ``sources``, or None where the pure-Python twin is to run.

    $DDMR_HIL_NATIVE: ``off`` -> None; ``auto`` -> the cached build if there is one (compiled now
    only with build=True; None without a compiler); ``on`` -> compiled if needed, BuildError if it
    cannot be. Sources not installed (a wheel without them) are the pure-Python twin under
    ``auto``, a BuildError under ``on``. A module is loaded once per process (and put in
    sys.modules under ``name``). ``make setup`` builds every native module, so a checkout set
    up by it runs native."""
    mode = native_mode()
    if mode == "off":
        return None
    sources = [Path(s) for s in sources]
    try:
        stamps = tuple((str(s), st.st_mtime_ns, st.st_size) for s in sources for st in (s.stat(),))
    except OSError:  # an installation without the C sources: the pure-Python twin
        missing = next(s for s in sources if not s.is_file())
        if mode == "on":
            raise BuildError(f"${NATIVE_ENV}=on but {name}'s C source {missing} is not installed") from None
        return None
    # the answer for the same sources (by their stat), mode and compiler setting: callers ask per
    # codec, pose link or recorder, and the build key below reads and hashes every source
    asked = (name, mode, stamps, extra_key, str(cache_root), os.environ.get("CC", ""),
             os.environ.get("DDMR_HIL_CACHE", ""))
    if asked in _ASKED and not (build and _ASKED[asked] is None):
        return _ASKED[asked]
    module = _native_module(name, sources, mode, build=build, extra_key=extra_key, cache_root=cache_root)
    if module is not None:  # a module now loaded answers the asks that found none before
        for k in [k for k, v in _ASKED.items() if k[0] == name and v is None]:
            del _ASKED[k]
    _ASKED[asked] = module
    return module


def say_native(what: str, load: Callable[[], ModuleType | None], source: Path, *, twin: str = "python") -> int:
    """What ``python -m <a compiled path's module>`` does (``make setup`` runs each): build the
    module (or find it cached) with ``load`` and say which path runs, "<what>: native (<file>)"
    or the twin's name, with $DDMR_HIL_NATIVE; 1 (and why) if it cannot be built, else 0."""
    try:
        mod = load()
    except BuildError as e:
        print(f"{what}: cannot build {Path(source).name}: {e}")
        return 1
    print(f"{what}: {'native (' + mod.__file__ + ')' if mod is not None else twin} ({NATIVE_ENV}={native_mode()})")
    return 0


def _native_module(name: str, sources: list[Path], mode: str, *, build: bool, extra_key: str,
                   cache_root: Path | None) -> ModuleType | None:
    cc = find_compiler()
    if cc is None:
        if mode == "on":
            raise CompilerNotFoundError(f"${NATIVE_ENV}=on but there is no C compiler to build {name} "
                                        f"(install gcc, set $CC, or set ${NATIVE_ENV}=auto)",
                                        key="$CC", value=os.environ.get("CC", "cc"))
        return None
    short = name.rsplit(".", 1)[-1]
    file_name = short + importlib.machinery.EXTENSION_SUFFIXES[0]
    key = _extension_key(name, sources, extra_key, cc)
    memo = (name, key, str(cache_root))
    if memo in _LOADED:  # once per process: every codec and recorder asks
        return _LOADED[memo]
    family = f"native/{name}"  # a family per module: one module's builds never push out another's
    if not (Path(cache_root or default_cache_root()) / family / key / file_name).is_file() and not (build or mode == "on"):
        return None

    def compile_into(folder: Path) -> None:
        include = sysconfig.get_paths()["include"]
        run_compiler([*NATIVE_CFLAGS, "-I", include, *map(str, sources), "-o", str(folder / file_name)],
                     what=f"compiling the native module {name}", cc=cc)

    folder = cached_build(family, key, compile_into, ready=lambda f: (f / file_name).is_file(),
                          cache_root=cache_root)
    spec = importlib.util.spec_from_file_location(name, folder / file_name)
    if spec is None or spec.loader is None:
        raise BuildError(f"cannot load the native module {name} from {folder / file_name}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    _LOADED[memo] = sys.modules[name] = module
    return module
