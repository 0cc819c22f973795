"""ddmr_build, the one compile-and-cache builder: keys that follow the compiler, old builds cleaned,
native modules chosen by $DDMR_HIL_NATIVE. The FMU's and the broker's own build tests are in
test_fmu_build.py and test_canbus_broker_c.py."""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

import ddmr_build
from ddmr_errors import UserError
from hil.canbus.broker_build import build_broker
from plant_fmu import build as fmu_build

REAL_CC = shutil.which("gcc") or shutil.which("cc")
needs_cc = pytest.mark.skipif(REAL_CC is None, reason="no C compiler (cc/gcc)")


def _compiler(tmp_path: Path, version: str) -> tuple[str, Path]:
    """A real compiler behind a wrapper that says ``version`` to --version and logs each compile."""
    log = tmp_path / f"cc-{version}.log"
    wrapper = tmp_path / f"cc-{version}"
    wrapper.write_text(f'#!/bin/sh\nif [ "$1" = --version ]; then echo "fakecc {version}"; exit 0; fi\n'
                       f'echo run >> "{log}"\nexec {REAL_CC} "$@"\n')
    wrapper.chmod(0o755)
    return str(wrapper), log


def _runs(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


@needs_cc
def test_a_new_compiler_version_rebuilds_the_broker_and_the_fmu_key_follows(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    old_cc, old_log = _compiler(tmp_path, "11.1")
    new_cc, new_log = _compiler(tmp_path, "12.2")
    monkeypatch.setenv("CC", old_cc)
    old_exe = build_broker(cache_root=cache)
    old_fmu_key = fmu_build.cache_key()
    assert build_broker(cache_root=cache) == old_exe and _runs(old_log) == 1  # cached under the same compiler
    monkeypatch.setenv("CC", new_cc)
    new_exe = build_broker(cache_root=cache)
    assert new_exe != old_exe and _runs(new_log) == 1  # same source, other compiler: compiled again
    assert fmu_build.cache_key() != old_fmu_key
    assert "fakecc 12.2" in ddmr_build.compiler_identity()


def test_the_key_names_the_compiler_path_and_version(tmp_path, monkeypatch):
    if REAL_CC is None:
        pytest.skip("no C compiler")
    cc, _ = _compiler(tmp_path, "9.9")
    identity = ddmr_build.compiler_identity([cc])
    assert identity.startswith(os.path.realpath(cc)) and identity.endswith("fakecc 9.9")
    assert ddmr_build.build_key("x", cc=[cc]) != ddmr_build.build_key("x", cc=[REAL_CC])
    assert ddmr_build.build_key("x", cc=[cc]) == ddmr_build.build_key("x", cc=[cc])
    assert ddmr_build.build_key("x", cc=[cc]) != ddmr_build.build_key("y", cc=[cc])


def _old_build(family: Path, name: str, age_s: float) -> Path:
    d = family / name
    d.mkdir(parents=True)
    (d / "artefact").write_text(name)
    stamp = d / ".last-used"
    stamp.touch()
    then = time.time() - age_s
    os.utime(stamp, (then, then))
    return d


def test_old_builds_are_cleaned_by_age_and_count_but_recent_ones_stay(tmp_path):
    family = tmp_path / "fam"
    stale = _old_build(family, "stale", (ddmr_build.KEEP_DAYS + 1) * 86400)
    recent = [_old_build(family, f"recent{i}", 60.0 * i) for i in range(ddmr_build.KEEP_BUILDS + 2)]
    middle = [_old_build(family, f"day{i}", 86400.0 * (1 + i / 10)) for i in range(3)]

    def make(folder: Path) -> None:
        (folder / "artefact").write_text("new")

    new = ddmr_build.cached_build("fam", "new", make, ready=lambda f: (f / "artefact").is_file(),
                                  cache_root=tmp_path)
    left = {p.name for p in family.iterdir()}
    assert new.name in left and (new / "artefact").read_text() == "new"
    assert stale.name not in left  # unused for longer than KEEP_DAYS
    assert {p.name for p in recent} <= left  # used within the hour: another checkout's, kept whatever the count
    assert not {p.name for p in middle} & left  # a day old and beyond KEEP_BUILDS: the least recently used go


_EXT = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
static PyObject *twice(PyObject *self, PyObject *arg) {
    long v = PyLong_AsLong(arg);
    if (v == -1 && PyErr_Occurred()) return NULL;
    return PyLong_FromLong(2 * v);
}
static PyMethodDef methods[] = {{"twice", twice, METH_O, "2 x"}, {NULL, NULL, 0, NULL}};
static struct PyModuleDef mod = {PyModuleDef_HEAD_INIT, "_probe_ext", NULL, -1, methods};
PyMODINIT_FUNC PyInit__probe_ext(void) { return PyModule_Create(&mod); }
"""


@needs_cc
def test_native_module_follows_the_mode(tmp_path, monkeypatch):
    src = tmp_path / "probe_ext.c"
    src.write_text(_EXT)
    cache = tmp_path / "cache"
    monkeypatch.setenv(ddmr_build.NATIVE_ENV, "auto")
    assert ddmr_build.native_module("tests._probe_ext", [src], cache_root=cache) is None  # auto: not built yet
    built = ddmr_build.native_module("tests._probe_ext", [src], build=True, cache_root=cache)
    assert built is not None and built.twice(21) == 42
    assert ddmr_build.native_module("tests._probe_ext", [src], cache_root=cache).twice(-4) == -8  # auto: cached
    monkeypatch.setenv(ddmr_build.NATIVE_ENV, "off")
    assert ddmr_build.native_module("tests._probe_ext", [src], build=True, cache_root=cache) is None
    monkeypatch.setenv(ddmr_build.NATIVE_ENV, "on")
    src.write_text(_EXT.replace("2 * v", "3 * v"))  # a changed source is a new build, made under "on"
    assert ddmr_build.native_module("tests._probe_ext", [src], cache_root=cache).twice(2) == 6
    assert len([p for p in (cache / "native" / "tests._probe_ext").iterdir() if p.is_dir()]) == 2


def test_native_mode_errors_name_the_variable(tmp_path, monkeypatch):
    monkeypatch.setenv(ddmr_build.NATIVE_ENV, "sometimes")
    with pytest.raises(UserError, match=r"\$DDMR_HIL_NATIVE = 'sometimes': must be one of auto, on, off"):
        ddmr_build.native_mode()
    monkeypatch.setenv(ddmr_build.NATIVE_ENV, "on")
    with pytest.raises(ddmr_build.BuildError, match=r"tests\._nothing's C source .*x\.c is not installed"):
        ddmr_build.native_module("tests._nothing", [tmp_path / "x.c"], cache_root=tmp_path)
    (tmp_path / "x.c").write_text("int x;\n")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(ddmr_build.CompilerNotFoundError, match="no C compiler") as err:
        ddmr_build.native_module("tests._nothing", [tmp_path / "x.c"], cache_root=tmp_path)
    assert err.value.key == "$CC"
    monkeypatch.setenv(ddmr_build.NATIVE_ENV, "auto")
    assert ddmr_build.native_module("tests._nothing", [tmp_path / "x.c"], cache_root=tmp_path) is None


@needs_cc
def test_a_compile_error_names_the_command_and_leaves_nothing(tmp_path):
    src = tmp_path / "bad.c"
    src.write_text("this is not C;\n")
    with pytest.raises(ddmr_build.BuildError, match=r"compiling the native module tests\._bad failed .*bad\.c"):
        ddmr_build.native_module("tests._bad", [src], build=True, cache_root=tmp_path)
    family = tmp_path / "native" / "tests._bad"
    assert not [p for p in family.rglob("*") if p.is_file() and p.name != ".last-used"]


def test_the_compiler_version_is_asked_once_per_binary_and_again_after_an_upgrade(tmp_path, monkeypatch):
    monkeypatch.setenv("DDMR_HIL_CACHE", str(tmp_path / "cache"))
    asked = tmp_path / "asked.log"
    cc = tmp_path / "cc"

    def install(version: str) -> None:
        cc.write_text(f'#!/bin/sh\necho asked >> "{asked}"\necho "fakecc {version}"\n')
        cc.chmod(0o755)

    install("1.0")
    assert ddmr_build.compiler_identity([str(cc)]).endswith("fakecc 1.0") and _runs(asked) == 1
    ddmr_build._identity.cache_clear()  # a new process
    assert ddmr_build.compiler_identity([str(cc)]).endswith("fakecc 1.0") and _runs(asked) == 1  # from the cache
    time.sleep(0.01)
    install("2.0-upgraded")  # the binary replaced: size and times change
    ddmr_build._identity.cache_clear()
    assert ddmr_build.compiler_identity([str(cc)]).endswith("fakecc 2.0-upgraded") and _runs(asked) == 2
