"""Read every C3D sample with ``read_c3d`` and print what it found, one row per file, with the
largest difference to ezc3d's points on the kept markers (the NumPy reader against ezc3d; NaN
masks compared too).

Usage: ``python scripts/check_c3d_samples.py [FOLDER]`` (default: ``../shared/data/c3d``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import ezc3d
import numpy as np

from recon3d.exceptions import Recon3dError
from recon3d.io import read_c3d
from recon3d.io.common import unit_scale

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
    "vs ezc3d",
)


def versus_ezc3d(path: Path, trial) -> str:
    """Largest |read_c3d − ezc3d| [m] over the kept markers, or how the NaN masks differ."""
    c3d = ezc3d.c3d(str(path))
    point = c3d["parameters"]["POINT"]
    labels = list(point["LABELS"]["value"])
    for k in range(2, 100):
        if f"LABELS{k}" not in point:
            break
        labels += list(point[f"LABELS{k}"]["value"])
    columns = [labels.index(raw) for raw in trial.meta["raw_labels"]]
    xyz = c3d["data"]["points"][:3, columns].transpose(2, 1, 0) * unit_scale(trial.meta["unit"], path)
    xyz[(xyz == 0).all(axis=2) | np.isnan(xyz).any(axis=2)] = np.nan
    if xyz.shape != trial.positions.shape:
        return f"shape {xyz.shape} vs {trial.positions.shape}"
    masks = np.isnan(xyz) != np.isnan(trial.positions)
    if masks.any():
        return f"{int(masks.any(axis=2).sum())} NaN differences"
    return f"{np.nanmax(np.abs(xyz - trial.positions), initial=0.0):.1e} m"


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
        versus_ezc3d(path, trial),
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
