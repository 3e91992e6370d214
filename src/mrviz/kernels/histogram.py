"""A scalar field's histogram and what it suggests: Otsu's threshold, the
main modes, isovalues, and a picture of it for the terminal.

Used by ``mrviz info`` and by the transfer-function presets that adapt to the
data (:mod:`mrviz.kernels.tf_presets`). Values come in chunks (a volume's
slabs, a mesh's point scalar), as numpy's ``histogram`` would count them whole.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

#: Bins of a histogram (over the finite range of the values).
BINS = 256


@dataclass(frozen=True)
class Histogram:
    """Counts of a field's finite values in :data:`BINS` equal bins.

    Attributes
    ----------
    counts : numpy.ndarray, shape (bins,), int64
    edges : numpy.ndarray, shape (bins + 1,), float64
        Bin edges, ``edges[0]`` the minimum and ``edges[-1]`` the maximum.
    total : int
        Values counted (finite ones).
    nonfinite : int
        NaN and infinite values seen (not counted).
    integer : bool
        The values are integers.
    """

    counts: np.ndarray
    edges: np.ndarray
    total: int
    nonfinite: int = 0
    integer: bool = False

    @property
    def lo(self) -> float:
        return float(self.edges[0])

    @property
    def hi(self) -> float:
        return float(self.edges[-1])

    @property
    def centers(self) -> np.ndarray:
        return (self.edges[:-1] + self.edges[1:]) / 2.0

    def quantile(self, q: float, above: float | None = None) -> float:
        """The ``q`` quantile (0..1) of the counted values (of those above
        ``above``), interpolated inside its bin."""
        c = self.counts.astype(np.float64)
        if above is not None:
            c = np.where(self.edges[1:] > above, c, 0.0)
        cum = np.cumsum(c)
        if cum[-1] <= 0:
            return self.lo
        t = q * cum[-1]
        i = int(np.searchsorted(cum, t, side="left"))
        i = min(i, len(c) - 1)
        before = cum[i - 1] if i else 0.0
        frac = (t - before) / c[i] if c[i] > 0 else 0.0
        return float(self.edges[i] + frac * (self.edges[i + 1] - self.edges[i]))


def histogram(chunks: Iterable[np.ndarray], value_range: tuple[float, float] | None = None,
              bins: int = BINS) -> Histogram | None:
    """The histogram of the finite values of ``chunks`` (a second pass over
    them when ``value_range`` is not given: pass a re-iterable), or None
    when there are none.

    Parameters
    ----------
    chunks : iterable of numpy.ndarray
        Values, any shape.
    value_range : (float, float), optional
        The finite minimum and maximum, when known.
    """
    if value_range is None:
        lo, hi, seen = np.inf, -np.inf, False
        for a in chunks:
            a = np.asarray(a).ravel()
            if a.dtype.kind == "f":
                a = a[np.isfinite(a)]
            if a.size:
                lo, hi, seen = min(lo, float(a.min())), max(hi, float(a.max())), True
        if not seen:
            return None
        value_range = (lo, hi)
    lo, hi = float(value_range[0]), float(value_range[1])
    if not hi > lo:
        hi = lo + (1.0 if lo == 0 else abs(lo) * 1e-6)
    counts = np.zeros(bins, np.int64)
    edges = np.linspace(lo, hi, bins + 1)
    nonfinite, integer = 0, True
    for a in chunks:
        a = np.asarray(a).ravel()
        if a.dtype.kind == "f":
            ok = np.isfinite(a)
            nonfinite += int(a.size - ok.sum())
            a = a[ok]
            integer = integer and bool(np.all(a == np.round(a))) if a.size else integer
        if a.size:
            counts += np.histogram(a, bins=edges)[0]
    total = int(counts.sum())
    if total == 0:
        return None
    return Histogram(counts, edges, total, nonfinite, integer)


def otsu(h: Histogram) -> float:
    """Otsu's threshold: the value splitting the histogram into the two
    classes of largest between-class variance (the upper edge of the last bin
    of the lower class; the middle of a gap of empty bins between them)."""
    p = h.counts.astype(np.float64) / max(1, h.total)
    x = h.centers
    w0 = np.cumsum(p)
    m = np.cumsum(p * x)
    mt = m[-1]
    w1 = 1.0 - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mt * w0 - m) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    if len(between) < 2:
        return float(h.edges[1])
    b = between[:-1]
    k = int(np.argmax(b))
    # empty bins between two classes give a plateau of equal scores: take its middle
    # (a threshold in the gap, not at the foot of one class)
    j = k
    while j + 1 < len(b) and b[j + 1] >= b[k] * (1 - 1e-9):
        j += 1
    return float(h.edges[(k + j) // 2 + 1])


def modes(h: Histogram, n: int = 4, smooth: float = 2.0, share: float = 0.005
          ) -> list[float]:
    """The main modes: local maxima of the histogram smoothed by a Gaussian of
    ``smooth`` bins, each holding at least ``share`` of the values around it,
    the ``n`` highest, in ascending order of value."""
    c = h.counts.astype(np.float64)
    r = max(1, int(3 * smooth))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / smooth) ** 2)
    s = np.convolve(np.pad(c, r, mode="edge"), k / k.sum(), mode="valid")
    peaks = [i for i in range(len(s))
             if (i == 0 or s[i] > s[i - 1]) and (i == len(s) - 1 or s[i] >= s[i + 1])]
    peaks = [i for i in peaks if c[max(0, i - r):i + r + 1].sum() >= share * h.total]
    peaks = sorted(peaks, key=lambda i: -s[i])[:n]
    return sorted(float(h.centers[i]) for i in peaks)


def suggest_levels(h: Histogram, n: int = 3) -> list[float]:
    """Isovalues likely to show structure: Otsu's threshold (object against
    background) and the boundaries between neighbouring main modes above it
    (where the histogram is lowest between them), at most ``n``, ascending."""
    t = otsu(h)
    out = [t]
    m = [v for v in modes(h, n=6) if v > t]
    c, x = h.counts, h.centers
    for a, b in zip(m[:-1], m[1:], strict=True):
        inside = (x > a) & (x < b)
        if inside.any():
            xs, cs = x[inside], c[inside]
            low = np.flatnonzero(cs == cs.min())  # the valley's lowest bins: their middle
            out.append(float(xs[low[len(low) // 2]]))
    out = sorted(set(round(v, 12) for v in out))
    if h.integer:
        out = sorted(set(float(np.floor(v) + 0.5) for v in out if h.lo < v < h.hi))
    return out[:n]


def sparkbars(h: Histogram, width: int = 64, rows: int = 8, log: bool = True) -> list[str]:
    """The histogram as ``rows`` lines of block characters ``width`` wide
    (heights on a log scale by default: a background peak does not flatten
    the rest), then an axis line with the range."""
    c = h.counts.astype(np.float64)
    groups = np.array_split(c, min(width, len(c)))
    v = np.array([g.sum() for g in groups])
    v = np.log1p(v) if log else v
    top = v.max() if v.max() > 0 else 1.0
    levels = v / top * rows * 8
    blocks = " ▁▂▃▄▅▆▇█"
    lines = []
    for r in range(rows - 1, -1, -1):
        line = ""
        for lv in levels:
            fill = lv - r * 8
            line += blocks[int(np.clip(round(fill), 0, 8))]
        lines.append(line.rstrip() or "")
    lo, hi = f"{h.lo:g}", f"{h.hi:g}"
    lines.append(lo + " " * max(1, len(groups) - len(lo) - len(hi)) + hi)
    return lines
