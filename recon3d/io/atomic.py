"""Atomic output: write to a temporary file beside the destination, then rename it into place.

Only regular files are ever replaced: a FIFO, a device or a folder at the destination is an error,
and a symbolic link is followed (its target is replaced, the link is kept). Every temporary file
is registered until it is renamed or removed, so that SIGTERM / SIGINT remove it too
(``install_signal_cleanup``).
"""

from __future__ import annotations

import os
import signal
import stat
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..exceptions import OutputError

_UMASK = os.umask(0)
os.umask(_UMASK)

#: Temporary files that exist right now (removed by the signal handler) → the file each will become.
_LIVE: dict[Path, Path] = {}
_KINDS = {
    stat.S_ISDIR: "a folder",
    stat.S_ISFIFO: "a FIFO",
    stat.S_ISCHR: "a character device",
    stat.S_ISBLK: "a block device",
    stat.S_ISSOCK: "a socket",
}


def _kind(mode: int) -> str:
    """``"a FIFO"``, ``"a folder"``, … for a non-regular file mode, ``""`` for a regular file."""
    if stat.S_ISREG(mode):
        return ""
    return next((name for test, name in _KINDS.items() if test(mode)), "not a regular file")


def destination(path: str | os.PathLike, what: str = "") -> Path:
    """The file that writing ``path`` replaces: symbolic links and ``..`` resolved.

    Raises ``OutputError`` if something other than a regular file is there, or if the folder
    does not exist. ``what`` names the option in messages (``--out``).
    """
    given = Path(path)
    label = f"{what} {given}" if what else str(given)
    if str(path) == "" or given.name in ("", ".", ".."):
        raise OutputError(f"{label}: not a file name", what, given)
    try:
        st = os.stat(given)
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise OutputError(f"{label}: cannot use it ({err.strerror or err})", what, given) from None
    if st is not None and (kind := _kind(st.st_mode)):
        raise OutputError(f"{label}: is {kind}, not a regular file; refusing to replace it", what, given)
    target = given.resolve()
    if not target.parent.is_dir():
        # (a symbolic link names the folder it points into)
        folder = given.parent if target.parent == given.parent.resolve() else target.parent
        raise OutputError(f"{label}: folder {folder} does not exist", what, given)
    return target


def new_temporary(target: Path, what: str = "") -> Path:
    """Create an empty registered temporary file beside ``target`` (same folder, so renaming it
    onto ``target`` is atomic); its name ends with ``.tmp<suffix>`` in lower case, for writers that
    dispatch on the suffix (ezc3d appends ``.c3d`` to any other name)."""
    try:
        fd, name = tempfile.mkstemp(
            dir=target.parent, prefix=f".{target.name}.", suffix=f".tmp{target.suffix.lower()}"
        )
    except OSError as err:
        label = f"{what} {target}" if what else str(target)
        raise OutputError(
            f"{label}: cannot write in {target.parent} ({err.strerror or err})", what, target
        ) from err
    os.close(fd)
    tmp = Path(name)
    _LIVE[tmp] = target
    return tmp


def published_name(path: Path) -> str:
    """The file name ``path`` will have: its target's for a live temporary (a writer that records
    its own file name, as TRC's header does, names the file the user asked for)."""
    return _LIVE.get(path, path).name


def discard(tmp: Path) -> None:
    """Remove a temporary file (if it still exists) and forget it."""
    tmp.unlink(missing_ok=True)
    _LIVE.pop(tmp, None)


def publish(tmp: Path, target: Path) -> None:
    """Give ``tmp`` the usual file permissions and rename it onto ``target``."""
    os.chmod(tmp, 0o666 & ~_UMASK)
    os.replace(tmp, target)
    _LIVE.pop(tmp, None)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the destination folder; on success it replaces ``path``.

    On any failure the temporary file is removed, so no partial output is ever left behind.
    A destination that is not a regular file, a folder that does not exist, or an OS error while
    writing (disk full, file too large) raises ``Recon3dError``.
    """
    target = destination(path)
    tmp = new_temporary(target)
    try:
        yield tmp
        publish(tmp, target)
    except OSError as err:
        raise OutputError(f"{path}: cannot write ({err.strerror or err})", "", Path(path)) from err
    finally:
        discard(tmp)


def _remove_live_and_exit(signum: int, _frame: object) -> None:
    for tmp in list(_LIVE):
        discard(tmp)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


def install_signal_cleanup() -> None:
    """Make SIGTERM and SIGINT remove every live temporary file first (SIGTERM then exits with
    status 143, SIGINT raises ``KeyboardInterrupt`` as usual)."""
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, _remove_live_and_exit)
