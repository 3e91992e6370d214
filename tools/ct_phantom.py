"""Write a synthetic head CT in Hounsfield units as raw int16 + JSON sidecar.

The shared data has an MRI head but no CT; this phantom stands in for one in
the gallery and the tests of the CT presets. It is laid out as a DICOM series
dumped to raw usually is: slices ``v[z][y][x]`` with x to the patient's left,
y to the back (posterior: the face looks towards -y) and z up, anisotropic
voxels (0.9 x 0.9 x 2.5 mm), stored as ``HU + 1024`` with ``"intercept":
-1024``, the sidecar listing shape and spacing slowest axis first
(``"order": "zyx"``).

Structures (HU): air -1000, skin and soft tissue 40, a fat layer -90, a skull
shell of cortical bone 1200 around a diploe of 450, brain 35 with CSF
ventricles 5, two eyes 10, air sinuses, a neck with vertebrae 700 and two
contrast-filled carotid arteries 320; blurred by a Gaussian of 1.2 mm (the
scanner's point spread), then Gaussian noise of 12 HU.

Usage: ``python tools/ct_phantom.py OUT.raw``
"""

from __future__ import annotations

import json
import sys

import numpy as np

SHAPE = (88, 200, 176)  # z, y, x
SPACING = (2.5, 0.9, 0.9)  # mm, z, y, x


def phantom(seed: int = 0) -> np.ndarray:
    """The phantom in HU, shape :data:`SHAPE` (z, y, x), float32."""
    nz, ny, nx = SHAPE
    sz, sy, sx = SPACING
    z = (np.arange(nz) - nz * 0.58) * sz
    y = (np.arange(ny) - ny / 2) * sy
    x = (np.arange(nx) - nx / 2) * sx
    Z, Y, X = np.meshgrid(z, y, x, indexing="ij")
    hu = np.full(SHAPE, -1000.0, np.float32)

    def ell(cx, cy, cz, ax, ay, az):
        return ((X - cx) / ax) ** 2 + ((Y - cy) / ay) ** 2 + ((Z - cz) / az) ** 2

    head = ell(0, 0, 0, 72, 88, 95)
    neck = ((X / 48) ** 2 + ((Y - 12) / 50) ** 2 <= 1) & (Z < -55)
    nose = ell(0, -86, -20, 9, 14, 20) <= 1
    tissue = (head <= 1) | neck | nose
    hu[tissue] = 40.0
    # fat under the skin
    hu[(head <= 1) & (head > 0.93)] = -90.0
    hu[(head <= 1) & (head > 0.985)] = 40.0  # the skin itself
    # skull: a shell with cortical tables and diploe between
    skull = (ell(0, 0, 4, 66, 82, 88) <= 1) & (ell(0, 0, 4, 60, 76, 82) > 1) & (Z > -40)
    hu[skull] = 1200.0
    hu[(ell(0, 0, 4, 64, 80, 86) <= 1) & (ell(0, 0, 4, 62, 78, 84) > 1) & (Z > -40)] = 450.0
    brain = (ell(0, 0, 4, 60, 76, 82) <= 1) & (Z > -40)
    hu[brain] = 35.0
    for cx in (-9, 9):  # lateral ventricles
        hu[ell(cx, 5, 14, 6, 24, 10) <= 1] = 5.0
    for cx in (-30, 30):  # eyes, in their orbits
        hu[ell(cx, -66, -14, 12, 12, 12) <= 1.6] = 1200.0
        hu[ell(cx, -66, -14, 12, 12, 12) <= 1] = 10.0
    hu[ell(0, -60, -36, 22, 14, 10) <= 1] = -1000.0  # maxillary sinuses
    hu[ell(0, -74, 22, 14, 8, 10) <= 1] = -1000.0  # frontal sinus
    for k in range(8):  # cervical vertebrae
        zc = -62 - 12 * k
        hu[ell(0, 24, zc, 16, 14, 4.5) <= 1] = 700.0
    for cx in (-22, 22):  # carotid arteries, contrast-filled
        path_x = cx * (1 + 0.15 * np.sin(Z / 30))
        hu[((X - path_x) ** 2 + (Y + 10) ** 2 <= 4.0 ** 2) & (Z < 10)] = 320.0
    # the scanner's point spread (about 1.2 mm), then its noise
    from scipy.ndimage import gaussian_filter

    hu = gaussian_filter(hu, sigma=[1.2 / s for s in SPACING]).astype(np.float32)
    rng = np.random.default_rng(seed)
    hu += rng.normal(0, 12, SHAPE).astype(np.float32)
    return np.clip(hu, -1024, 3071)


def write(path: str) -> None:
    stored = (np.round(phantom()) + 1024).astype("<i2")
    stored.tofile(path)
    meta = {"shape": list(SHAPE), "dtype": "int16", "byte_order": "little", "order": "zyx",
            "spacing": list(SPACING), "intercept": -1024, "up": "z",
            "comment": "synthetic head CT (tools/ct_phantom.py), HU = stored - 1024"}
    with open(path + ".json", "w") as f:
        json.dump(meta, f, indent=1)


if __name__ == "__main__":
    write(sys.argv[1] if len(sys.argv) > 1 else "ct_head.raw")
