"""Read every C3D sample with ``read_c3d`` and print what it found, one row per file.

Usage: ``python scripts/check_c3d_samples.py [FOLDER]`` (default: ``../shared/data/c3d``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from recon3d.exceptions import Recon3dError
from recon3d.io import read_c3d

DEFAULT = Path(__file__).resolve().parents[2] / "shared/data/c3d"
COLUMNS = (
    "file",
    "rate Hz",
    "frames",
    "first",
    "markers",
    "unit",
    "missing %",
    "skipped",
    "prefixes",
)


def row(path: Path, root: Path) -> tuple[str, ...]:
    """One table row for a C3D file (or its error)."""
    name = str(path.relative_to(root))
    try:
        trial = read_c3d(path)
    except Recon3dError as err:
        return (name, f"error: {err}")
    meta = trial.meta
    skipped = f"{len(meta['skipped'])} non-marker + {meta['unlabelled']} unlabelled"
    return (
        name,
        f"{meta['rate']:.5g}",
        str(trial.n_frames),
        str(meta["first_frame"]),
        str(len(trial.labels)),
        meta["unit"],
        f"{100 * np.isnan(trial.positions[..., 0]).mean():.1f}",
        skipped,
        " ".join(meta["prefixes"]) or "-",
    )


def main(argv: list[str]) -> int:
    """Print the table; the exit status is 1 if any file could not be read."""
    root = Path(argv[0]) if argv else DEFAULT
    rows = [row(p, root) for p in sorted(root.rglob("*")) if p.suffix.lower() == ".c3d"]
    if not rows:
        print(f"no C3D file under {root}", file=sys.stderr)
        return 1
    print("| " + " | ".join(COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for cells in rows:
        print("| " + " | ".join(cells) + " |")
    return int(any(cells[1].startswith("error") for cells in rows))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
