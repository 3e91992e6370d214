"""Movies: frames (PNG files) to an H.264 MP4 through ``imageio-ffmpeg``.

``imageio-ffmpeg``'s wheel carries its own ffmpeg binary; it is the optional
extra ``mrviz[movie]``. Frames are streamed to ffmpeg one at a time (memory
holds one frame), RGB (an alpha channel is composited over black), yuv420p
(so every player opens it), which needs an even width and height.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

from mrviz.errors import InputError

EXTRA = "pip install 'mrviz[movie]'"
#: The comment every mrviz movie carries (:func:`mrviz.io.atomic.output_kind`).
COMMENT = "written by mrviz"


def _ffmpeg():
    try:
        import imageio_ffmpeg
    except ImportError:
        raise InputError(f"a .mp4 movie needs imageio-ffmpeg: {EXTRA}") from None
    return imageio_ffmpeg


def check_movie(size: tuple[int, int], fps: float) -> None:
    """Refuse, before any work, a movie that cannot be written."""
    import math

    _ffmpeg()
    w, h = (int(v) for v in size)
    if w % 2 or h % 2:
        raise InputError(f"--size: an H.264 movie needs an even width and height, got {w}x{h}")
    if not (math.isfinite(float(fps)) and 0 < float(fps) <= 240):
        raise InputError(f"--fps: must be in (0, 240] frames a second, got {fps}")


def write_movie(path: str, frames: Iterable[str], fps: float = 24.0) -> int:
    """Encode the PNG files ``frames`` (all one size) in order into ``path``
    (written under a temporary name, renamed when whole); returns the frame
    count."""
    import numpy as np
    from PIL import Image

    from mrviz.io.atomic import atomic_path

    iio = _ffmpeg()
    frames = list(frames)
    if not frames:
        raise InputError(f"{path}: no frames")
    with Image.open(frames[0]) as im:
        w, h = im.size
    if w % 2 or h % 2:
        raise InputError(f"{frames[0]}: an H.264 movie needs an even width and height, got "
                         f"{w}x{h}")
    with atomic_path(path) as tmp:
        writer = iio.write_frames(tmp, (w, h), fps=float(fps), codec="libx264",
                                  pix_fmt_out="yuv420p", macro_block_size=2, quality=None,
                                  output_params=["-crf", "18", "-movflags", "+faststart",
                                                 "-metadata", f"comment={COMMENT}",
                                                 "-f", "mp4"],
                                  ffmpeg_log_level="error")
        writer.send(None)
        try:
            for name in frames:
                with Image.open(name) as im:
                    if im.size != (w, h):
                        raise InputError(f"{name}: {im.size[0]}x{im.size[1]}, the first frame "
                                         f"{w}x{h}: a movie needs one size")
                    if im.mode == "RGBA":  # over black, as the premultiplied samples were
                        a = np.asarray(im, np.uint16)
                        rgb = (a[..., :3] * a[..., 3:4] + 127) // 255
                        data = np.ascontiguousarray(rgb.astype(np.uint8))
                    else:
                        data = np.ascontiguousarray(np.asarray(im.convert("RGB")))
                writer.send(data)
        finally:
            writer.close()
    return len(frames)


def is_movie(path: str) -> bool:
    """Whether ``path`` is an MP4 mrviz wrote (its comment, near the start or the end)."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            if size > 1 << 16:
                f.seek(max(1 << 16, size - (1 << 16)))
                head += f.read()
    except OSError:
        return False
    return head[4:8] == b"ftyp" and COMMENT.encode() in head


def frames_of_database(path: str, by: str | None = None) -> list[str]:
    """The image files of a Cinema database in movie order: the database's
    rows, or with ``by`` one row per value of that parameter (ascending),
    every other parameter at the value of the first row."""
    from mrviz.io.cinema import FILE_COLUMN, read_database

    header, rows = read_database(path)
    f = header.index(FILE_COLUMN)
    if by is not None:
        if by not in header or by == FILE_COLUMN:
            params = [h for h in header if h != FILE_COLUMN]
            raise InputError(f"--by {by}: {path} has no such parameter (it has "
                             f"{', '.join(params)})")
        b = header.index(by)
        fixed = {i: rows[0][i] for i in range(len(header)) if i not in (b, f)}
        picked = [r for r in rows if all(r[i] == v for i, v in fixed.items())]

        def key(r):
            try:
                return (0, float(r[b]), "")
            except ValueError:
                return (1, 0.0, r[b])

        rows = sorted(picked, key=key)
    out = []
    for r in rows:
        name = os.path.join(path, r[f])
        if not name.lower().endswith(".png") and not name.lower().endswith((".jpg", ".jpeg")):
            raise InputError(f"{name}: a movie needs PNG or JPEG images (Deep Zoom views "
                             "cannot be frames)")
        if not os.path.isfile(name):
            raise InputError(f"{name}: missing (named in {path}/data.csv)")
        out.append(name)
    return out


def movie_of_database(path: str, output: str, by: str | None = None, fps: float = 24.0,
                      overwrite: bool = False) -> int:
    """Write the movie of a Cinema database (see :func:`frames_of_database`);
    returns the frame count."""
    import math

    from mrviz.io.atomic import check_outputs

    if not str(output).lower().endswith(".mp4"):
        raise InputError(f"{output}: a movie's name must end in .mp4")
    if not (math.isfinite(float(fps)) and 0 < float(fps) <= 240):
        raise InputError(f"--fps: must be in (0, 240] frames a second, got {fps}")
    _ffmpeg()
    frames = frames_of_database(path, by)
    check_outputs([(str(output), "mp4")], [os.path.join(path, "data.csv"), *frames], overwrite)
    return write_movie(str(output), frames, fps)
