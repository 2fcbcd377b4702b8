"""Atomic output: write to a temporary file beside the destination, then rename it into place."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..exceptions import Recon3dError

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the destination folder; on success it replaces ``path``.

    The temporary name ends with the destination's suffix in lower case, for writers that
    dispatch on it (ezc3d appends ``.c3d`` to any other name).
    On any failure the temporary file is removed, so no partial output is ever left behind.
    A destination folder that does not exist, or an OS error while writing, raises ``Recon3dError``.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise Recon3dError(f"{path}: folder {folder} does not exist")
    try:
        fd, name = tempfile.mkstemp(
            dir=folder, prefix=f".{path.name}.", suffix=f".tmp{path.suffix.lower()}"
        )
    except OSError as err:
        raise Recon3dError(f"{path}: cannot write ({err.strerror or err})") from err
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except OSError as err:
        raise Recon3dError(f"{path}: cannot write ({err.strerror or err})") from err
    finally:
        tmp.unlink(missing_ok=True)
