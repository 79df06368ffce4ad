"""Where the folders the product ships beside its code are: ``configs/``, ``benchmarks/``.

From a checkout (and an editable install of one) they are the top-level folders, the source
of truth. A wheel has no top-level folders, so its build (setup.py ``build_py``) copies them
into this package as ``storage/_data/<name>``; a non-editable install finds them there.
The shipped copy wins when both exist: beside an installed package, ``site-packages/configs``
would be any distribution's folder, not ours.
"""
from __future__ import annotations

from pathlib import Path

from storage.errors import ReefMapError

PACKAGE_DATA = Path(__file__).resolve().parent / "_data"    # the wheel's copies
CHECKOUT = Path(__file__).resolve().parents[1]              # the source tree, when run from one


def data_dir(name: str) -> Path:
    """The shipped folder ``name`` ("configs" | "benchmarks"); ReefMapError if neither copy exists."""
    for d in (PACKAGE_DATA / name, CHECKOUT / name):
        if d.is_dir():
            return d
    raise ReefMapError(f"{name}/ not found: neither {PACKAGE_DATA / name} (a wheel install) nor "
                       f"{CHECKOUT / name} (a checkout); reinstall reefmapgs from a wheel or a checkout")
