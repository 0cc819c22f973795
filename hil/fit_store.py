"""The fractional operator's sum-of-exponentials fits, kept on disk between runs.

Every run fits twice at start-up (the runner's scenario check and the controller
process each build the controller), and the first fit in a process costs
scipy's import (0.2-0.3 s). controller.fractional asks an installed
:class:`~controller.fractional.FitStore` before fitting; this one keeps each
fit as an .npz under the build cache (``$DDMR_HIL_CACHE``, default
``~/.cache/ddmr-hil``), in ``soe-fits/``, named by a hash of the fit's
arguments, the source of controller/fractional.py and the numpy and scipy
versions: a change to any of them fits anew. The arrays are stored exactly
(float64), so a stored fit is the fit. A store that cannot be read or written
(a read-only home, a torn file) is no error: the fit is computed as without it.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from importlib import metadata
from pathlib import Path

import numpy as np

from controller import fractional
from ddmr_build import default_cache_root

FAMILY = "soe-fits"


def _versions() -> str:
    parts = [hashlib.sha256(Path(fractional.__file__).read_bytes()).hexdigest(), np.__version__]
    try:
        parts.append(metadata.version("scipy"))
    except metadata.PackageNotFoundError:
        parts.append("no-scipy")
    return "|".join(parts)


class DiskFitStore(fractional.FitStore):
    def __init__(self, root: Path | None = None):
        self.folder = (root if root is not None else default_cache_root()) / FAMILY
        self._versions: str | None = None

    def _name(self, key: tuple[float, int, int, int]) -> tuple[str, Path]:
        if self._versions is None:
            self._versions = _versions()
        alpha, window, horizon, per_decade = key
        text = f"{float(alpha).hex()}|{window}|{horizon}|{per_decade}|{self._versions}"
        return text, self.folder / (hashlib.sha256(text.encode()).hexdigest()[:32] + ".npz")

    def load(self, key):
        text, path = self._name(key)
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) != text:
                    return None
                r, c, err = z["r"], z["c"], float(z["err"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            return None
        if r.dtype != np.float64 or c.dtype != np.float64 or r.ndim != 1 or r.shape != c.shape:
            return None
        return r, c, err

    def save(self, key, r, c, err) -> None:
        text, path = self._name(key)
        tmp = None
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.folder, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                np.savez(f, key=np.array(text), r=r, c=c, err=np.array(err))
            os.replace(tmp, path)  # whole or not at all: another process may read it now
        except OSError:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)


def install(root: Path | None = None) -> fractional.FitStore:
    """Make controller.fractional keep its fits on disk; returns the store it had."""
    return fractional.set_fit_store(DiskFitStore(root))
