"""The files the command line ships with, found with importlib.resources.

``scenarios/`` and ``sweeps/`` are package data of ``hil`` (``hil/scenarios``
and ``hil/sweeps`` link to the top-level folders of a checkout; the wheel
carries the files), so ``ddmr-hil demo`` and ``ddmr-hil paper`` work from any
folder after a plain ``pip install``, not only in the source tree.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def packaged(*parts: str) -> Path:
    """The path of a shipped file or folder, e.g. ``packaged("scenarios", "circle.toml")``.

    A path on disk (scenario files name other files relative to themselves), so the
    package must be installed unzipped, as pip installs wheels.
    """
    resource = files("hil").joinpath(*parts)
    path = Path(str(resource)).resolve()  # in a checkout: the top-level folder the link points to
    if not path.exists():
        raise FileNotFoundError(f"{'/'.join(parts)} is not shipped with this installation of ddmr-hil "
                                f"(looked in {path}); reinstall the package")
    return path
