"""A command's outputs, checked against its inputs before any work and written all or nothing.

``OutputSet`` takes the inputs and outputs of a command (option → path). On construction it
resolves every path (symbolic links, ``..``, hard links by device and inode), and raises
``OutputError`` when an output names an input or another output, is not a regular file (a FIFO,
a device, a folder), lacks a required suffix, or lies in a folder that does not exist or cannot
be written. ``commit()`` then gives one temporary file per output; only when every writer
succeeded are they all renamed into place, otherwise all are removed::

    outputs = OutputSet({"--markers": trial}, {"--out": out, "--report": report})
    ...                                   # the solve
    with outputs.commit() as tmp:
        write_result_csv(tmp["--out"], ...)
        if tmp.get("--report"): write_report(tmp["--report"], ...)
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

from ..exceptions import OutputError, Recon3dError
from .atomic import destination, discard, new_temporary, publish

PathLike = str | os.PathLike


def _identity(path: Path) -> tuple:
    """What two paths naming the same file share: (device, inode) if it exists, else the resolved
    path."""
    try:
        st = os.stat(path)
    except OSError:
        return ("path", str(path.resolve()))
    return ("inode", st.st_dev, st.st_ino)


class OutputSet:
    """Outputs of one command, checked against its inputs and each other (see the module doc).

    Args:
        inputs: option → path of every file the command reads (None: not given).
        outputs: option → path of every file it writes (None: not requested).
        suffixes: option → the file name suffixes that output needs (e.g. ``(".c3d",)``).
    """

    def __init__(
        self,
        inputs: Mapping[str, PathLike | None],
        outputs: Mapping[str, PathLike | None],
        suffixes: Mapping[str, Sequence[str]] | None = None,
    ) -> None:
        self.targets: dict[str, Path] = {}
        self.given: dict[str, Path] = {}
        seen: dict[tuple, tuple[str, Path]] = {}
        for option, path in inputs.items():
            if path is not None and Path(path).exists():
                seen.setdefault(_identity(Path(path)), (option, Path(path)))
        for option, path in outputs.items():
            if path is None:
                continue
            given = Path(path)
            allowed = tuple((suffixes or {}).get(option, ()))
            if allowed and given.suffix.lower() not in allowed:
                raise OutputError(
                    f"{option} {given}: use a {' or '.join(allowed)} file name", option, given
                )
            target = destination(given, option)
            for key in {_identity(given), ("path", str(target))}:
                if key in seen:
                    other, other_path = seen[key]
                    raise OutputError(
                        f"{option} {given} is the same file as {other} {other_path}; "
                        "refusing to overwrite it",
                        option,
                        given,
                    )
                seen[key] = (option, given)
            self.targets[option], self.given[option] = target, given
        for folder in {t.parent for t in self.targets.values()}:
            option = next(o for o, t in self.targets.items() if t.parent == folder)
            discard(new_temporary(self.targets[option], option))  # the folder accepts new files

    def __contains__(self, option: str) -> bool:
        return option in self.targets

    def paths(self) -> list[Path]:
        """The outputs as given, in order."""
        return list(self.given.values())

    @contextmanager
    def commit(self) -> Iterator[dict[str, Path]]:
        """Yield option → temporary path; rename them all into place if the block succeeds,
        remove them all otherwise (an error, SIGINT or SIGTERM)."""
        temporaries: dict[str, Path] = {}
        try:
            for option, target in self.targets.items():
                temporaries[option] = new_temporary(target, option)
            yield temporaries
            for option, tmp in temporaries.items():
                if tmp.stat().st_size == 0:
                    raise OutputError(f"{option} {self.given[option]}: nothing was written", option)
            for option, tmp in temporaries.items():
                try:
                    publish(tmp, self.targets[option])
                except OSError as err:
                    raise OutputError(
                        f"{option} {self.given[option]}: cannot write ({err.strerror or err})", option
                    ) from err
        except Recon3dError as err:
            text = str(err)
            for option, tmp in temporaries.items():  # name the output, not its temporary file
                text = text.replace(str(tmp), f"{option} {self.given[option]}")
            if text == str(err):
                raise
            raise OutputError(text, getattr(err, "option", ""), getattr(err, "path", None)) from err
        except OSError as err:
            raise OutputError(f"cannot write the outputs ({err.strerror or err})") from err
        finally:
            for tmp in temporaries.values():
                discard(tmp)
