"""Piecewise-linear transfer functions: scalar -> emission colour and opacity.

A transfer function is a list of control points ``(s, r, g, b, opacity)``
with ascending ``s``. Colour (0..1) and opacity are linear between control
points and constant beyond the first and last. The opacity is an extinction
coefficient **per unit length** (``sigma``): a slab of thickness ``L`` with
constant ``sigma`` lets ``exp(-sigma L)`` of the light through, so an image
does not depend on the mesh resolution or the sampling step.

Control points may be given in the data's own scalar units or normalized to
``0..1`` over a range (the data range by default), and the opacity per world
unit or per length of the bounding-box diagonal (presets use the latter, so a
preset looks alike on a millimetre and a metre mesh). :meth:`TransferFunction.resolve`
turns both into absolute units.

JSON file format::

    {"points": [[s, r, g, b, opacity], ...],   # two or more, s ascending
     "scalar": "data" | "normalized",           # default "data"
     "range": [lo, hi],                         # for "normalized" (default: data range)
     "length": "world" | "diagonal"}            # opacity per ... (default "world")
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from mrviz.kernels.colormap import NAMES as COLORMAP_NAMES
from mrviz.kernels.colormap import lut

#: Opacity (per diagonal length) at the top of a preset's ramp.
PRESET_DENSITY = 6.0


@dataclass(frozen=True)
class TransferFunction:
    """A piecewise-linear colour + opacity transfer function.

    Attributes
    ----------
    points : numpy.ndarray, shape (n, 5), float64
        Rows ``(s, r, g, b, opacity)``, ``s`` non-decreasing, ``n >= 1``.
    normalized : bool
        ``s`` is in ``0..1`` over ``range`` (or the data range).
    range : (float, float) or None
        Scalar range for normalized points (None: the data's).
    per_diagonal : bool
        Opacity is per length of the bounding-box diagonal (else per world unit).
    name : str
    """

    points: np.ndarray
    normalized: bool = False
    range: tuple | None = None
    per_diagonal: bool = False
    name: str = ""

    def resolve(self, data_range: tuple[float, float] | None, diagonal: float
                ) -> ResolvedTF:
        """Absolute scalar positions and opacity per world unit.

        Parameters
        ----------
        data_range : (lo, hi)
            Scalar range of the data (used by normalized points without ``range``).
        diagonal : float
            Bounding-box diagonal in world units (used by ``per_diagonal``).
        """
        p = np.array(self.points, np.float64)
        if self.normalized:
            lo, hi = self.range if self.range is not None else (data_range or (0.0, 1.0))
            lo, hi = float(lo), float(hi)
            if hi == lo:  # constant data: keep the ramp's order around the value
                hi = lo + 1.0
            p[:, 0] = lo + p[:, 0] * (hi - lo)
        if self.per_diagonal:
            p[:, 4] = p[:, 4] / (diagonal if diagonal > 0 else 1.0)
        return ResolvedTF(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1:4]),
                          np.ascontiguousarray(p[:, 4]))


@dataclass(frozen=True)
class ResolvedTF:
    """A transfer function in data units, as the kernels take it.

    Attributes
    ----------
    xs : numpy.ndarray, shape (n,), float64
        Scalar positions (non-decreasing).
    rgb : numpy.ndarray, shape (n, 3), float64
        Emission colour 0..1.
    sigma : numpy.ndarray, shape (n,), float64
        Extinction per world unit (>= 0).
    """

    xs: np.ndarray
    rgb: np.ndarray
    sigma: np.ndarray

    def __call__(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour ``(..., 3)`` and sigma ``(...)`` at scalars ``s`` (numpy, for tests)."""
        s = np.asarray(s, np.float64)
        rgb = np.stack([np.interp(s, self.xs, self.rgb[:, c]) for c in range(3)], axis=-1)
        return rgb, np.interp(s, self.xs, self.sigma)


def _check_points(points, where: str) -> np.ndarray:
    try:
        p = np.asarray(points, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: points must be a list of [s, r, g, b, opacity] rows") \
            from None
    if p.ndim != 2 or p.shape[1] != 5 or len(p) < 1:
        raise ValueError(f"{where}: points must be a list of [s, r, g, b, opacity] rows, "
                         f"got shape {list(p.shape)}")
    if not np.isfinite(p).all():
        raise ValueError(f"{where}: points must be finite numbers")
    if (np.diff(p[:, 0]) < 0).any():
        raise ValueError(f"{where}: scalar positions must be ascending")
    if ((p[:, 1:4] < 0) | (p[:, 1:4] > 1)).any():
        raise ValueError(f"{where}: colours must be in 0..1")
    if (p[:, 4] < 0).any():
        raise ValueError(f"{where}: opacities must be >= 0 (per unit length)")
    return p


def from_points(points, *, normalized: bool = False, range: tuple | None = None,
                per_diagonal: bool = False, name: str = "custom") -> TransferFunction:
    """A transfer function from rows ``(s, r, g, b, opacity)`` (validated).

    Raises
    ------
    ValueError
        Malformed points (the message says which rule they break).
    """
    p = _check_points(points, name)
    if range is not None:
        range = (float(range[0]), float(range[1]))
        if not (math.isfinite(range[0]) and math.isfinite(range[1]) and range[1] > range[0]):
            raise ValueError(f"{name}: range must be two finite numbers lo < hi")
    return TransferFunction(p, normalized, range, per_diagonal, name)


def constant(color=(1.0, 1.0, 1.0), opacity: float = 1.0) -> TransferFunction:
    """The same colour and opacity (per world unit) for every scalar."""
    return from_points([[0.0, *color, opacity]], name="constant")


def _colormap_ramp(name: str, n: int = 9) -> np.ndarray:
    table = lut(name, n).astype(np.float64) / 255.0
    x = np.linspace(0.0, 1.0, n)
    return np.c_[x, table, x * PRESET_DENSITY]


def preset(name: str) -> TransferFunction:
    """A named preset over the data range, opacity per diagonal length.

    * a colormap name (``viridis``, ``magma``, ``coolwarm``, ``hot``, ``gray``):
      its colours with opacity rising linearly from 0 to :data:`PRESET_DENSITY`;
    * ``tent``: white, opacity peaking at mid-range (a soft isosurface);
    * ``flat``: white, constant opacity.
    """
    if name in COLORMAP_NAMES or name == "grey":
        pts = _colormap_ramp("gray" if name == "grey" else name)
    elif name == "tent":
        pts = [[0.0, 1, 1, 1, 0.0], [0.4, 1, 1, 1, 0.0], [0.5, 1, 0.9, 0.7, PRESET_DENSITY * 2],
               [0.6, 1, 1, 1, 0.0], [1.0, 1, 1, 1, 0.0]]
    elif name == "flat":
        pts = [[0.0, 1, 1, 1, 1.0]]
    else:
        raise ValueError(f"unknown transfer function preset {name!r} "
                         f"(choose from {', '.join(PRESETS)}, or give a .json file)")
    return from_points(pts, normalized=True, per_diagonal=True, name=name)


PRESETS = (*COLORMAP_NAMES, "tent", "flat")


def load(path: str) -> TransferFunction:
    """Read a transfer function JSON file (format in the module docstring).

    Raises
    ------
    ValueError
        Unreadable file, bad JSON, or malformed contents; the message starts
        with the path.
    """
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
    if not isinstance(doc, dict) or "points" not in doc:
        raise ValueError(f"{path}: expected an object with \"points\": [[s, r, g, b, opacity], "
                         "...]")
    unknown = set(doc) - {"points", "scalar", "range", "length", "name"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)} (allowed: points, scalar, "
                         "range, length, name)")
    scalar = doc.get("scalar", "data")
    length = doc.get("length", "world")
    if scalar not in ("data", "normalized"):
        raise ValueError(f"{path}: \"scalar\" must be \"data\" or \"normalized\", got {scalar!r}")
    if length not in ("world", "diagonal"):
        raise ValueError(f"{path}: \"length\" must be \"world\" or \"diagonal\", got {length!r}")
    rng = doc.get("range")
    if rng is not None and (not isinstance(rng, list) or len(rng) != 2):
        raise ValueError(f"{path}: \"range\" must be [lo, hi]")
    try:
        return from_points(doc["points"], normalized=scalar == "normalized", range=rng,
                           per_diagonal=length == "diagonal", name=str(doc.get("name") or path))
    except (TypeError, ValueError) as e:
        msg = str(e)
        raise ValueError(msg if msg.startswith(path) else f"{path}: {msg}") from None


def get(tf) -> TransferFunction:
    """A :class:`TransferFunction` from itself, a preset name or a JSON path."""
    if isinstance(tf, TransferFunction):
        return tf
    if isinstance(tf, (str, os.PathLike)):
        s = os.fspath(tf)
        if s.lower().endswith(".json") or os.path.sep in s or os.path.exists(s):
            return load(s)
        return preset(s)
    raise ValueError(f"transfer function: expected a preset name, a .json path or a "
                     f"TransferFunction, got {type(tf).__name__}")
