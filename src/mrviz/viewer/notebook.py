"""``mrviz.show``: look at an output in a Jupyter notebook."""

from __future__ import annotations

import os
from typing import Any

_servers: dict[str, Any] = {}  # one background viewer server per output, for the session


def show(result_or_path: Any, height: int = 600) -> Any:
    """Display a PNG inline, a DZI or a Cinema database in an embedded viewer.

    Parameters
    ----------
    result_or_path : JobResult or str or os.PathLike
        A job result (its published output is shown), a ``.png`` / ``.dzi``,
        or a ``.cdb`` (its sliders and drag-to-turn page).
    height : int
        Height of the embedded viewer in pixels.

    Returns
    -------
    IPython.display.Image or IPython.display.IFrame
        The PNG itself, or an IFrame of a viewer served on 127.0.0.1 (started
        once per output and kept for the session). Needs IPython (the
        ``notebook`` extra); it is imported only here.
    """
    from mrviz.errors import InputError

    path = getattr(result_or_path, "output", result_or_path)
    if path is None:
        raise InputError("show: this job result has no published output")
    path = os.fspath(path)
    try:
        from IPython.display import IFrame, Image
    except ImportError:
        raise InputError("show: needs IPython (pip install 'mrviz[notebook]')") from None
    low = path.lower()
    if low.endswith(".png"):
        if not os.path.isfile(path):
            raise InputError(f"{path}: no such file")
        return Image(filename=path)
    cinema = os.path.isfile(os.path.join(path, "data.csv"))
    if not low.endswith(".dzi") and not cinema:
        raise InputError(f"{path}: show displays a .png, a .dzi or a Cinema database (.cdb)")
    from mrviz.viewer.server import start

    key = os.path.abspath(path)
    if key not in _servers:
        _servers[key] = start(path)
    return IFrame(_servers[key].url, width="100%", height=height)
