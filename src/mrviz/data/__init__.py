"""Data for the demo: the Stanford bunny shipped in the package (``bunny.npz``,
attribution in ``README.md`` here) and the lookup of the real data folder."""

from __future__ import annotations

import os
from importlib import resources

import numpy as np


def checkout_data_dir() -> str | None:
    """``shared/data`` beside the source checkout this package runs from (or
    beside the folder holding it, as for a git worktree), if there is one."""
    src = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    checkout = os.path.dirname(src)
    if os.path.basename(src) != "src" or not os.path.isfile(
            os.path.join(checkout, "pyproject.toml")):
        return None  # an installed package, not a checkout
    for up in (os.path.dirname(checkout), os.path.dirname(os.path.dirname(checkout))):
        d = os.path.join(up, "shared", "data")
        if os.path.isdir(d):
            return d
    return None


def packaged_bunny() -> tuple[np.ndarray, np.ndarray] | None:
    """The packaged bunny, or None when the package was installed without it.

    Returns
    -------
    vertices : numpy.ndarray, shape (42411, 3), float32
    faces : numpy.ndarray, shape (84818, 3), int64
    """
    f = resources.files("mrviz.data").joinpath("bunny.npz")
    if not f.is_file():
        return None
    with f.open("rb") as fh, np.load(fh) as z:
        return z["vertices"], z["faces"].astype(np.int64)
