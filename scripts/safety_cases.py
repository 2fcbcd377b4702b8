"""Hostile-but-realistic inputs through the command line of one or more checkouts: exit status,
first stderr line, whether inputs survived, what files were left. Prints a Markdown table.

    OPENBLAS_NUM_THREADS=1 python scripts/safety_cases.py [--only TEXT] [CHECKOUT …]
    (default: this checkout; --only: the cases whose name contains TEXT)

Inputs are made with this checkout's code; each checkout's ``python -m recon3d`` runs them.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import recon3d  # noqa: E402
from recon3d.io import read_c3d, write_c3d, write_trc  # noqa: E402
from recon3d.model import models_dir  # noqa: E402
from recon3d.synthetic import simulate, walking_motion  # noqa: E402

TIMEOUT = 45.0
LEG, LEG_MAP = models_dir() / "leg.urdf", models_dir() / "leg.yaml"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "-"


def make_inputs(folder: Path) -> None:
    """Trials and models for every case (a 2 s leg walk with 2 mm noise)."""
    model = recon3d.load_model(LEG, map=LEG_MAP)
    skeleton, kin = model.skeleton, model.kinematics
    truth = walking_motion(skeleton, 2.0, 100.0, seed=5)
    trial = simulate(kin, truth, 100.0, noise_m=0.002, seed=5).trial
    labels, time, xyz = trial.labels, trial.time, trial.positions
    write_c3d(folder / "t.c3d", labels, time, xyz)
    write_trc(folder / "t.trc", labels, time, xyz)
    write_trc(folder / "mm_as_m.trc", labels, time, xyz * 1000.0, unit="m")
    write_trc(folder / "m_as_mm.trc", labels, time, xyz / 1000.0, unit="mm")
    for name, value in (("1e308", 1e308), ("1e20", 1e20)):
        bad = xyz.copy()
        bad[50, 0, 0] = value / 1000.0  # written in mm
        write_trc(folder / f"x{name}.trc", labels, time, bad)
    big = xyz.copy()
    big[50, 0, 0] = 3e35  # 3e38 mm
    write_c3d(folder / "x3e38.c3d", labels, time, big)
    text = (folder / "t.trc").read_text()
    (folder / "bom.trc").write_bytes(b"\xef\xbb\xbf" + text.encode())
    lines = text.split("\n")
    lines[10], lines[11] = lines[11], lines[10]
    (folder / "swapped.trc").write_text("\n".join(lines))
    keep = [i for i, n in enumerate(labels) if n != "RTOE"]
    write_trc(folder / "no_rtoe.trc", [labels[i] for i in keep], time, xyz[:, keep])
    yaml = LEG_MAP.read_text()
    (folder / "dup.yaml").write_text(yaml + "  RASI:  {frame: femur_r, position: [0, 0, 0]}\n")
    (folder / "w1e12.yaml").write_text(
        yaml.replace(
            "RASI:  {frame: pelvis,  position: [0.05, -0.12, 0.0]}",
            "RASI:  {frame: pelvis,  position: [0.05, -0.12, 0.0], weight: 1e12}",
        )
    )
    (folder / "w1e3.yaml").write_text(
        yaml.replace(
            "RASI:  {frame: pelvis,  position: [0.05, -0.12, 0.0]}",
            "RASI:  {frame: pelvis,  position: [0.05, -0.12, 0.0], weight: 1e3}",
        )
    )
    (folder / "w1e9.yaml").write_text(yaml.replace("position: [", "weight: 1.0e+9, position: ["))
    urdf = LEG.read_text()
    (folder / "named.urdf").write_text(urdf.replace('"femur_r"', '"hip_rotation_r"'))
    (folder / "named.yaml").write_text(yaml.replace("femur_r", "hip_rotation_r"))
    (folder / "mimic.urdf").write_text(
        urdf.replace('<axis xyz="1 0 0"/>', '<axis xyz="1 0 0"/><mimic joint="hip_flexion_r"/>', 1)
    )
    (folder / "inverted.urdf").write_text(
        urdf.replace('lower="-0.17" upper="2.4"', 'lower="2.4" upper="-0.17"')
    )
    for stem in ("mimic", "inverted"):
        (folder / f"{stem}.yaml").write_text(yaml)


FIT = ["fit", "--urdf", str(LEG), "--quiet"]

REPORT = ["--report", "r.json"]


def fit(markers: str, *args: str) -> list[str]:
    """``recon3d fit`` of the leg on ``markers`` with ``args`` (``--out`` … among them)."""
    return [*FIT, "--markers", markers, *args]


def fit_model(urdf: str, *args: str) -> list[str]:
    """``recon3d fit`` of another ``urdf`` on the trial."""
    return ["fit", "--urdf", urdf, "--markers", "t.c3d", "--out", "r.csv", "--quiet", *args]


def simulate_leg(*args: str) -> list[str]:
    """``recon3d simulate`` of the leg."""
    return ["simulate", "--urdf", str(LEG), *args, "--quiet"]


OUT, UKF = ("--out", "r.csv"), ("--method", "ukf")
#: name → (arguments, files that must stay intact).
CASES: dict[str, tuple[list[str], list[str]]] = {
    "--out names the trial": (fit("t.c3d", "--out", "t.c3d"), ["t.c3d"]),
    "--markers-out names the trial": (fit("t.c3d", *OUT, "--markers-out", "t.c3d"), ["t.c3d"]),
    "--markers-out via symlink to the trial": (
        fit("t.c3d", *OUT, "--markers-out", "link.c3d"), ["t.c3d"]),
    "--out on a FIFO": (fit("t.c3d", "--out", "fifo.csv"), []),
    "--out on a character device": (fit("t.c3d", "--out", "null.csv"), []),
    "--report DIR": (fit("t.c3d", *OUT, "--report", "dir"), []),
    "--markers-out x.trc": (fit("t.c3d", *OUT, "--markers-out", "x.trc"), []),
    "ukf --marker-noise 2 (meant mm)": (fit("t.c3d", *OUT, *UKF, "--marker-noise", "2", *REPORT), []),
    "ukf --process-noise 1e30": (fit("t.c3d", *OUT, *UKF, "--process-noise", "1e30", *REPORT), []),
    "TRC in mm labelled m": (fit("mm_as_m.trc", *OUT, *REPORT), []),
    "TRC in m labelled mm": (fit("m_as_mm.trc", *OUT, *REPORT), []),
    "duplicate marker key in the map": (fit("t.c3d", "--map", "dup.yaml", *OUT, *REPORT), []),
    "weight: 1e12 in the map": (fit("t.c3d", "--map", "w1e12.yaml", *OUT, *REPORT), []),
    "weight: 1e3 in the map": (fit("t.c3d", "--map", "w1e3.yaml", *OUT, *REPORT), []),
    "all weights x 1e9": (fit("t.c3d", "--map", "w1e9.yaml", *OUT, *REPORT), []),
    "one coordinate 1e308 (TRC)": (fit("x1e308.trc", *OUT, *REPORT), []),
    "one coordinate 3e38 mm (C3D)": (fit("x3e38.c3d", *OUT, *REPORT), []),
    "one coordinate 1e20 (TRC)": (fit("x1e20.trc", *OUT, *REPORT), []),
    "joint named like a link": (fit_model("named.urdf", *REPORT), []),
    "mimic joint": (fit_model("mimic.urdf"), []),
    "lower > upper limit": (fit_model("inverted.urdf"), []),
    "TRC with UTF-8 BOM": (fit("bom.trc", *OUT, *REPORT), []),
    "non-monotonic TRC time": (fit("swapped.trc", *OUT, *REPORT), []),
    "--quiet with a missing marker": (fit("no_rtoe.trc", *OUT), []),
    "simulate --seconds 1000": (simulate_leg("--out", "long.c3d", "--seconds", "1000"), []),
    "simulate with ulimit -f 64 kB": (simulate_leg("--out", "full.c3d", "--seconds", "10"), []),
    "simulate --seconds inf": (simulate_leg("--out", "s.c3d", "--seconds", "inf"), []),
    "simulate --seconds 1e9": (simulate_leg("--out", "s.c3d", "--seconds", "1e9"), []),
    "simulate --seed -1": (simulate_leg("--out", "s.c3d", "--seed", "-1"), []),
    "simulate --truth names the map": (
        simulate_leg("--map", "dup.yaml", "--out", "s.c3d", "--truth", "dup.yaml"), ["dup.yaml"]),
}


def _prepare(case: str, folder: Path) -> None:
    if "symlink" in case:
        (folder / "link.c3d").symlink_to(folder / "t.c3d")
    if "FIFO" in case:
        os.mkfifo(folder / "fifo.csv")
    if "character device" in case:
        os.mknod(folder / "null.csv", stat.S_IFCHR | 0o666, os.makedev(1, 3))
    if "DIR" in case:
        (folder / "dir").mkdir()


def _outcome(case: str, folder: Path, done: subprocess.CompletedProcess | None, intact: dict) -> str:
    if done is None:
        return f"killed after {TIMEOUT:g} s (no end)"
    err = [line for line in done.stderr.splitlines() if line.strip()]
    parts = [f"exit {done.returncode}"]
    if "Traceback" in done.stderr:
        parts.append("traceback: " + err[-1][:70])
    elif done.returncode != 0 and err:
        parts.append(err[-1][:90])
    if "quiet" in case:
        parts.append("warning shown" if "RTOE" in done.stderr else "warning hidden")
    report = folder / "r.json"
    if done.returncode == 0 and report.is_file():
        data = json.loads(report.read_text())
        parts.append(f"{data['failed_frames']}/{data['frames']} failed, RMS {data['marker_rms_mm']:.3g} mm")
    for name in ("fifo.csv", "null.csv"):
        p = folder / name
        if p.exists() or p.is_symlink():
            kind = "FIFO" if p.is_fifo() else "device" if p.is_char_device() else "REGULAR FILE"
            parts.append(f"{name} still {kind}")
    for name, digest in intact.items():
        if _digest(folder / name) != digest:
            parts.append(f"{name} OVERWRITTEN")
    if (folder / "long.c3d").is_file():
        parts.append(f"C3D reads back {read_c3d(folder / 'long.c3d').n_frames} of 100000 frames")
    left = sorted(p.name for p in folder.iterdir() if p.name.startswith("."))
    if left:
        parts.append(f"temporaries left: {len(left)}")
    if done.returncode != 0:
        for name in ("r.csv", "full.c3d", "s.c3d"):
            if (folder / name).exists():
                parts.append(f"{name} left")
    return "; ".join(parts)


def run(checkout: Path, inputs: Path, cases: list[str]) -> dict[str, str]:
    results = {}
    for case in cases:
        args, keep = CASES[case]
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            for p in inputs.iterdir():
                shutil.copy(p, folder / p.name)
            _prepare(case, folder)
            intact = {name: _digest(folder / name) for name in keep}
            env = {**os.environ, "PYTHONPATH": str(checkout), "OPENBLAS_NUM_THREADS": "1"}
            limit: Callable[[], None] | None = None
            if "ulimit" in case:

                def limit() -> None:
                    resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))

            try:
                done = subprocess.run(
                    [sys.executable, "-m", "recon3d", *args],
                    cwd=folder,
                    env=env,
                    capture_output=True,
                    text=True,
                    timeout=TIMEOUT,
                    preexec_fn=limit,
                    check=False,
                )
            except subprocess.TimeoutExpired:
                done = None
            results[case] = _outcome(case, folder, done, intact)
        print(f"{checkout.name}: {case}: {results[case]}", file=sys.stderr)
    return results


def main() -> None:
    argv = sys.argv[1:]
    only = argv[argv.index("--only") + 1] if "--only" in argv else ""
    if only:
        del argv[argv.index("--only") : argv.index("--only") + 2]
    checkouts = [Path(p).resolve() for p in argv] or [ROOT]
    cases = [c for c in CASES if only in c]
    with tempfile.TemporaryDirectory() as tmp:
        inputs = Path(tmp)
        make_inputs(inputs)
        table = {c: run(c, inputs, cases) for c in checkouts}
    print("| case | " + " | ".join(c.name for c in checkouts) + " |")
    print("|---" * (len(checkouts) + 1) + "|")
    for case in cases:
        print(f"| {case} | " + " | ".join(table[c][case].replace("|", "/") for c in checkouts) + " |")


if __name__ == "__main__":
    main()
