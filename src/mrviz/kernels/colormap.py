"""Named colormaps as small lookup tables.

Each map is a handful of control points (sampled from the published maps:
matplotlib's viridis and magma, Moreland's cool-warm, a black-body "hot") that
:func:`lut` interpolates linearly to a ``(n, 3)`` uint8 table.
"""

from __future__ import annotations

import numpy as np

_POINTS: dict[str, list[tuple[float, float, float, float]]] = {
    "viridis": [
        (0.0, 0.267004, 0.004874, 0.329415), (0.125, 0.282623, 0.140926, 0.457517),
        (0.25, 0.253935, 0.265254, 0.529983), (0.375, 0.206756, 0.371758, 0.553117),
        (0.5, 0.163625, 0.471133, 0.558148), (0.625, 0.127568, 0.566949, 0.550556),
        (0.75, 0.134692, 0.658636, 0.517649), (0.875, 0.266941, 0.748751, 0.440573),
        (0.9375, 0.565498, 0.842430, 0.262877), (1.0, 0.993248, 0.906157, 0.143936),
    ],
    "magma": [
        (0.0, 0.001462, 0.000466, 0.013866), (0.125, 0.078815, 0.054184, 0.211667),
        (0.25, 0.232077, 0.059889, 0.437695), (0.375, 0.390384, 0.100379, 0.501864),
        (0.5, 0.550287, 0.161158, 0.505719), (0.625, 0.716387, 0.214982, 0.475290),
        (0.75, 0.868793, 0.287728, 0.409303), (0.875, 0.967671, 0.439703, 0.359810),
        (0.9375, 0.994738, 0.624350, 0.427397), (1.0, 0.987053, 0.991438, 0.749504),
    ],
    "coolwarm": [
        (0.0, 0.2298, 0.2987, 0.7537), (0.25, 0.5543, 0.6901, 0.9955),
        (0.5, 0.8654, 0.8654, 0.8654), (0.75, 0.9567, 0.5980, 0.4773),
        (1.0, 0.7057, 0.0156, 0.1502),
    ],
    "hot": [
        (0.0, 0.0416, 0.0, 0.0), (0.365, 1.0, 0.0, 0.0), (0.746, 1.0, 1.0, 0.0),
        (1.0, 1.0, 1.0, 1.0),
    ],
    "gray": [(0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0)],
}

NAMES = tuple(sorted(_POINTS))


def lut(name: str, n: int = 256) -> np.ndarray:
    """The colormap ``name`` as a lookup table.

    Parameters
    ----------
    name : str
        One of :data:`NAMES` (``"gray"``/``"grey"`` are the same).
    n : int
        Table length.

    Returns
    -------
    numpy.ndarray, shape (n, 3), uint8
    """
    key = "gray" if name == "grey" else name
    if key not in _POINTS:
        raise ValueError(f"unknown colormap {name!r} (choose from {', '.join(NAMES)})")
    pts = np.asarray(_POINTS[key], np.float64)
    x = np.linspace(0.0, 1.0, n)
    rgb = np.stack([np.interp(x, pts[:, 0], pts[:, c]) for c in (1, 2, 3)], axis=1)
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
