"""A look-at camera with perspective or orthographic projection.

The matrices follow OpenGL: the view matrix maps world to eye space (the eye
looks down ``-z``), the projection maps eye to clip space where the visible
depth range is ``-w <= z <= w``. :meth:`Camera.around` frames a bounding box
from an azimuth / elevation / zoom, the way the CLI options do.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

#: Canonical (y-up) to world axes for each choice of up axis.
_UP = {
    "y": np.eye(3),
    "z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # canonical z -> world -y, y -> z
    "x": np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]),  # canonical y -> world x
}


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
        azimuth: float = 0.0,
        elevation: float = 0.0,
        zoom: float = 1.0,
        ortho: bool = False,
        fov: float = 30.0,
        up: str = "y",
    ) -> Camera:
        """A camera that frames ``bounds``.

        With azimuth and elevation 0 the camera looks down ``-z`` with ``+y``
        up; azimuth turns it about ``+y`` (degrees, counter-clockwise seen from
        above), elevation raises it towards ``+y``. The bounding sphere fits
        the image at zoom 1; zoom ``f`` magnifies ``f`` times (narrower field of
        view, or a smaller orthographic view; the eye does not move).

        Parameters
        ----------
        bounds : array, shape (2, 3)
            Min and max corner.
        up : {"y", "z", "x"}
            The world axis that is up. With ``"z"`` the default view looks
            along ``+y`` (from ``-y``) and azimuth turns about ``+z``.
        """
        from mrviz.errors import InputError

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
        center = (b[0] + b[1]) / 2.0
        r = float(np.linalg.norm(b[1] - b[0])) / 2.0
        if r == 0.0:
            r = max(1.0, float(np.abs(center).max()) * 1e-3)
        az, el = math.radians(azimuth), math.radians(elevation)
        if up not in _UP:
            raise ValueError(f"up must be one of {', '.join(_UP)}, got {up!r}")
        axes = _UP[up]  # canonical (y-up) coordinates -> world coordinates
        back = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        upv = np.array([0.0, 1.0, 0.0])
        if abs(math.cos(el)) < 1e-6:
            # looking straight down/up: keep the screen up along -z (seen from above)
            upv = np.array([-math.sin(az), 0.0, -math.cos(az)]) * np.sign(math.sin(el))
        back, upv = axes @ back, axes @ upv
        aspect = width / height
        half_v = math.radians(fov) / 2.0
        half_h = math.atan(math.tan(half_v) * aspect)
        dist = r / math.sin(min(half_v, half_h))
        eye = center + back * dist
        near = max((dist - r) * 0.9, dist * 1e-4)
        far = dist + r * 1.1
        if ortho:
            oh = 2.0 * r * max(1.0, 1.0 / aspect) / zoom
            return cls(tuple(eye), tuple(center), tuple(upv), int(width), int(height),
                       fov=fov, ortho=True, ortho_height=oh, near=near, far=far)
        zfov = math.degrees(2.0 * math.atan(math.tan(half_v) / zoom))
        return cls(tuple(eye), tuple(center), tuple(upv), int(width), int(height),
                   fov=zfov, near=near, far=far)

    def depth_range(self, bounds: np.ndarray) -> tuple[float, float]:
        """Smallest and largest depth of the bounding box's corners (clamped to near/far)."""
        b = np.asarray(bounds, np.float64).reshape(2, 3)
        corners = np.array([[b[i, 0], b[j, 1], b[k, 2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        d = (corners - np.asarray(self.eye)) @ self.forward
        return max(float(d.min()), self.near), min(float(d.max()), self.far)
