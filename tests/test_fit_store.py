"""The on-disk store of the fractional operator's fits (hil/fit_store.py): a stored fit is the fit."""
import numpy as np
import pytest

from controller import fractional
from controller.fractional import GLSOE, soe_fit
from hil import fit_store

ALPHA = 0.8125  # not the scenarios' alpha: a key no other test has cached in this process


@pytest.fixture
def store(tmp_path):
    previous = fit_store.install(tmp_path)
    saved = dict(fractional._SOE_CACHE)
    fractional._SOE_CACHE.clear()
    yield fractional._FIT_STORE
    fractional.set_fit_store(previous)
    fractional._SOE_CACHE.clear()
    fractional._SOE_CACHE.update(saved)


def _key(alpha=ALPHA):
    return (float(alpha), fractional.SOE_WINDOW, int(fractional.SOE_HORIZON), fractional.SOE_PER_DECADE)


def test_a_fit_is_stored_and_read_back_bit_for_bit(store):
    r, c, err = soe_fit(ALPHA)  # fitted (nothing stored yet), then saved
    files = list(store.folder.glob("*.npz"))
    assert len(files) == 1
    got = store.load(_key())
    assert got is not None
    assert got[0].tobytes() == r.tobytes() and got[1].tobytes() == c.tobytes() and got[2] == err
    # a new process (an empty in-memory cache) takes the stored fit: the operator's outputs are
    # bit-identical to the freshly fitted one's on the same input
    fresh = GLSOE(ALPHA, 0.01)
    fractional._SOE_CACHE.clear()
    stored = GLSOE(ALPHA, 0.01)
    x = np.sin(np.linspace(0.0, 30.0, 3000))[:, None] * np.array([1.0, -0.5])
    a = np.array([fresh.update(v) for v in x])
    b = np.array([stored.update(v) for v in x])
    assert a.tobytes() == b.tobytes()


def test_another_source_or_library_version_fits_anew(store, monkeypatch):
    soe_fit(ALPHA)
    monkeypatch.setattr(fit_store, "_versions", lambda: "another fractional.py|2.0|1.0")
    other = fit_store.DiskFitStore(store.folder.parent)
    assert other.load(_key()) is None  # another name: never the old version's fit
    assert store.load(_key()) is not None


def test_a_torn_or_foreign_file_is_a_miss_and_the_fit_is_computed(store):
    r, c, err = soe_fit(ALPHA)
    (path,) = store.folder.glob("*.npz")
    path.write_bytes(path.read_bytes()[:100])  # torn
    assert store.load(_key()) is None
    fractional._SOE_CACHE.clear()
    r2, c2, err2 = soe_fit(ALPHA)  # computed again and stored whole
    assert r2.tobytes() == r.tobytes() and c2.tobytes() == c.tobytes() and err2 == err
    assert store.load(_key()) is not None


def test_an_unwritable_store_is_no_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    previous = fit_store.install(blocker)  # its soe-fits folder cannot be made
    try:
        fractional._SOE_CACHE.pop(_key(0.7031), None)
        r, c, err = soe_fit(0.7031)
        assert err <= fractional.SOE_TOLERANCE and r.size == c.size
    finally:
        fractional.set_fit_store(previous)
        fractional._SOE_CACHE.pop(_key(0.7031), None)
