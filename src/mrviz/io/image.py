"""PNG images and Deep Zoom (DZI) tile pyramids.

A DZI pyramid is a descriptor ``NAME.dzi`` plus ``NAME_files/LEVEL/COL_ROW.png``
(or ``.jpg``).
Level ``max_level = ceil(log2(max(w, h)))`` is the full resolution; each level
below halves the size (rounding up) down to 1 x 1 at level 0. Tiles here have
no overlap, so a tile of level ``l - 1`` is made from (at most) the 2 x 2 tiles
of level ``l`` below it: coarser levels are built tile by tile from finer tiles,
never from an assembled image.

Tiles are RGBA, either uint8 (straight alpha, as stored in PNG) or float in
0..1 (premultiplied); downsampling averages premultiplied colour, so
transparent pixels do not darken edges.
"""

from __future__ import annotations

import math
import os
import shutil
import threading
from collections.abc import Callable

import numpy as np

from mrviz.io.atomic import DZI_COMMENT, PNG_SOFTWARE, atomic_path


def write_png(path: str, rgba: np.ndarray) -> None:
    """Write an image as PNG, atomically.

    Parameters
    ----------
    rgba : numpy.ndarray, shape (h, w, 4) or (h, w, 3) or (h, w), uint8
    """
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    a = np.ascontiguousarray(rgba)
    if a.dtype != np.uint8:
        raise TypeError(f"write_png needs uint8 pixels, got {a.dtype}")
    mode = "L" if a.ndim == 2 else {3: "RGB", 4: "RGBA"}[a.shape[2]]
    info = PngInfo()
    info.add_text("Software", PNG_SOFTWARE)  # marks it as mrviz's (io.atomic.output_kind)
    with atomic_path(path) as tmp:
        Image.fromarray(a, mode).save(tmp, format="PNG", compress_level=1, pnginfo=info)


# --------------------------------------------------------------------------- PNG strips
#
# A PNG's pixels are one zlib stream. Strips of rows compressed independently
# (raw deflate ended by a full flush, so each ends on a byte boundary and no
# back-reference crosses it) can be concatenated into that stream; the zlib
# trailer is the Adler-32 of all rows, combined from the strips' own. So
# reducers encode their strips in parallel and publish only copies bytes.

_ADLER_BASE = 65521
#: Rows per independently compressed piece: the PNG's bytes do not depend on
#: how many rows each writer had (tile size, reducer count).
STRIP_ROWS = 8
#: Size of the PNG's IDAT chunks.
IDAT_BYTES = 1 << 20


def adler32_combine(a1: int, a2: int, len2: int) -> int:
    """Adler-32 of ``A + B`` from ``adler32(A)``, ``adler32(B)`` and ``len(B)``
    (zlib's ``adler32_combine``)."""
    rem = len2 % _ADLER_BASE
    s1 = a1 & 0xFFFF
    s2 = (rem * s1) % _ADLER_BASE
    s1 += (a2 & 0xFFFF) + _ADLER_BASE - 1
    s2 += ((a1 >> 16) & 0xFFFF) + ((a2 >> 16) & 0xFFFF) + _ADLER_BASE - rem
    s1 %= _ADLER_BASE
    s2 %= _ADLER_BASE
    return s1 | (s2 << 16)


def sub_filter(rows: np.ndarray) -> np.ndarray:
    """PNG rows ``(h, w, c)`` uint8 with the Sub filter: ``(h, 1 + w * c)``, each
    row its filter byte (1) then each byte minus the byte one pixel left."""
    h, w, c = rows.shape
    flat = np.ascontiguousarray(rows).reshape(h, w * c)
    filt = np.empty((h, 1 + w * c), np.uint8)
    filt[:, 0] = 1
    filt[:, 1:1 + c] = flat[:, :c]
    np.subtract(flat[:, c:], flat[:, :-c], out=filt[:, 1 + c:])
    return filt


def encode_png_strip(rows: np.ndarray, level: int = 1) -> tuple[bytes, int, int]:
    """Compress rows of a PNG as independent pieces of its zlib stream (one
    per :data:`STRIP_ROWS` rows, so the bytes do not depend on where strips
    are cut, as long as cuts fall on multiples of it).

    Parameters
    ----------
    rows : numpy.ndarray, shape (h, w, c), uint8
        ``c`` = 3 (RGB) or 4 (RGBA), as the whole image.

    Returns
    -------
    data : bytes
        Raw deflate data ending in a full flush (not final).
    adler : int
        Adler-32 of the filtered rows.
    length : int
        Bytes of the filtered rows (``h * (1 + w * c)``).
    """
    import zlib

    filt = sub_filter(rows)
    raw = filt.tobytes()
    step = STRIP_ROWS * filt.shape[1]
    data = []
    for s in range(0, len(raw), step):
        z = zlib.compressobj(level, zlib.DEFLATED, -15)
        data.append(z.compress(raw[s:s + step]) + z.flush(zlib.Z_FULL_FLUSH))
    return b"".join(data), zlib.adler32(raw), len(raw)


def write_png_strips(path: str, width: int, height: int, channels: int, strips) -> None:
    """Write a PNG from strips of :func:`encode_png_strip`, in row order, atomically.

    Parameters
    ----------
    strips : iterable of (bytes, int, int)
        Every row of the image exactly once, top to bottom.
    """
    import struct
    import zlib

    def chunk(f, kind: bytes, data: bytes) -> None:
        f.write(struct.pack(">I", len(data)))
        f.write(kind)
        f.write(data)
        f.write(struct.pack(">I", zlib.crc32(data, zlib.crc32(kind))))

    color_type = {3: 2, 4: 6}[channels]
    adler, total = 1, 0
    idat = bytearray(b"\x78\x01")  # zlib header: deflate, 32K window, fastest
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        chunk(f, b"IHDR", struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0))
        chunk(f, b"tEXt", b"Software\x00" + PNG_SOFTWARE.encode())  # io.atomic.output_kind
        for data, a, n in strips:
            idat += data
            while len(idat) >= IDAT_BYTES:  # chunk boundaries independent of the strips
                chunk(f, b"IDAT", bytes(idat[:IDAT_BYTES]))
                del idat[:IDAT_BYTES]
            adler = adler32_combine(adler, a, n)
            total += n
        if total != height * (1 + width * channels):
            raise ValueError(f"{path}: strips hold {total} bytes of rows, the image "
                             f"{height * (1 + width * channels)}")
        # an empty final fixed-Huffman block, then the Adler-32 of every row
        idat += b"\x03\x00" + struct.pack(">I", adler)
        chunk(f, b"IDAT", bytes(idat))
        chunk(f, b"IEND", b"")


def read_png(path: str) -> np.ndarray:
    """Read a PNG as RGBA uint8, shape (h, w, 4)."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGBA"))


def to_premultiplied(tile: np.ndarray) -> np.ndarray:
    """uint8 straight-alpha RGBA -> float32 premultiplied (float input is returned as is)."""
    if tile.dtype != np.uint8:
        return tile.astype(np.float32, copy=False)
    t = tile.astype(np.float32) / 255.0
    t[..., :3] *= t[..., 3:4]
    return t


def to_straight_uint8(premult: np.ndarray) -> np.ndarray:
    """float32 premultiplied RGBA -> uint8 straight alpha (uint8 input is returned as is)."""
    if premult.dtype == np.uint8:
        return premult
    p = premult.astype(np.float64)
    a = p[..., 3:4]
    rgb = np.divide(p[..., :3], a, out=np.zeros_like(p[..., :3]), where=a > 0)
    return np.clip(np.rint(np.concatenate([rgb, a], axis=-1) * 255.0), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- DZI geometry


def max_level(width: int, height: int) -> int:
    """Full-resolution level of a DZI pyramid."""
    return max(0, math.ceil(math.log2(max(width, height, 1))))


def level_size(width: int, height: int, level: int) -> tuple[int, int]:
    """Image size at ``level``."""
    s = max_level(width, height) - level
    return max(1, -(-width // (1 << s))), max(1, -(-height // (1 << s)))


def tile_grid(width: int, height: int, level: int, tile: int) -> tuple[int, int]:
    """Tiles per row and per column at ``level``."""
    w, h = level_size(width, height, level)
    return -(-w // tile), -(-h // tile)


def tile_shape(width: int, height: int, level: int, tile: int, col: int, row: int
               ) -> tuple[int, int]:
    """(height, width) of tile ``(col, row)`` at ``level``."""
    w, h = level_size(width, height, level)
    return min(tile, h - row * tile), min(tile, w - col * tile)


def files_dir(dzi_path: str) -> str:
    """``NAME_files`` beside ``NAME.dzi``."""
    return os.path.splitext(str(dzi_path))[0] + "_files"


def tile_path(files: str, level: int, col: int, row: int, fmt: str = "png") -> str:
    return os.path.join(files, str(level), f"{col}_{row}.{fmt}")


def dzi_xml(width: int, height: int, tile: int, overlap: int = 0, fmt: str = "png") -> str:
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f"<!-- {DZI_COMMENT} -->\n"
        '<Image xmlns="http://schemas.microsoft.com/deepzoom/2008" '
        f'Format="{fmt}" Overlap="{overlap}" TileSize="{tile}">\n'
        f'  <Size Width="{width}" Height="{height}"/>\n'
        "</Image>\n"
    )


def write_dzi_descriptor(path: str, width: int, height: int, tile: int, fmt: str = "png"
                         ) -> None:
    """Write the ``.dzi`` XML descriptor atomically (``fmt``: tile file
    extension, ``png`` or ``jpg``)."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(dzi_xml(width, height, tile, fmt=fmt))


def read_dzi_descriptor(path: str) -> dict:
    """Width, height, tile size, overlap and format of a ``.dzi`` descriptor."""
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    size = next(e for e in root if e.tag.endswith("Size"))
    return {"width": int(size.get("Width")), "height": int(size.get("Height")),
            "tile": int(root.get("TileSize")), "overlap": int(root.get("Overlap")),
            "format": root.get("Format")}


# --------------------------------------------------------------------------- tiles


class TileStore:
    """Reads and writes the tiles of a DZI ``_files`` directory.

    Parameters
    ----------
    files : str
        The ``_files`` directory.
    width, height, tile : int
        Full-resolution size and tile size.
    empty : (r, g, b, a)
        Colour of the tiles :meth:`write_empty` writes (default transparent).
    """

    def __init__(self, files: str, width: int, height: int, tile: int, fmt: str = "png",
                 empty: tuple = (0, 0, 0, 0)):
        self.files, self.width, self.height, self.tile, self.fmt = files, width, height, tile, fmt
        self.empty = tuple(int(c) for c in empty)
        self.top = max_level(width, height)
        self._empty: dict[tuple[int, int], str] = {}
        self._empty_lock = threading.Lock()

    def path(self, level: int, col: int, row: int) -> str:
        return tile_path(self.files, level, col, row, self.fmt)

    def shape(self, level: int, col: int, row: int) -> tuple[int, int]:
        return tile_shape(self.width, self.height, level, self.tile, col, row)

    def write(self, level: int, col: int, row: int, tile: np.ndarray) -> None:
        """Write one tile (uint8 straight or float premultiplied RGBA); its
        shape must be :meth:`shape`."""
        want = self.shape(level, col, row)
        if tuple(tile.shape[:2]) != want:
            raise ValueError(f"tile {level}/{col}_{row} has shape {tile.shape[:2]}, want {want}")
        p = self.path(level, col, row)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        _write_tile_file(p, to_straight_uint8(tile), self.fmt)

    def read(self, level: int, col: int, row: int) -> np.ndarray | None:
        """A tile as uint8 RGBA, or None when its file is missing (= transparent)."""
        p = self.path(level, col, row)
        if not os.path.exists(p):
            return None
        return read_png(p)

    def write_empty(self, level: int, col: int, row: int) -> None:
        """Write an empty tile (a hard link to one file per tile shape)."""
        shape = self.shape(level, col, row)
        p = self.path(level, col, row)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        with self._empty_lock:  # build_levels writes from several threads
            src = self._empty.get(shape)
            if src is None:
                src = os.path.join(self.files, f".empty_{shape[1]}x{shape[0]}.{self.fmt}")
                _write_tile_file(src, self.empty_tile(shape), self.fmt)
                self._empty[shape] = src
        try:
            os.link(src, p)
        except OSError:
            shutil.copyfile(src, p)

    def empty_tile(self, shape: tuple[int, int]) -> np.ndarray:
        """An empty tile of ``shape`` (h, w) as uint8 RGBA."""
        t = np.empty(tuple(shape) + (4,), np.uint8)
        t[...] = self.empty
        return t

    def parent(self, level: int, col: int, row: int,
               get: Callable[[int, int, int], np.ndarray | None] | None = None
               ) -> np.ndarray | None:
        """Tile ``(col, row)`` of ``level`` made from its children at ``level + 1``."""
        get = get or self.read
        ncols, nrows = tile_grid(self.width, self.height, level + 1, self.tile)
        kids = [[None, None], [None, None]]
        for r in range(2):
            for c in range(2):
                cc, rr = 2 * col + c, 2 * row + r
                if cc < ncols and rr < nrows:
                    kids[r][c] = get(level + 1, cc, rr)
        if all(k is None for row_ in kids for k in row_):
            return None
        return _parent_from(kids, self.shape(level, col, row), self.tile,
                            [[self._child_shape(level + 1, 2 * col + c, 2 * row + r, ncols, nrows)
                              for c in range(2)] for r in range(2)])

    def _child_shape(self, level, col, row, ncols, nrows):
        if col >= ncols or row >= nrows:
            return (0, 0)
        return self.shape(level, col, row)

    def build_levels(self, from_level: int, to_level: int = 0,
                     cols: range | None = None, rows: range | None = None) -> None:
        """Write levels ``from_level - 1`` down to ``to_level`` from the tiles of
        ``from_level`` (optionally only the parents of the given tile columns and
        rows of ``from_level``); missing children count as transparent."""
        from concurrent.futures import ThreadPoolExecutor

        def one(level: int, col: int, row: int) -> None:
            t = self.parent(level, col, row)
            if t is None:
                self.write_empty(level, col, row)
            else:
                self.write(level, col, row, t)

        # a level's tiles are independent; decoding, halving (nogil) and encoding
        # release the GIL, so threads use the cores the finished tasks left idle
        with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            for level in range(from_level - 1, to_level - 1, -1):
                ncols, nrows = tile_grid(self.width, self.height, level, self.tile)
                if cols is not None:
                    cols = range(cols.start // 2, -(-cols.stop // 2))
                    rows = range(rows.start // 2, -(-rows.stop // 2))
                todo = [(col, row) for row in (rows if rows is not None else range(nrows))
                        for col in (cols if cols is not None else range(ncols))
                        if col < ncols and row < nrows]
                if len(todo) < 4:
                    for col, row in todo:
                        one(level, col, row)
                else:
                    list(pool.map(lambda cr, lv=level: one(lv, *cr), todo))

    def fill_missing(self, level: int) -> int:
        """Write transparent tiles where ``level`` has none; returns how many."""
        ncols, nrows = tile_grid(self.width, self.height, level, self.tile)
        n = 0
        for row in range(nrows):
            for col in range(ncols):
                if not os.path.exists(self.path(level, col, row)):
                    self.write_empty(level, col, row)
                    n += 1
        return n

    def cleanup(self) -> None:
        for p in self._empty.values():
            if os.path.exists(p):
                os.remove(p)
        for f in os.listdir(self.files):
            if f.startswith(".empty_"):
                os.remove(os.path.join(self.files, f))


def _parent_from(kids, shape, tile, kid_shapes) -> np.ndarray:
    """Average 2 x 2 children (some None = transparent) into a uint8 parent of ``shape``."""
    from mrviz.kernels.downsample import halve_rgba

    h, w = shape
    eh = kid_shapes[0][0][0] + kid_shapes[1][0][0]
    ew = kid_shapes[0][0][1] + kid_shapes[0][1][1]
    block = np.zeros((2 * h, 2 * w, 4), np.uint8)
    for r in range(2):
        for c in range(2):
            k = kids[r][c]
            if k is None:
                continue
            k = to_straight_uint8(k)
            block[r * tile:r * tile + k.shape[0], c * tile:c * tile + k.shape[1]] = k
    return halve_rgba(block, eh, ew, h, w)


#: Tile file formats of a DZI pyramid (the descriptor's ``Format``, the tiles' extension).
TILE_FORMATS = ("png", "jpg")
#: JPEG quality of ``jpg`` tiles.
JPEG_QUALITY = 90


def png_bytes(rgba: np.ndarray, level: int = 1) -> bytes:
    """A whole PNG file of ``rgba`` (h, w, 4) uint8: the Sub filter and zlib at
    ``level`` (several times faster than Pillow's encoder at its fastest)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(data, zlib.crc32(kind)))

    h, w, c = rgba.shape
    filt = sub_filter(rgba)
    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, {3: 2, 4: 6}[c], 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(filt.tobytes(), level)) + chunk(b"IEND", b""))


def _write_tile_file(path: str, rgba: np.ndarray, fmt: str = "png") -> None:
    """One tile file; ``jpg`` drops the alpha (its tiles are drawn over an
    opaque background)."""
    tmp = path + ".tmp"
    a = np.ascontiguousarray(rgba)
    if fmt == "jpg":
        from PIL import Image

        h, w = a.shape[:2]  # Pillow drops the alpha 3x faster than a strided numpy copy
        Image.frombuffer("RGBA", (w, h), a, "raw", "RGBA", 0, 1).convert("RGB").save(
            tmp, format="JPEG", quality=JPEG_QUALITY)
    else:
        with open(tmp, "wb") as f:
            f.write(png_bytes(a))
    os.replace(tmp, path)


def publish_dzi(tmp_files: str, dzi_path: str, width: int, height: int, tile: int,
                fmt: str = "png") -> None:
    """Move a finished ``_files`` directory into place and write the descriptor last."""
    from mrviz.io.atomic import publish

    publish(tmp_files, files_dir(dzi_path))
    write_dzi_descriptor(dzi_path, width, height, tile, fmt)
    _write_viewer_page(dzi_path)


def _write_viewer_page(dzi_path: str) -> None:
    """``index.html`` and OpenSeadragon beside the DZI (:mod:`mrviz.viewer.page`)."""
    from mrviz.viewer.page import write_index

    write_index(dzi_path)


def build_pyramid(tmp_files: str, width: int, height: int, tile: int, from_level: int | None = None,
                  empty: tuple = (0, 0, 0, 0), fmt: str = "png") -> None:
    """Complete a pyramid whose levels ``from_level`` (default: the full
    resolution) and above exist except for empty tiles: write the missing tiles
    of those levels as ``empty`` and build every coarser level from
    ``from_level``."""
    store = TileStore(tmp_files, width, height, tile, fmt=fmt, empty=empty)
    start = store.top if from_level is None else from_level
    for level in range(store.top, start - 1, -1):
        store.fill_missing(level)
    store.build_levels(start, 0)
    store.cleanup()


def write_dzi(dzi_path: str, image: np.ndarray, tile: int = 256) -> None:
    """Write a whole in-memory image as a DZI pyramid (for small images and tests)."""
    from mrviz.io.atomic import temp_name

    h, w = image.shape[:2]
    tmp = temp_name(files_dir(dzi_path))
    store = TileStore(tmp, w, h, tile)
    ncols, nrows = tile_grid(w, h, store.top, tile)
    for r in range(nrows):
        for c in range(ncols):
            store.write(store.top, c, r, image[r * tile:(r + 1) * tile, c * tile:(c + 1) * tile])
    store.build_levels(store.top, 0)
    store.cleanup()
    publish_dzi(tmp, dzi_path, w, h, tile)
