"""Open the recording of every trial in rerun's viewer and take a screenshot of it.

    python scripts/viewer_screenshots.py [--data ../shared/data/c3d] [--out-dir /tmp/viewer]
                                         [--docs docs/viewer.png --docs-trial FOLDER_STEM]
                                         [--window 1600x1000]

Trials: every ``.c3d`` and ``.trc`` below ``--data`` fitted as a new user would (``recon3d fit
--urdf human --markers TRIAL --rrd REC``; those it cannot read are listed with the error), the
bundled leg example (``models/leg_walk.c3d`` with ``models/leg.urdf``), 2 s of the crank-slider
(``--root fixed``, simulated turning once per second with 1 mm noise) and, when ``--opensim``
holds it, OpenSim's gait2354 walk (a Y-up trial: ``subject01_walk1.trc`` with the scaled model
imported by ``recon3d import-osim`` with its IK setup). Each recording is opened
with ``rerun REC --screenshot-to PNG --window-size …``. It needs a display: without one, run it
as ``xvfb-run -a -s "-screen 0 1920x1200x24" python scripts/viewer_screenshots.py …`` (Mesa's
software Vulkan renders it). Printed: a Markdown table of trial, frames, failed
frames, fit status, viewer exit status and seconds from the viewer's start to the screenshot.

With ``--docs``, the ``--docs-trial`` recording is opened once more in a viewer driven through
rerun's viewer API, the time cursor set on its solved frame nearest the middle, and the whole
window saved, scaled to 1200x750, as a small PNG (for the README).
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import recon3d  # noqa: E402
from recon3d.io import read_result_csv, write_c3d  # noqa: E402
from recon3d.model import models_dir  # noqa: E402
from recon3d.synthetic import crank_slider_motion, simulate  # noqa: E402


def viewer_executable() -> Path:
    """The viewer binary (the ``rerun`` command is a Python shim that starts it)."""
    import rerun_cli

    return Path(rerun_cli.__file__).with_name("rerun")


def fit(urdf: str, trial: Path, out: Path, extra: list[str]) -> dict:
    """``recon3d fit`` of ``trial``: its exit status, error line, frames and failed frames."""
    stem = out / f"{trial.parent.name}_{trial.stem}"
    command = [sys.executable, "-m", "recon3d", "fit", "--urdf", urdf, "--markers", str(trial),
               "--out", f"{stem}.csv", "--report", f"{stem}.json", "--rrd", f"{stem}.rrd",
               "--quiet", *extra]
    done = subprocess.run(command, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    row = {"trial": trial.name, "fit": done.returncode, "rrd": Path(f"{stem}.rrd"),
           "error": _short(done.stderr.strip().splitlines()[-1], trial) if done.returncode else ""}
    if done.returncode == 0:
        report = json.loads(Path(f"{stem}.json").read_text())
        row.update(frames=report["frames"], failed=report["failed_frames"])
    return row


def _short(error: str, trial: Path) -> str:
    """An ``error:`` line without the prefix and the folders of the trial and the models."""
    error = error.removeprefix("error: ")
    for folder in (trial.parent, models_dir()):
        error = error.replace(f"{folder}/", "")
    return error


def screenshot(rrd: Path, png: Path, window: str) -> tuple[int, float, str]:
    """Exit status, seconds from the viewer's start to its exit, and a panic line if any."""
    start = time.perf_counter()
    done = subprocess.run([str(viewer_executable()), str(rrd), "--new", "--window-size", window,
                           "--screenshot-to", str(png)],
                          capture_output=True, text=True, timeout=600)
    seconds = time.perf_counter() - start
    panic = next((line for line in done.stderr.splitlines() if "panicked" in line), "")
    return done.returncode, seconds, panic


def crank_trial(out: Path) -> Path:
    kin = recon3d.load_model("crank_slider", root="fixed").kinematics
    sim = simulate(kin, crank_slider_motion(kin, 2.0, 100.0), 100.0, noise_m=0.001, seed=1)
    path = out / "crank_slider.c3d"
    write_c3d(path, sim.trial.labels, sim.trial.time, sim.trial.positions)
    return path


def opensim_walk(data: Path, out: Path) -> tuple[str, Path] | None:
    """gait2354's scaled model imported into ``out`` (URDF path) and its walking trial, or None."""
    folder = data / "gait2354"
    if not (folder / "subject01_walk1.trc").is_file():
        return None
    subprocess.run([sys.executable, "-m", "recon3d", "import-osim",
                    str(folder / "OutputReference" / "subject01_simbody.osim"), "--out-dir",
                    str(out), "--ik-setup", str(folder / "subject01_Setup_IK.xml"), "--name",
                    "gait2354"], check=True, capture_output=True,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})
    return str(out / "gait2354.urdf"), folder / "subject01_walk1.trc"


def docs_screenshot(rrd: Path, csv: Path, png: Path, window: str) -> None:
    """The whole viewer at the solved frame nearest the trial's middle, scaled to 1200x750."""
    from PIL import Image
    from rerun.experimental import ViewerClient

    time_s, _, q = read_result_csv(csv)
    solved = np.flatnonzero(np.all(np.isfinite(q), axis=1))
    at = time_s[solved[np.argmin(np.abs(solved - len(q) // 2))]]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    viewer = subprocess.Popen([str(viewer_executable()), "--port", str(port), "--window-size",
                               window, "--hide-welcome-screen"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
                break
            except (RuntimeError, OSError):
                time.sleep(0.1)
        client.open(str(rrd.resolve()))
        client.set_time("time", duration=float(at), play_state="paused")
        time.sleep(8.0)  # let the start-up notifications fade
        client.set_time("time", duration=float(at), play_state="paused")
        raw = png.with_suffix(".full.png")
        client.save_screenshot(str(raw.resolve()))
    finally:
        viewer.terminate()
        viewer.wait(timeout=30)
    image = Image.open(raw).convert("RGB").resize((1200, 750), Image.LANCZOS)
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(png, optimize=True)
    raw.unlink()
    print(f"\nwrote {png} ({png.stat().st_size // 1024} kB, time {at:.3f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "c3d")
    parser.add_argument("--out-dir", type=Path, default=Path("/tmp/recon3d_viewer"))
    parser.add_argument("--opensim", type=Path,
                        default=ROOT.parent / "shared" / "data" / "opensim_gait")
    parser.add_argument("--window", default="1600x1000")
    parser.add_argument("--docs", type=Path, help="PNG of the whole viewer for the README")
    parser.add_argument("--docs-trial", default="kineticstoolkit_kinematics_tennis_serve",
                        help="<folder>_<stem> of the trial for --docs")
    args = parser.parse_args()
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise SystemExit('error: no display; run under xvfb-run -a -s "-screen 0 1920x1200x24"')
    args.out_dir.mkdir(parents=True, exist_ok=True)

    trials = sorted(p for p in args.data.rglob("*") if p.suffix.lower() in (".c3d", ".trc"))
    rows = [fit("human", p, args.out_dir, []) for p in trials]
    rows.append(fit(str(models_dir() / "leg.urdf"), models_dir() / "leg_walk.c3d",
                    args.out_dir, []))
    rows.append(fit("crank_slider", crank_trial(args.out_dir), args.out_dir, ["--root", "fixed"]))
    walk = opensim_walk(args.opensim, args.out_dir)
    if walk is not None:
        rows.append(fit(walk[0], walk[1], args.out_dir, []))

    print("| trial | frames | failed frames | fit | viewer exit | seconds to screenshot |")
    print("|---|---:|---:|---|---:|---:|")
    for row in rows:
        if row["fit"]:
            print(f"| {row['trial']} | | | exit {row['fit']}: {row['error']} | | |")
            continue
        status, seconds, panic = screenshot(row["rrd"], row["rrd"].with_suffix(".png"),
                                            args.window)
        print(f"| {row['trial']} | {row['frames']} | {row['failed']} | ok | {status}"
              f"{' ' + panic if panic else ''} | {seconds:.1f} |", flush=True)
    if args.docs:
        stem = args.out_dir / args.docs_trial
        docs_screenshot(stem.with_suffix(".rrd"), stem.with_suffix(".csv"), args.docs,
                        args.window)


if __name__ == "__main__":
    main()
