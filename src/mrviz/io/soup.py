"""Triangle soup files: fixed-size little-endian float32 records plus a JSON sidecar.

A record is one triangle: 9 float32 (x0 y0 z0 x1 y1 z1 x2 y2 z2, 36 bytes) or,
with a per-vertex scalar, 12 float32 (the 9 coordinates then s0 s1 s2,
48 bytes). The sidecar ``<file>.json`` records the count, the bounds of the
finite coordinates, the scalar range and the layout, so a reader needs no pass
over the data to frame a camera. Splits are byte ranges of whole records
(:class:`mrviz.job.RecordFileSource` / :class:`mrviz.job.ByteRangeSplit`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from mrviz.errors import InputError
from mrviz.io.atomic import atomic_path

#: One triangle, coordinates only (36 bytes).
SOUP_DTYPE = np.dtype([("v", "<f4", (3, 3))])
#: One triangle with a scalar per vertex (48 bytes).
SOUP_SCALAR_DTYPE = np.dtype([("v", "<f4", (3, 3)), ("s", "<f4", (3,))])

FORMAT = "mrviz-triangle-soup"


def soup_dtype(scalar: bool) -> np.dtype:
    """The record dtype of a soup with or without per-vertex scalars."""
    return SOUP_SCALAR_DTYPE if scalar else SOUP_DTYPE


def sidecar_path(path: str) -> str:
    """``<file>.json``."""
    return str(path) + ".json"


@dataclass
class SoupInfo:
    """What the sidecar (or one pass over the file) says about a soup.

    Attributes
    ----------
    path : str
    count : int
        Triangles.
    scalar : bool
        Records carry a scalar per vertex (48-byte records).
    bounds : numpy.ndarray, shape (2, 3), float64, or None
        Min and max corner of the finite coordinates (None when there are none).
    scalar_range : tuple of float, or None
    """

    path: str
    count: int
    scalar: bool
    bounds: np.ndarray | None
    scalar_range: tuple[float, float] | None = None

    @property
    def dtype(self) -> np.dtype:
        return soup_dtype(self.scalar)


class _Stats:
    """Running bounds / scalar range of finite values."""

    def __init__(self) -> None:
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.slo = np.inf
        self.shi = -np.inf

    def add(self, tris: np.ndarray, scalars: np.ndarray | None) -> None:
        if len(tris):
            pts = tris.reshape(-1, 3)
            ok = np.isfinite(pts).all(axis=1)
            if not ok.all():
                pts = pts[ok]
            if len(pts):
                self.lo = np.minimum(self.lo, pts.min(axis=0))
                self.hi = np.maximum(self.hi, pts.max(axis=0))
        if scalars is not None and len(scalars):
            s = scalars[np.isfinite(scalars)]
            if len(s):
                self.slo = min(self.slo, float(s.min()))
                self.shi = max(self.shi, float(s.max()))

    def bounds(self) -> list | None:
        if not np.all(self.lo <= self.hi):
            return None
        return [self.lo.tolist(), self.hi.tolist()]

    def scalar_range(self) -> list | None:
        return [self.slo, self.shi] if self.slo <= self.shi else None


class SoupWriter:
    """Stream triangles into a soup file and write its sidecar when closed.

    The file and sidecar appear (atomically renamed) only when the block exits
    without error.

    Parameters
    ----------
    path : str
        The soup file; the sidecar is ``path + ".json"``.
    scalar : bool
        Write 48-byte records with a scalar per vertex.

    Examples
    --------
    >>> with SoupWriter("mesh.soup") as w:          # doctest: +SKIP
    ...     w.write(tris)                            # (n, 3, 3) float
    """

    def __init__(self, path: str, scalar: bool = False) -> None:
        self.path = str(path)
        self.scalar = bool(scalar)
        self.count = 0
        self._stats = _Stats()
        self._ctx = atomic_path(self.path)
        self._tmp = self._ctx.__enter__()
        self._f = open(self._tmp, "wb")

    def write(self, tris: np.ndarray, scalars: np.ndarray | None = None) -> None:
        """Append triangles.

        Parameters
        ----------
        tris : numpy.ndarray, shape (n, 3, 3)
            Vertex coordinates.
        scalars : numpy.ndarray, shape (n, 3), optional
            Per-vertex scalar; required when the writer has ``scalar=True``.
        """
        tris = np.asarray(tris)
        if tris.ndim != 3 or tris.shape[1:] != (3, 3):
            raise ValueError(f"triangles must have shape (n, 3, 3), got {tris.shape}")
        n = len(tris)
        if self.scalar:
            if scalars is None:
                raise ValueError("this soup has per-vertex scalars: pass scalars (n, 3)")
            scalars = np.asarray(scalars).reshape(n, 3)
            rec = np.empty(n, SOUP_SCALAR_DTYPE)
            rec["v"] = tris
            rec["s"] = scalars
        else:
            rec = np.ascontiguousarray(tris, dtype="<f4").reshape(n, 9)
        rec.tofile(self._f)
        self._stats.add(tris, scalars if self.scalar else None)
        self.count += n

    def sidecar(self) -> dict[str, Any]:
        """The sidecar contents for what was written so far."""
        layout = ["x0", "y0", "z0", "x1", "y1", "z1", "x2", "y2", "z2"]
        if self.scalar:
            layout += ["s0", "s1", "s2"]
        return {
            "format": FORMAT,
            "version": 1,
            "count": self.count,
            "record_bytes": soup_dtype(self.scalar).itemsize,
            "dtype": "<f4",
            "layout": layout,
            "scalar": self.scalar,
            "bounds": self._stats.bounds(),
            "scalar_range": self._stats.scalar_range() if self.scalar else None,
        }

    def close(self, ok: bool = True) -> None:
        """Finish: flush, write the sidecar, rename both (or discard on ``ok=False``)."""
        if self._f.closed:
            return
        self._f.close()
        if not ok:
            self._ctx.__exit__(RuntimeError, RuntimeError("aborted"), None)
            return
        # The sidecar goes first so a soup file never appears without one.
        with atomic_path(sidecar_path(self.path)) as tmp:
            with open(tmp, "w") as f:
                json.dump(self.sidecar(), f, indent=1)
        self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        self.close(ok=False)

    def __enter__(self) -> SoupWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_soup(path: str, tris: np.ndarray, scalars: np.ndarray | None = None) -> None:
    """Write a whole soup (and its sidecar) at once.

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3)
    scalars : numpy.ndarray, shape (n, 3), optional
    """
    with SoupWriter(path, scalar=scalars is not None) as w:
        w.write(tris, scalars)


def _numbers(value: Any, shape: tuple[int, ...]) -> bool:
    """``value`` is nested lists of real numbers (not bools) of ``shape``."""
    if len(shape) == 0:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, list) and len(value) == shape[0] and all(
        _numbers(v, shape[1:]) for v in value)


def _check_sidecar(side: str, meta: dict) -> None:
    """Type-check the fields a reader uses (:class:`InputError` naming the field)."""
    def bad(field: str, want: str) -> InputError:
        return InputError(f"{side}: {field!r} must be {want}, got {meta[field]!r}")

    if "count" in meta and not (isinstance(meta["count"], int)
                                and not isinstance(meta["count"], bool) and meta["count"] >= 0):
        raise bad("count", "a non-negative integer")
    if "scalar" in meta and not isinstance(meta["scalar"], bool):
        raise bad("scalar", "true or false")
    if "record_bytes" in meta and meta["record_bytes"] not in (36, 48):
        raise bad("record_bytes", "36 or 48")
    if "record_bytes" in meta and "scalar" in meta and \
            (meta["record_bytes"] == 48) != meta["scalar"]:
        raise InputError(f"{side}: 'record_bytes' {meta['record_bytes']} and 'scalar' "
                         f"{meta['scalar']} disagree")
    b = meta.get("bounds")
    if b is not None:
        if not _numbers(b, (2, 3)):
            raise bad("bounds", "null or [[xmin, ymin, zmin], [xmax, ymax, zmax]]")
        a = np.asarray(b, np.float64)
        if not np.isfinite(a).all() or (a[0] > a[1]).any():
            raise bad("bounds", "finite, each minimum at most its maximum")
    r = meta.get("scalar_range")
    if r is not None:
        if not _numbers(r, (2,)):
            raise bad("scalar_range", "null or [min, max]")
        if not (np.isfinite(r).all() and r[0] <= r[1]):
            raise bad("scalar_range", "finite with min at most max")


def soup_info(path: str, scan: bool = True) -> SoupInfo:
    """Describe a soup from its sidecar; without a sidecar assume 36-byte records
    and (if ``scan``) find the bounds with one chunked pass.

    Raises
    ------
    InputError
        Missing file, bad sidecar, or a size that is not a whole number of records.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    size = os.path.getsize(path)
    side = sidecar_path(path)
    meta: dict[str, Any] | None = None
    if os.path.exists(side):
        try:
            with open(side) as f:
                meta = json.load(f)
        except (OSError, ValueError) as e:
            raise InputError(f"{side}: unreadable soup sidecar ({e})") from None
        if not isinstance(meta, dict) or meta.get("format", FORMAT) != FORMAT:
            raise InputError(f"{side}: not a mrviz triangle-soup sidecar")
        _check_sidecar(side, meta)
    scalar = bool(meta.get("scalar", meta.get("record_bytes") == 48)) if meta else False
    rec = soup_dtype(scalar).itemsize
    if size % rec:
        raise InputError(
            f"{path}: size {size} bytes is not a whole number of {rec}-byte triangle records "
            "(truncated file?)"
        )
    count = size // rec
    if meta is not None:
        if int(meta.get("count", count)) != count:
            raise InputError(
                f"{path}: holds {count} triangles but its sidecar says {meta.get('count')} "
                "(truncated or overwritten file?)"
            )
        b = meta.get("bounds")
        bounds = np.asarray(b, dtype=np.float64) if b is not None else None
        sr = meta.get("scalar_range")
        return SoupInfo(path, count, scalar, bounds, tuple(sr) if sr else None)
    bounds = None
    srange = None
    if scan:
        stats = _Stats()
        for tris, sc in iter_soup(path, scalar=scalar):
            stats.add(tris, sc)
        b = stats.bounds()
        bounds = np.asarray(b) if b is not None else None
        sr = stats.scalar_range() if scalar else None
        srange = tuple(sr) if sr else None
    return SoupInfo(path, count, scalar, bounds, srange)


def iter_soup(path: str, scalar: bool | None = None, chunk: int = 1 << 20):
    """Yield ``(tris (n,3,3) float32, scalars (n,3) float32 or None)`` chunks of a soup."""
    if scalar is None:
        scalar = soup_info(path, scan=False).scalar
    dt = soup_dtype(scalar)
    with open(path, "rb") as f:
        while True:
            rec = np.fromfile(f, dtype=dt, count=chunk)
            if len(rec) == 0:
                break
            yield split_records(rec)


def split_records(rec: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Triangles and scalars of soup records.

    Parameters
    ----------
    rec : numpy.ndarray, shape (n,), :data:`SOUP_DTYPE` or :data:`SOUP_SCALAR_DTYPE`

    Returns
    -------
    tris : numpy.ndarray, shape (n, 3, 3), float32
    scalars : numpy.ndarray, shape (n, 3), float32, or None
    """
    tris = np.ascontiguousarray(rec["v"], dtype=np.float32)
    scal = np.ascontiguousarray(rec["s"], dtype=np.float32) if "s" in rec.dtype.names else None
    return tris, scal


def read_soup(path: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a whole soup (small files; jobs read splits instead).

    Returns
    -------
    tris : numpy.ndarray, shape (n, 3, 3), float32
    scalars : numpy.ndarray, shape (n, 3), float32, or None
    """
    info = soup_info(path, scan=False)
    rec = np.fromfile(path, dtype=info.dtype)
    return split_records(rec)


def soup_source(path: str, split_bytes: int | None = None):
    """A :class:`mrviz.job.RecordFileSource` over the soup's records."""
    from mrviz.job import RecordFileSource

    info = soup_info(path, scan=False)
    return RecordFileSource(str(path), info.dtype, split_bytes=split_bytes)
