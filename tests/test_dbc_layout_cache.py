"""The DBC layout cache (hil.frames.dbc_layout): the codecs written from the cached layouts are
the ones written from cantools' reading of the DBC, and a process with the cache warm does not
import cantools."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from hil import frames
from hil.frames import DBC_PATH, LAYOUT_FAMILY, _GeneratedCodec, _native_layout, dbc_layout, dbc_timing_and_e2e

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setattr(frames, "_LAYOUTS", {})  # no layout this process already read
    return tmp_path / "cache"


def _cached(dbc_path, cache):
    """The layout as a new process reads it: from the file the first call wrote."""
    dbc_layout(dbc_path, cache_root=cache)
    frames._LAYOUTS.clear()
    got = dbc_layout(dbc_path, cache_root=cache)
    assert type(got).__name__ == "_CachedDatabase"
    return got


def test_the_cached_layouts_write_the_codecs_cantools_layouts_write(cache):
    db = cantools.database.load_file(str(DBC_PATH))
    cached = _cached(DBC_PATH, cache)
    assert [m.name for m in cached.messages] == [m.name for m in db.messages]
    assert dbc_timing_and_e2e(cached) == dbc_timing_and_e2e(db)
    from hil import wire_native

    native = wire_native.module(build=True)
    _, e2e = dbc_timing_and_e2e(db)
    for m in db.messages:
        c = cached.get_message_by_frame_id(m.frame_id)
        assert (c.name, c.frame_id, c.length, c.cycle_time) == (m.name, m.frame_id, m.length, m.cycle_time)
        assert c.senders == m.senders  # the bus guard's node ids come from them
        crc = e2e[m.frame_id].crc if m.frame_id in e2e else None
        # the generated source holds every constant of the layout (shifts, masks, range, scale) by repr
        assert _GeneratedCodec(c, crc=crc).source == _GeneratedCodec(m, crc=crc).source
        for s, cs in zip(m.signals, c.signals):
            for k in ("minimum", "maximum"):
                assert type(getattr(cs, k)) is type(getattr(s, k)) and getattr(cs, k) == getattr(s, k)
            assert type(cs.conversion.scale) is type(s.conversion.scale)
        if native is not None:
            a, b = _native_layout(native, c, crc), _native_layout(native, m, crc)
            names = [s.name for s in m.signals if s.name != crc]
            for values in ((0,) * len(names), tuple(range(1, len(names) + 1)), (-3.25,) * len(names)):
                assert a.encode(*values) == b.encode(*values)
                assert a.decode(a.encode(*values)) == b.decode(b.encode(*values))


def test_a_frame_codec_from_the_cache_codes_as_the_cantools_one(cache, monkeypatch):
    monkeypatch.setenv("DDMR_HIL_CACHE", str(cache))
    fresh = frames.FrameCodec(native=False)  # cantools read the DBC and the layout was written
    frames._LAYOUTS.clear()
    monkeypatch.setattr(frames, "load_dbc", lambda *_: pytest.fail("cantools asked for with the cache warm"))
    warm = frames.FrameCodec(native=False)
    assert {i: c.source for i, c in warm.codecs.items()} == {i: c.source for i, c in fresh.codecs.items()}
    assert (warm.step_modulo, warm.cycle_times, warm.e2e) == (fresh.step_modulo, fresh.cycle_times, fresh.e2e)
    msg = warm.torque_command(1.234567, -20.0, enable=True, step=4100, ctrl_fault=False)
    assert msg.data == fresh.torque_command(1.234567, -20.0, enable=True, step=4100, ctrl_fault=False).data


def test_a_torn_or_foreign_cache_file_is_written_anew(cache):
    _cached(DBC_PATH, cache)
    (path,) = (cache / LAYOUT_FAMILY).glob("*.json")
    good = path.read_bytes()
    for bad in (good[: len(good) // 2], b"[]", json.dumps({**json.loads(good), "sha256": "0" * 64}).encode()):
        path.write_bytes(bad)
        frames._LAYOUTS.clear()
        assert type(dbc_layout(DBC_PATH, cache_root=cache)).__name__ == "Database"  # cantools', as without a cache
        assert path.read_bytes() == good


def test_the_cache_is_keyed_by_the_dbc_content(cache, tmp_path):
    edited = tmp_path / "edited.dbc"
    edited.write_text(DBC_PATH.read_text().replace("BO_ 128 Sync: 8 SIM", "BO_ 129 Sync: 8 SIM"))
    assert "BO_ 129 Sync" in edited.read_text()
    assert [m.frame_id for m in _cached(DBC_PATH, cache).messages][0] == 0x80
    assert [m.frame_id for m in _cached(edited, cache).messages][0] == 0x81
    assert len(list((cache / LAYOUT_FAMILY).glob("*.json"))) == 2


def test_a_layout_the_cache_does_not_describe_stays_cantools(cache, tmp_path):
    # an integer offset (cantools' LinearIntegerConversion) is not among the cached kinds
    path = tmp_path / "other.dbc"
    path.write_text('VERSION ""\nBU_: A B\nBO_ 273 Other: 8 A\n SG_ mode : 23|3@0+ (1,2) [2|9] "" B\n')
    assert type(dbc_layout(path, cache_root=cache)).__name__ == "Database"
    assert not (cache / LAYOUT_FAMILY).exists() or not list((cache / LAYOUT_FAMILY).glob("*.json"))


def test_the_controller_process_imports_no_cantools_with_the_cache_warm(tmp_path):
    env = {**{k: v for k, v in os.environ.items() if k != frames.CODEC_ENV}, "DDMR_HIL_CACHE": str(tmp_path / "cache")}
    code = ("import sys; import hil.controller_process, hil.scenario, hil.node; from hil.mavlink import PoseReceiver; "
            "from hil.frames import FrameCodec; FrameCodec(); print('cantools' in sys.modules)")
    runs = [subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                           check=True).stdout.strip() for _ in range(2)]
    assert runs == ["True", "False"]  # the first process wrote the cache, the second read it


def test_the_bus_guard_takes_the_dbc_senders_from_the_cache_without_cantools(tmp_path):
    """The runner's guard reads which ids are the controller's and the sim side's from the cached
    layout: a warm process builds it without importing cantools, with the ids cantools gives."""
    env = {**{k: v for k, v in os.environ.items() if k != frames.CODEC_ENV}, "DDMR_HIL_CACHE": str(tmp_path / "cache")}
    code = ("import sys; from hil.frames import FrameCodec; from hil.bus_guard import BusGuard; "
            "g = BusGuard(FrameCodec()); print(sorted(g.controller_ids), sorted(g.sim_ids), 'cantools' in sys.modules)")
    runs = [subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                           check=True).stdout.strip() for _ in range(2)]
    db = cantools.database.load_file(str(DBC_PATH))
    want_ctl = sorted(m.frame_id for m in db.messages if "CONTROLLER" in m.senders)
    want_sim = sorted(m.frame_id for m in db.messages if {"SIM", "DRIVES"} & set(m.senders))
    assert want_ctl and want_sim
    assert runs == [f"{want_ctl} {want_sim} True", f"{want_ctl} {want_sim} False"]
