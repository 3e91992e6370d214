"""Named transfer functions: the presets ``--tf`` takes and ``--list-tf`` shows.

Three families, each a :class:`Preset` whose :meth:`Preset.build` gives a
:class:`~mrviz.kernels.transfer.TransferFunction` for the data at hand (its
:class:`~mrviz.kernels.histogram.Histogram`):

* **auto** (the default): chosen from the histogram. Data that looks like CT
  in Hounsfield units (air near -1000 and values past +300) gets ``ct-auto``
  (faint skin, opaque bone), a scan on a dark background (MRI) gets
  ``mr-default``, anything else ``bands``: up to three soft shells at the
  suggested isovalues (Otsu's
  threshold, the valleys between the histogram's main modes), the outer ones
  light and see-through, the inner ones warmer and denser, so every layer
  shows (as ``isosurface --count`` does with its surfaces).
* **domain presets** in the style of clinical viewers' volume-rendering
  presets: CT in Hounsfield units (``ct-bone``, ``ct-soft-tissue``,
  ``ct-angio``, ``ct-auto``) at fixed values, and MRI (``mr-default``,
  ``mr-angio``) placed on the histogram, MRI intensities having no units.
* **ramps** over the data range (the colormaps, ``tent``, ``flat``;
  :func:`mrviz.kernels.transfer.preset`).

Opacities are per length of the bounding-box diagonal (a preset looks alike
whatever the world units), colours 0..1.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mrviz.kernels import transfer
from mrviz.kernels.histogram import Histogram, otsu, suggest_levels

#: Opacity (per diagonal length) of an opaque structure such as bone.
DENSE = 400.0


@dataclass(frozen=True)
class Preset:
    """A named transfer function.

    Attributes
    ----------
    name : str
    domain : str
        The data it is for ("any", "CT, Hounsfield units", "MRI").
    summary : str
        One line for ``--list-tf``.
    make : callable
        ``make(histogram or None) -> TransferFunction``.
    data : bool
        It is placed on the data's histogram (else fixed in data units, or a
        ramp over the range).
    """

    name: str
    domain: str
    summary: str
    make: Callable[[Histogram | None], transfer.TransferFunction]
    data: bool = True

    def build(self, h: Histogram | None) -> transfer.TransferFunction:
        return self.make(h)


def _tf(name: str, rows, normalized: bool = False) -> transfer.TransferFunction:
    return transfer.from_points(rows, normalized=normalized, per_diagonal=True, name=name)


# --------------------------------------------------------------------------- CT (HU)

def _ct_bone(_h) -> transfer.TransferFunction:
    return _tf("ct-bone", [
        [-1024, 0.0, 0.0, 0.0, 0.0],
        [150, 0.55, 0.25, 0.15, 0.0],
        [300, 0.85, 0.65, 0.45, 0.25 * DENSE],
        [700, 0.95, 0.88, 0.72, 0.8 * DENSE],
        [1500, 1.0, 0.98, 0.94, DENSE],
        [3071, 1.0, 1.0, 1.0, DENSE],
    ])


def _ct_soft_tissue(_h) -> transfer.TransferFunction:
    return _tf("ct-soft-tissue", [
        [-1024, 0.0, 0.0, 0.0, 0.0],
        [-600, 0.9, 0.7, 0.55, 0.0],
        [-400, 0.9, 0.7, 0.55, 3.0],      # the skin: air against tissue
        [-200, 0.9, 0.7, 0.55, 0.0],
        [-100, 0.85, 0.75, 0.35, 0.0],
        [-60, 0.85, 0.75, 0.35, 0.6],     # fat
        [0, 0.75, 0.3, 0.25, 0.2],
        [40, 0.75, 0.3, 0.25, 1.2],       # muscle, organs
        [100, 0.8, 0.4, 0.3, 2.0],
        [200, 0.8, 0.45, 0.35, 0.5],
        [350, 0.95, 0.9, 0.8, 0.2 * DENSE],  # bone
        [3071, 1.0, 1.0, 1.0, 0.4 * DENSE],
    ])


def _ct_angio(_h) -> transfer.TransferFunction:
    return _tf("ct-angio", [
        [-1024, 0.0, 0.0, 0.0, 0.0],
        [150, 0.6, 0.05, 0.05, 0.0],
        [300, 0.9, 0.12, 0.08, 0.15 * DENSE],  # contrast-filled vessels
        [420, 0.95, 0.6, 0.5, 0.04 * DENSE],
        [700, 0.95, 0.9, 0.8, 0.08 * DENSE],   # bone, faint and ivory
        [3071, 1.0, 1.0, 1.0, 0.15 * DENSE],
    ])


def _ct_auto(_h) -> transfer.TransferFunction:
    return _tf("ct-auto", [
        [-1024, 0.0, 0.0, 0.0, 0.0],
        [-600, 0.85, 0.65, 0.5, 0.0],
        [-350, 0.85, 0.65, 0.5, 4.0],     # the skin, faint
        [-150, 0.85, 0.65, 0.5, 0.0],
        [180, 0.6, 0.3, 0.2, 0.0],
        [350, 0.9, 0.78, 0.6, 0.3 * DENSE],   # bone
        [1000, 1.0, 0.96, 0.9, DENSE],
        [3071, 1.0, 1.0, 1.0, DENSE],
    ])


def looks_like_ct(h: Histogram | None) -> bool:
    """Values in Hounsfield units: air near -1000 (at least 5% of the values
    below -500) and values past +300 (bone or contrast)."""
    if h is None or h.lo > -900 or h.hi < 300:
        return False
    below = h.counts[h.edges[1:] <= -500].sum()
    return bool(below >= 0.05 * h.total)


# --------------------------------------------------------------------------- MRI and other data

def _object(h: Histogram | None) -> tuple[float, float, float]:
    """Threshold, median and high (99.5 %) of the values above the background
    (Otsu's threshold when a background class is below it, else the minimum)."""
    if h is None:
        return 0.0, 0.5, 1.0
    t = otsu(h)
    below = h.counts[h.centers < t].sum() / max(1, h.total)
    if below < 0.2:  # no large background class below the threshold
        t = h.lo
    mid = h.quantile(0.5, above=t)
    top = h.quantile(0.995, above=t)
    if not top > t:
        top = h.hi if h.hi > t else t + 1.0
    return t, max(min(mid, top), t), top


def _mr_default(h) -> transfer.TransferFunction:
    t, mid, top = _object(h)
    span = top - t
    return _tf("mr-default", [
        [t - 0.05 * span, 0.5, 0.2, 0.15, 0.0],
        [t + 0.05 * span, 0.7, 0.35, 0.25, 3.0],
        [mid, 0.9, 0.65, 0.5, 10.0],
        [top, 1.0, 0.95, 0.85, 30.0],
        [top + 0.01 * span, 1.0, 1.0, 1.0, 30.0],
    ])


def _mr_angio(h) -> transfer.TransferFunction:
    t, _, top = _object(h)
    lo = h.quantile(0.97, above=t) if h is not None else 0.9
    hi = h.quantile(0.999, above=t) if h is not None else 1.0
    if not hi > lo:
        lo, hi = t + 0.9 * (top - t), max(top, t + 1.0)
    return _tf("mr-angio", [
        [lo, 0.6, 0.05, 0.05, 0.0],
        [hi, 1.0, 0.4, 0.3, 0.5 * DENSE],
        [hi + (hi - lo), 1.0, 1.0, 0.95, DENSE],
    ])


#: Colours of the shells of ``bands``, outermost first.
BAND_COLORS = ((0.72, 0.82, 1.0), (1.0, 0.78, 0.45), (0.95, 0.32, 0.22))
#: Their opacities (per diagonal length), outermost first.
BAND_OPACITY = (30.0, 60.0, 150.0)


def band_levels(h: Histogram | None) -> tuple[list[float], bool]:
    """The values of ``bands``' shells (up to three, the suggested isovalues,
    filled up with quantiles of the values beyond the background) and whether
    the inside holds the higher values."""
    if h is None:
        return [0.25, 0.5, 0.75], True
    levels = suggest_levels(h, 3)
    t = otsu(h)
    low_side = h.counts[h.centers < t].sum()
    inside_high = low_side >= h.total - low_side  # the background is the larger class
    for q in (0.5, 0.85, 0.3):
        if len(levels) >= 3:
            break
        v = h.quantile(q, above=t) if inside_high else h.quantile(1 - q)
        if all(abs(v - x) > 0.04 * (h.hi - h.lo) for x in levels) and h.lo < v < h.hi:
            levels.append(v)
    return sorted(levels), inside_high


def _bands(h) -> transfer.TransferFunction:
    levels, inside_high = band_levels(h)
    lo, hi = (h.lo, h.hi) if h is not None else (0.0, 1.0)
    width = 0.015 * (hi - lo)
    order = levels if inside_high else levels[::-1]  # outermost first
    rows = []
    for k, v in enumerate(order):
        c = BAND_COLORS[k + (3 - len(order))] if len(order) < 3 else BAND_COLORS[k]
        o = BAND_OPACITY[k + (3 - len(order))] if len(order) < 3 else BAND_OPACITY[k]
        rows += [[v - width, *c, 0.0], [v, *c, o], [v + width, *c, 0.0]]
    rows.sort(key=lambda r: r[0])
    # overlapping tents: keep the positions ascending
    for i in range(1, len(rows)):
        rows[i][0] = max(rows[i][0], rows[i - 1][0])
    return _tf("bands", rows)


def looks_like_mri(h: Histogram | None) -> bool:
    """A scan of no physical unit on a dark background: integer values from 0
    up (at least 100 levels), a fifth or more of them near the minimum."""
    if h is None or not h.integer or h.lo < 0 or h.hi - h.lo < 100:
        return False
    dark = h.counts[h.edges[1:] <= h.lo + 0.02 * (h.hi - h.lo)].sum()
    return bool(dark >= 0.2 * h.total)


def _auto(h) -> transfer.TransferFunction:
    if looks_like_ct(h):
        tf = _ct_auto(h)
    elif looks_like_mri(h):
        tf = _mr_default(h)
    else:
        tf = _bands(h)
    return transfer.TransferFunction(tf.points, tf.normalized, tf.range, tf.per_diagonal,
                                     f"auto ({tf.name})")


def _ramp(name: str) -> Callable[[Histogram | None], transfer.TransferFunction]:
    return lambda _h: transfer.preset(name)


PRESETS: dict[str, Preset] = {p.name: p for p in [
    Preset("auto", "any", "the default, chosen from the histogram: ct-auto for CT in "
           "Hounsfield units (air near -1000, values past +300), mr-default for a scan on a "
           "dark background (whole numbers from 0, a fifth of them near it), else bands",
           _auto),
    Preset("bands", "any", "up to three soft shells at the suggested isovalues (Otsu's "
           "threshold, the valleys between the main modes): outer ones light blue and "
           "see-through, inner ones orange, then red and dense", _bands),
    Preset("ct-bone", "CT, Hounsfield units", "bone only: transparent below 150 HU, "
           "reddish-brown to ivory and opaque from 300 to 1500 HU", _ct_bone, False),
    Preset("ct-soft-tissue", "CT, Hounsfield units", "the skin (-400 HU) and fat (-60) "
           "faint, muscle and organs (40 to 100) red and see-through, bone (350+) ivory",
           _ct_soft_tissue, False),
    Preset("ct-angio", "CT, Hounsfield units", "contrast-filled vessels (about 300 HU) red "
           "and dense, bone (700+) faint and ivory, soft tissue transparent", _ct_angio,
           False),
    Preset("ct-auto", "CT, Hounsfield units", "a faint skin (-350 HU) over opaque ivory "
           "bone (350+)", _ct_auto, False),
    Preset("mr-default", "MRI", "transparent background (below Otsu's threshold), the "
           "tissue dark red to ivory and denser with intensity up to its 99.5th percentile",
           _mr_default),
    Preset("mr-angio", "MRI", "the brightest 3% of the tissue (vessels in an MR "
           "angiogram) red to white, the rest transparent", _mr_angio),
    *[Preset(n, "any", f"{n} colours over the data range, opacity rising linearly from 0",
             _ramp(n), False) for n in transfer.PRESETS if n not in ("tent", "flat")],
    Preset("tent", "any", "white, one soft shell at mid-range", _ramp("tent"), False),
    Preset("flat", "any", "white fog of one density everywhere (shows the volume's "
           "extent, not its structure)", _ramp("flat"), False),
]}

#: The preset ``--tf`` takes by default.
DEFAULT = "auto"


def names() -> tuple[str, ...]:
    return tuple(PRESETS)


def is_named(tf) -> bool:
    """``tf`` is a preset name (also "grey" for gray)."""
    return isinstance(tf, str) and (tf in PRESETS or tf == "grey")


def choose(tf, values: Callable[[], Histogram | None] | None = None
           ) -> transfer.TransferFunction:
    """The transfer function ``tf`` names: a :class:`TransferFunction`, a
    JSON file, or a preset built for the data (``values()`` gives its
    histogram, called only when the preset needs it).

    Raises
    ------
    ValueError
        An unknown name or a bad file (the message lists the presets).
    """
    if isinstance(tf, transfer.TransferFunction):
        return tf
    if tf is None:
        tf = DEFAULT
    if isinstance(tf, (str, os.PathLike)):
        s = os.fspath(tf)
        if s == "grey":
            s = "gray"
        if s in PRESETS:
            p = PRESETS[s]
            return p.build(values() if (p.data and values is not None) else None)
        if s.lower().endswith(".json") or os.path.sep in s or os.path.exists(s):
            return transfer.load(s)
        raise ValueError(f"unknown transfer function preset {s!r} (choose from "
                         f"{', '.join(PRESETS)}, or give a .json file; mrviz volume-render "
                         "--list-tf describes them)")
    return transfer.get(tf)


def list_text() -> list[str]:
    """The lines of ``mrviz volume-render --list-tf``."""
    import textwrap

    out = ["Transfer functions (--tf NAME, or --tf FILE.json; the default is auto):"]
    for p in PRESETS.values():
        out += textwrap.wrap(f"[{p.domain}] {p.summary}", 96, initial_indent=f"  {p.name:<15} ",
                             subsequent_indent=" " * 18)
    return out


def resolved_rows(tf: transfer.TransferFunction, data_range, diagonal: float) -> list[list]:
    """The control points of ``tf`` in data units with opacity per world unit
    (for the job report): rows ``[s, r, g, b, opacity]``."""
    r = tf.resolve(data_range, diagonal)
    return np.c_[r.xs, r.rgb, r.sigma].round(9).tolist()
