"""The on-disk cache of what warp-touch derives from its inputs (distance grids, hand models).

``<cache>`` is ``$WARP_TOUCH_CACHE`` if set, else ``~/.cache/warp_touch``; each kind of entry has
its own sub-folder (``sdf/``, ``hand/``) of ``<key>.npz`` files, the key hashing everything the
entry is computed from. Files are written to a temporary name and renamed into place, so a
reader sees a whole file or none.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

CACHE_ENV = "WARP_TOUCH_CACHE"
READ_ERRORS = (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile)
"""What reading a missing, empty, truncated or corrupt (bad CRC) ``.npz`` entry raises: an entry
to rebuild."""


def cache_root() -> Path:
    """The cache folder: ``$WARP_TOUCH_CACHE`` or ``~/.cache/warp_touch``."""
    return Path(os.environ.get(CACHE_ENV) or "~/.cache/warp_touch").expanduser()


def write_npz_atomic(path: Path, **arrays) -> None:
    """Write ``arrays`` to the ``.npz`` file ``path`` (folders made as needed) through a
    temporary file in the same folder renamed into place; raises ``OSError`` when it cannot."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def read_npz(path: Path) -> dict[str, np.ndarray] | None:
    """All arrays of the ``.npz`` file ``path``, or None when it is missing or unreadable
    (``READ_ERRORS``, or a file that is not an ``.npz`` archive)."""
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            return None
        with data:
            return {key: data[key] for key in data.files}
    except READ_ERRORS:
        return None
