"""A look-at camera with perspective or orthographic projection.

The matrices follow OpenGL: the view matrix maps world to eye space (the eye
looks down ``-z``), the projection maps eye to clip space where the visible
depth range is ``-w <= z <= w``. :meth:`Camera.around` frames a bounding box
from an up axis, an azimuth / elevation and a zoom, the way the CLI options
do; by default a three-quarter view with the box's projected corners filling
the image. :func:`infer_up` guesses the up axis of a surface from its data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n == 0.0 or not math.isfinite(n):
        raise ValueError(f"cannot normalise vector {v}")
    return v / n


@dataclass(frozen=True)
class Camera:
    """A picklable camera.

    Parameters
    ----------
    eye, target, up : tuple of 3 floats
        Position, point looked at, and the approximate up direction.
    width, height : int
        Image size in pixels (sets the aspect ratio and the viewport).
    fov : float
        Vertical field of view in degrees (perspective).
    ortho : bool
        Orthographic projection.
    ortho_height : float
        Height of the view in world units (orthographic).
    near, far : float
        Clip distances along the view axis (``0 < near < far`` for perspective).
    """

    eye: tuple
    target: tuple
    up: tuple
    width: int
    height: int
    fov: float = 30.0
    ortho: bool = False
    ortho_height: float = 2.0
    near: float = 0.1
    far: float = 100.0

    def __post_init__(self) -> None:
        for name in ("eye", "target", "up"):
            object.__setattr__(self, name, tuple(float(x) for x in getattr(self, name)))
        if self.width < 1 or self.height < 1:
            raise ValueError("camera image size must be positive")
        if not self.ortho and not 0 < self.near < self.far:
            raise ValueError("perspective camera needs 0 < near < far")
        if self.ortho and not self.near < self.far:
            raise ValueError("camera needs near < far")

    # ------------------------------------------------------------------ axes

    @property
    def aspect(self) -> float:
        return self.width / self.height

    @property
    def forward(self) -> np.ndarray:
        """Unit view direction, shape (3,)."""
        return _unit(np.subtract(self.target, self.eye))

    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = self.forward
        up = np.asarray(self.up, np.float64)
        s = np.cross(f, up)
        if np.linalg.norm(s) < 1e-9 * max(1.0, float(np.linalg.norm(up))):
            # up parallel to the view: pick any perpendicular
            alt = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
            s = np.cross(f, alt)
        s = _unit(s)
        return s, np.cross(s, f), f

    # ------------------------------------------------------------------ matrices

    def view_matrix(self) -> np.ndarray:
        """World to eye space, shape (4, 4) float64."""
        s, u, f = self._basis()
        e = np.asarray(self.eye)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = s, u, -f
        m[0, 3], m[1, 3], m[2, 3] = -s @ e, -u @ e, f @ e
        return m

    def projection_matrix(self) -> np.ndarray:
        """Eye to clip space, shape (4, 4) float64."""
        n, fa = self.near, self.far
        p = np.zeros((4, 4))
        if self.ortho:
            h = self.ortho_height
            w = h * self.aspect
            p[0, 0], p[1, 1] = 2.0 / w, 2.0 / h
            p[2, 2], p[2, 3] = -2.0 / (fa - n), -(fa + n) / (fa - n)
            p[3, 3] = 1.0
        else:
            t = 1.0 / math.tan(math.radians(self.fov) / 2.0)
            p[0, 0], p[1, 1] = t / self.aspect, t
            p[2, 2], p[2, 3] = (fa + n) / (n - fa), 2.0 * fa * n / (n - fa)
            p[3, 2] = -1.0
        return p

    def matrix(self) -> np.ndarray:
        """World to clip space (projection @ view), shape (4, 4) float64."""
        return self.projection_matrix() @ self.view_matrix()

    def project(self, points: np.ndarray, samples: int = 1) -> np.ndarray:
        """Image position and depth of world points.

        Parameters
        ----------
        points : numpy.ndarray, shape (n, 3)
        samples : int
            Supersampling factor (positions in samples).

        Returns
        -------
        numpy.ndarray, shape (n, 3), float64
            ``x`` right, ``y`` down in (sub-)pixels, and the depth along the
            view axis.
        """
        p = np.asarray(points, np.float64).reshape(-1, 3)
        c = np.c_[p, np.ones(len(p))] @ self.matrix().T
        w, h = self.width * samples, self.height * samples
        x = (c[:, 0] / c[:, 3] + 1.0) * 0.5 * w
        y = (1.0 - c[:, 1] / c[:, 3]) * 0.5 * h
        d = (p - np.asarray(self.eye)) @ self.forward
        return np.c_[x, y, d]

    def ray(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays through image points (pixel units, ``y`` down).

        Returns
        -------
        origins, directions : numpy.ndarray, shape (n, 3)
            Directions are unit vectors; a hit at parameter ``t`` has depth
            ``t * (direction . forward)``.
        """
        x = np.asarray(x, np.float64).ravel()
        y = np.asarray(y, np.float64).ravel()
        s, u, f = self._basis()
        nx = 2.0 * x / self.width - 1.0
        ny = 1.0 - 2.0 * y / self.height
        if self.ortho:
            h = self.ortho_height
            o = (np.asarray(self.eye) + np.outer(nx * h * self.aspect / 2, s)
                 + np.outer(ny * h / 2, u))
            return o, np.tile(f, (len(x), 1))
        t = math.tan(math.radians(self.fov) / 2.0)
        d = f + np.outer(nx * t * self.aspect, s) + np.outer(ny * t, u)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.tile(np.asarray(self.eye), (len(x), 1)), d

    def resized(self, width: int, height: int) -> Camera:
        """The same view at another image size."""
        d = asdict(self)
        d.update(width=int(width), height=int(height))
        return Camera(**d)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        return cls(**d)

    # ------------------------------------------------------------------ framing

    @classmethod
    def around(
        cls,
        bounds: np.ndarray,
        width: int,
        height: int,
        azimuth: float | None = None,
        elevation: float | None = None,
        zoom: float = 1.0,
        ortho: bool = False,
        fov: float = 30.0,
        up: str = "y",
        front: str | None = None,
        fit: str = "box",
        points: np.ndarray | None = None,
    ) -> Camera:
        """A camera that frames ``bounds``.

        The camera looks at the box from ``front`` with ``up`` up (azimuth and
        elevation 0); azimuth turns it about ``up`` (degrees, counter-clockwise
        seen from above), elevation raises it towards ``up``. Without azimuth
        and elevation it takes a three-quarter view (:data:`DEFAULT_AZIMUTH`,
        :data:`DEFAULT_ELEVATION`), so a 3-D object shows three of its sides.
        At zoom 1 the box's eight corners, projected, fill the image but for a
        small margin (``fit="box"``; ``"sphere"``: the bounding sphere fits,
        whatever the view); zoom ``f`` magnifies ``f`` times (narrower field of
        view, or a smaller orthographic view; the eye does not move).

        Parameters
        ----------
        bounds : array, shape (2, 3)
            Min and max corner.
        up : str
            The world axis that is up, optionally signed: ``"y"``, ``"z"``,
            ``"-y"``, ... (:func:`parse_axis`).
        front : str, optional
            The world axis pointing from the object towards the viewer at
            azimuth 0 (perpendicular to ``up``; default :data:`DEFAULT_FRONT`:
            ``+z`` for y up, ``-y`` for z up, ``-z`` for x up).
        fit : {"box", "sphere"}
        points : numpy.ndarray, shape (n, 3), optional
            With ``fit="box"``: fit these points (the object's vertices, or a
            sample of them) instead of the box's corners, for a tighter frame.
        """
        from mrviz.errors import InputError

        azimuth = DEFAULT_AZIMUTH if azimuth is None else azimuth
        elevation = DEFAULT_ELEVATION if elevation is None else elevation
        for name, v in (("azimuth", azimuth), ("elevation", elevation), ("zoom", zoom),
                        ("fov", fov)):
            if not math.isfinite(float(v)):
                raise InputError(f"--{name}: must be a finite number of degrees, got {v}"
                                 if name != "zoom" else f"--zoom: must be finite, got {v}")
        if not 0.0 < float(fov) < 180.0:
            raise InputError(f"--fov: must be between 0 and 180 degrees, got {fov}")
        b = np.asarray(bounds, np.float64).reshape(2, 3)
        if not np.isfinite(b).all():
            raise ValueError("bounds must be finite")
        if zoom <= 0 or not math.isfinite(zoom):
            raise ValueError("zoom must be positive")
        if fit not in ("box", "sphere"):
            raise ValueError(f"fit must be box or sphere, got {fit!r}")
        center = (b[0] + b[1]) / 2.0
        r = float(np.linalg.norm(b[1] - b[0])) / 2.0
        if r == 0.0:
            r = max(1.0, float(np.abs(center).max()) * 1e-3)
            b = np.array([center - r / math.sqrt(3), center + r / math.sqrt(3)])
        az, el = math.radians(azimuth), math.radians(elevation)
        axes = view_axes(up, front)  # canonical (y up, viewer at +z) -> world
        back = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        upv = np.array([0.0, 1.0, 0.0])
        if abs(math.cos(el)) < 1e-6:
            # looking straight down/up: keep the screen up along -z (seen from above)
            upv = np.array([-math.sin(az), 0.0, -math.cos(az)]) * np.sign(math.sin(el))
        back, upv = axes @ back, axes @ upv
        aspect = width / height
        half_v = math.radians(fov) / 2.0
        half_h = math.atan(math.tan(half_v) * aspect)
        if fit == "sphere":
            dist = r / math.sin(min(half_v, half_h))
            target = center
            oh = 2.0 * r * max(1.0, 1.0 / aspect)
        else:
            pts = _corners(b)
            if points is not None:
                p = np.asarray(points, np.float64).reshape(-1, 3)
                if not np.isfinite(p).all():
                    p = p[np.isfinite(p).all(axis=1)]
                if len(p) and (_column_max(p) - _column_min(p)).max() > 0:
                    pts = p
            dist, target, oh = _fit_points(pts, back, upv, math.tan(half_v), aspect, ortho)
        eye = target + back * dist
        depth = (_corners(b) - eye) @ -back
        near = max(float(depth.min()) * 0.9, dist * 1e-4)
        far = float(depth.max()) * 1.1 + r * 0.01
        if ortho:
            return cls(tuple(eye), tuple(target), tuple(upv), int(width), int(height),
                       fov=fov, ortho=True, ortho_height=oh / zoom, near=near, far=far)
        zfov = math.degrees(2.0 * math.atan(math.tan(half_v) / zoom))
        return cls(tuple(eye), tuple(target), tuple(upv), int(width), int(height),
                   fov=zfov, near=near, far=far)

    def depth_range(self, bounds: np.ndarray) -> tuple[float, float]:
        """Smallest and largest depth of the bounding box's corners (clamped to near/far)."""
        b = np.asarray(bounds, np.float64).reshape(2, 3)
        corners = np.array([[b[i, 0], b[j, 1], b[k, 2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        d = (corners - np.asarray(self.eye)) @ self.forward
        return max(float(d.min()), self.near), min(float(d.max()), self.far)


#: The default view: degrees around the up axis and above the horizon.
DEFAULT_AZIMUTH = 35.0
DEFAULT_ELEVATION = 25.0
#: The share of the image's half-width (or half-height) the projected box fills.
FIT_MARGIN = 0.92
#: The viewer's side at azimuth 0 for each up axis.
DEFAULT_FRONT = {"x": "-z", "y": "z", "z": "-y"}


def parse_axis(axis: str, what: str = "--up") -> np.ndarray:
    """A signed world axis (``"z"``, ``"+z"``, ``"-y"``) as a unit vector (3,)."""
    from mrviz.errors import InputError

    s = str(axis).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in ("x", "y", "z") or len(s) - len(name) > 1:
        raise InputError(f"{what}: must be x, y or z, optionally signed (-z), got {axis!r}")
    v = np.zeros(3)
    v["xyz".index(name)] = sign
    return v


def view_axes(up: str = "y", front: str | None = None) -> np.ndarray:
    """The rotation (3, 3) taking the canonical view frame (y up, the viewer
    on +z, x to the right) to world axes with ``up`` up and ``front`` towards
    the viewer."""
    from mrviz.errors import InputError

    u = parse_axis(up)
    if front is None:
        f = parse_axis(DEFAULT_FRONT["xyz"[int(np.argmax(np.abs(u)))]])
    else:
        f = parse_axis(front, "front")
    if abs(float(u @ f)) > 0.5:
        raise InputError(f"the front axis {front} must be perpendicular to the up axis {up}")
    return np.column_stack([np.cross(u, f), u, f])


def _corners(b: np.ndarray) -> np.ndarray:
    """The eight corners (8, 3) of a box ``(2, 3)``."""
    return np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _fit_points(c: np.ndarray, back: np.ndarray, upv: np.ndarray, tan_v: float, aspect: float,
               ortho: bool) -> tuple[float, np.ndarray, float]:
    """Distance, target and orthographic height at which the points ``c``
    ``(n, 3)`` (a box's corners, or an object's vertices), projected, fill
    :data:`FIT_MARGIN` of the image, centred.

    The distance is the least at which every point lies inside the
    (margin-shrunk) frustum; the target is the points' centre moved across the
    view so that their projection is centred."""
    f = -back / np.linalg.norm(back)
    s = np.cross(f, upv)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    center = (_column_min(c) + _column_max(c)) / 2.0
    rel = c - center
    x, y, z = rel @ s, rel @ u, rel @ f
    cx, cy = (x.max() + x.min()) / 2.0, (y.max() + y.min()) / 2.0
    target = center + cx * s + cy * u
    x, y = x - cx, y - cy
    half_h = max(float(np.abs(x).max()), 1e-12)
    half_v = max(float(np.abs(y).max()), 1e-12)
    radius = float(np.sqrt((rel[:, 0] ** 2 + rel[:, 1] ** 2 + rel[:, 2] ** 2).max()))
    if ortho:
        oh = 2.0 * max(half_v, half_h / aspect) / FIT_MARGIN
        return 3.0 * radius, target, oh
    th, tv = tan_v * aspect * FIT_MARGIN, tan_v * FIT_MARGIN
    # The eye at lateral offset e and distance d sees a corner at (x - e) / (d + z)
    # of the half-width: every corner fits when, for every pair i, j,
    # 2 t d >= x_i - x_j - t (z_i + z_j); the least such d fits the box exactly
    # along its binding direction
    def least(p: np.ndarray, t: float) -> float:
        # max over pairs of (p_i - t z_i) + (-p_j - t z_j): two maxima, no pairs needed
        return (float(np.max(p - t * z)) + float(np.max(-p - t * z))) / (2 * t)

    dist = max(least(x, th), least(y, tv), float(np.max(-z)) + 1e-3 * radius, 1e-6)
    depth = dist + z

    def centred(p: np.ndarray) -> float:
        # the offset at which the nearest and farthest projected extents balance,
        # by bisection; every few steps only the points that can still give the
        # largest (smallest) projection somewhere in the narrowed range are kept,
        # so the maxima, and the result, are those of all the points
        lo, hi = float(p.min()), float(p.max())
        pa, da, pb, db = p, depth, p, depth  # candidates for the maximum, the minimum
        for it in range(60):
            if it % 6 == 5 and len(pa) + len(pb) > 64:
                pa, da = _may_be_extreme(pa, da, lo, hi, largest=True)
                pb, db = _may_be_extreme(pb, db, lo, hi, largest=False)
            e = (lo + hi) / 2.0
            lo, hi = (e, hi) if ((pa - e) / da).max() + ((pb - e) / db).min() > 0 else (lo, e)
        return (lo + hi) / 2.0

    target = target + centred(x) * s + centred(y) * u
    return dist, target, 2.0 * radius


def _column_min(c: np.ndarray) -> np.ndarray:
    """``c.min(axis=0)`` of ``(n, 3)`` points, a column at a time (numpy's reduction
    across the short axis is about 20 times slower)."""
    return np.array([c[:, k].min() for k in range(c.shape[1])])


def _column_max(c: np.ndarray) -> np.ndarray:
    """``c.max(axis=0)``, a column at a time."""
    return np.array([c[:, k].max() for k in range(c.shape[1])])


def _may_be_extreme(p: np.ndarray, d: np.ndarray, lo: float, hi: float, largest: bool
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The points ``p`` ``(n,)`` at depths ``d`` ``(n,)`` (positive) whose
    projection ``(p - e) / d``, falling as ``e`` rises, can be the largest
    (``largest``) or the smallest of all for some ``e`` in ``[lo, hi]``, with a
    margin far above rounding: a point whose best value in the range is below
    the others' worst cannot be."""
    at_lo, at_hi = (p - lo) / d, (p - hi) / d
    tol = 1e-9 * max(float(np.abs(at_lo).max()), float(np.abs(at_hi).max()), 1e-300)
    keep = at_lo >= at_hi.max() - tol if largest else at_hi <= at_lo.min() + tol
    return p[keep], d[keep]


#: A box axis this much thinner than both others is up (terrain, a plate, a map).
FLAT_RATIO = 0.25
#: A flat base: faces within this angle (degrees) of an axis, within this share
#: of the extent from the box's side ...
BASE_ANGLE, BASE_DEPTH = 10.0, 0.01
#: ... covering at least this share of the area, and this many times the next side's.
BASE_SHARE, BASE_LEAD = 0.01, 2.0


def _base_areas(tris: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> dict[str, float]:
    """Share of the surface area lying flat on each side of the box, keyed by
    the up axis that side implies (faces flat on the box's ``-z`` side: a base
    for ``"z"`` up)."""
    t = np.asarray(tris, np.float64).reshape(-1, 3, 3)
    t = t[np.isfinite(t).all(axis=(1, 2))]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    area = np.linalg.norm(n, axis=1)
    total = float(area.sum())
    out = {}
    if total <= 0:
        return out
    unit = n / np.maximum(area, 1e-300)[:, None]
    c = t.mean(axis=1)
    ext = hi - lo
    flat = np.cos(np.radians(BASE_ANGLE))
    for a, name in enumerate("xyz"):
        aligned = np.abs(unit[:, a]) > flat
        for sign, side in (("", lo[a]), ("-", hi[a])):
            near = np.abs(c[:, a] - side) <= BASE_DEPTH * max(float(ext[a]), 1e-300)
            out[sign + name] = float(area[aligned & near].sum()) / total
    return out


def infer_up(tris: np.ndarray | None, bounds: np.ndarray | None, convention: str = "y"
             ) -> tuple[str, str]:
    """The up axis a surface implies, and why.

    In order: a box axis under :data:`FLAT_RATIO` of both others (terrain,
    plates: seen from above at an angle); a flat base (faces lying on one
    side of the box, at least :data:`BASE_SHARE` of the area and
    :data:`BASE_LEAD` times any other side's: scanned and modelled objects
    standing on a plane); one axis starting at 0 while the others straddle it
    (a model placed on its ground plane); else ``convention`` (the format's:
    ``z`` for STL, CAD and CFD, ``y`` for graphics formats).

    Parameters
    ----------
    tris : numpy.ndarray, shape (n, 3, 3), optional
        The surface's triangles, or a sample of them.
    bounds : numpy.ndarray, shape (2, 3), optional
    convention : str

    Returns
    -------
    up : str
        A signed axis (``"z"``, ``"-y"``).
    why : str
        A few words for the user.
    """
    if bounds is None or not np.isfinite(np.asarray(bounds, np.float64)).all():
        return convention, "the format's convention"
    b = np.asarray(bounds, np.float64).reshape(2, 3)
    ext = b[1] - b[0]
    bases = _base_areas(tris, b[0], b[1]) if tris is not None and len(tris) else {}
    thin = int(np.argmin(ext))
    others = np.delete(ext, thin)
    if ext[thin] < FLAT_RATIO * others.min():
        name = "xyz"[thin]
        up = "-" + name if bases.get("-" + name, 0) > bases.get(name, 0) else name
        return up, f"its {name} extent is under {FLAT_RATIO:g} of the others (flat)"
    if bases:
        ranked = sorted(bases.items(), key=lambda kv: -kv[1])
        (best, share), (_, second) = ranked[0], ranked[1]
        if share >= BASE_SHARE and share >= BASE_LEAD * second:
            side = ("+" if best.startswith("-") else "-") + best.lstrip("-")
            return best, f"a flat base on its {side} side ({share:.0%} of the area)"
    for a in range(3):
        rest = [o for o in range(3) if o != a]
        if abs(b[0, a]) <= 0.02 * ext[a] and b[1, a] > 0 and \
                all(b[0, o] < 0 < b[1, o] for o in rest):
            return "xyz"[a], f"it stands on the {'xyz'[a]} = 0 plane"
    return convention, "the format's convention"


def view_summary(up: str, why: str, azimuth: float | None, elevation: float | None
                 ) -> dict:
    """The ``view`` section of a render's report: the up axis and why, the angles."""
    return {"up": up, "up_from": why,
            "azimuth": DEFAULT_AZIMUTH if azimuth is None else float(azimuth),
            "elevation": DEFAULT_ELEVATION if elevation is None else float(elevation)}


def view_line(view: dict | None) -> str:
    """One line for the user about the default view (empty when there is none)."""
    if not view or "up" not in view:
        return ""
    why = "" if view["up_from"] == "given" else f" ({view['up_from']}; --up to change)"
    return (f"view: {view['up']} up{why}, azimuth {view['azimuth']:g}, elevation "
            f"{view['elevation']:g}" + (f", shading {view['shading']}" if view.get("shading")
                                        else ""))
