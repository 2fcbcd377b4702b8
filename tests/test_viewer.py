"""Recordings opened in rerun's own viewer, under Xvfb with Mesa's software Vulkan.

Every kind of trial that once broke the viewer is recorded, opened with ``rerun REC.rrd
--screenshot-to`` (exit status 0, no panic, something drawn in the 3-D view) and, for the hardest
one, driven through rerun's viewer API: two solved time points give different pictures, a frame
without a solution shows neither model nor markers, and no view reports an error. Without an X
server (no Xvfb) these tests are skipped, with the reason.
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from PIL import Image
from rerun.chunk import RrdReader

from recon3d.cli import main
from recon3d.io import write_c3d
from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.synthetic import crank_slider_motion, simulate, walking_motion
from recon3d.viz import record

RATE = 100.0
START_S = 5.78  # the trial's first frame is frame 578, not 0
FAILED = [*range(0, 4), *range(25, 29), *range(56, 60)]  # no marker at all: start, middle, end
ABSENT = ["LMEL", "RMEL", "LMC5", "RMC5"]  # map markers the trial never has
# A new viewer each time (not the one listening on the default port), 640x400 points (the
# screenshot has twice as many pixels each way).
_SCREENSHOT = ["--window-size", "640x400", "--screenshot-to"]
_PORTS: set[int] = set()  # viewer server ports handed out (viewers run side by side)


def _viewer_port() -> int:
    """A free TCP port for one viewer's own server, never one handed out before: viewers started
    together with ``--new`` race for the same port ("Address already in use")."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _PORTS:
            _PORTS.add(port)
            return port


def _rerun() -> Path:
    """The viewer's executable itself (the ``rerun`` command is a Python shim that starts it)."""
    import rerun_cli

    return Path(rerun_cli.__file__).with_name("rerun")


@pytest.fixture(scope="module")
def display():
    """An X server of our own (Xvfb on a free display number); skipped where none can start."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("no X server for the rerun viewer: Xvfb is not installed "
                    "(apt-get install xvfb mesa-vulkan-drivers)")
    if not _rerun().is_file():
        pytest.skip("the rerun viewer executable is not installed")
    read, write = os.pipe()
    server = subprocess.Popen([xvfb, "-displayfd", str(write), "-screen", "0", "1600x1000x24",
                               "-nolisten", "tcp"], pass_fds=[write], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    os.close(write)
    with os.fdopen(read) as pipe:
        number = pipe.readline().strip()
    if not number:
        server.kill()
        server.wait()
        pytest.skip(f"no X server for the rerun viewer: Xvfb exited ({server.returncode})")
    yield f":{number}"
    server.terminate()
    server.wait(timeout=10)


def _hard_trial(folder: Path) -> Path:
    """0.6 s of full-body walking at 100 Hz from 5.78 s: no marker in 12 frames at the start, in the
    middle and at the end, four map markers absent from the whole trial, an occlusion, 2 mm noise."""
    skeleton = load_skeleton("human")
    kin = Kinematics(skeleton, load_marker_map(models_dir() / "human.yaml"))
    truth = walking_motion(skeleton, 0.6, RATE, seed=4)
    trial = simulate(kin, truth, RATE, noise_m=0.002, gaps=True, seed=5).trial
    positions = trial.positions.copy()
    positions[FAILED] = np.nan
    keep = [k for k, name in enumerate(trial.labels) if name not in ABSENT]
    path = folder / "hard.c3d"
    write_c3d(path, [trial.labels[k] for k in keep], START_S + trial.time, positions[:, keep])
    return path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Path]:
    """The recording kinds: ``fit --rrd`` and ``view`` of the hard trial, a leg trial with one
    solved frame, and a crank-slider fit (a closed loop)."""
    folder = tmp_path_factory.mktemp("viewer")
    trial = _hard_trial(folder)
    out = {"fit": folder / "fit.rrd", "view": folder / "view.rrd"}
    result = folder / "hard.csv"
    assert main(["fit", "--urdf", "human", "--markers", str(trial), "--out", str(result),
                 "--rrd", str(out["fit"]), "--quiet"]) == 0
    assert main(["view", str(result), "--urdf", "human", "--markers", str(trial),
                 "--rrd", str(out["view"]), "--quiet"]) == 0

    leg = load_skeleton(models_dir() / "leg.urdf")
    kin = Kinematics(leg, load_marker_map(models_dir() / "leg.yaml"))
    truth = walking_motion(leg, 0.3, RATE, seed=1)
    sim = simulate(kin, truth, RATE, seed=2)
    q = np.full_like(truth, np.nan)
    q[17] = truth[17]
    out["one_solved"] = folder / "one_solved.rrd"
    record(kin, sim.trial.time + 2.0, sim.trial.positions, q, rrd=out["one_solved"])

    crank_kin = Kinematics(load_skeleton("crank_slider", root="fixed"),
                           load_marker_map(models_dir() / "crank_slider.yaml"))
    sim = simulate(crank_kin, crank_slider_motion(crank_kin, 0.5, RATE), RATE, noise_m=0.001,
                   seed=3)
    crank = folder / "crank.c3d"
    write_c3d(crank, sim.trial.labels, sim.trial.time, sim.trial.positions)
    out["crank"] = folder / "crank.rrd"
    assert main(["fit", "--urdf", "crank_slider", "--root", "fixed", "--markers", str(crank),
                 "--out", str(folder / "crank.csv"), "--rrd", str(out["crank"]), "--quiet"]) == 0
    return out


def _screenshot(display: str, rrd: Path, png: Path) -> subprocess.Popen:
    """``rerun RRD --screenshot-to PNG`` on ``display``, started (stderr piped as text)."""
    return subprocess.Popen([str(_rerun()), str(rrd), "--port", str(_viewer_port()), *_SCREENSHOT,
                             str(png)],
                            env={**os.environ, "DISPLAY": display}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _drawn(image: np.ndarray) -> float:
    """Fraction of the pixels of an RGB image (h, w, 3) that are not the dark background or the
    grey grid: coloured (channel spread > 60) or bright (> 150)."""
    rgb = image.astype(int)
    spread = rgb.max(axis=2) - rgb.min(axis=2)
    return float(np.mean((spread > 60) | (rgb.min(axis=2) > 150)))


def _pixels(png: bytes | Path) -> np.ndarray:
    data = png.read_bytes() if isinstance(png, Path) else png
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def test_no_recording_holds_an_empty_column(recordings) -> None:
    """The cause of the viewer's panic: temporal chunks without rows (one per marker the trial
    never has). None is written, while every marker of the trial still has its residual plot."""
    for name, path in recordings.items():
        reader = RrdReader(path)
        chunks = reader.stream(store=reader.recordings()[0]).to_chunks()
        empty = [c.entity_path for c in chunks if not c.is_static and c.num_rows == 0]
        assert not empty, (name, empty)
        entities = {c.entity_path for c in chunks}
        if name == "fit":
            plotted = {e.rpartition("/")[2] for e in entities if "/residual_mm/" in e}
            assert len(plotted) == 47 - len(ABSENT) and not plotted & set(ABSENT)


def test_the_viewer_panics_on_empty_columns(display, tmp_path) -> None:
    """The harness sees the failure mode: three empty temporal columns make rerun 0.41's viewer
    panic as it opens (exit 102), as the real trials' recordings did."""
    path = tmp_path / "empty.rrd"
    rec = rr.RecordingStream("recon3d_empty")
    rec.save(path)
    for k in range(3):
        rec.send_columns(f"e{k}", indexes=[rr.TimeColumn("time", duration=np.zeros(0))],
                         columns=rr.Scalars.columns(scalars=np.zeros(0)))
    rec.flush()
    rec.disconnect()
    run = _screenshot(display, path, tmp_path / "empty.png")
    stderr = run.communicate(timeout=300)[1]
    assert run.returncode != 0 and "panicked" in stderr


def test_the_viewer_opens_each_kind(display, recordings, tmp_path) -> None:
    """``rerun REC --screenshot-to`` for every kind (run side by side): exit 0, no panic, and the
    3-D view (left part of the window) shows the subject: at least 0.3 % of its pixels drawn
    (markers, meshes), where the grid alone draws none."""
    runs = {kind: _screenshot(display, path, tmp_path / f"{kind}.png")
            for kind, path in recordings.items()}
    errors = {kind: run.communicate(timeout=300)[1] for kind, run in runs.items()}
    for kind, run in runs.items():
        assert run.returncode == 0 and "panicked" not in errors[kind], (kind, errors[kind][-2000:])
        image = _pixels(tmp_path / f"{kind}.png")
        h, w = image.shape[:2]
        view = image[int(0.08 * h) : int(0.70 * h), int(0.02 * w) : int(0.58 * w)]
        assert _drawn(view) > 0.003, (kind, _drawn(view))


@pytest.fixture(scope="module")
def viewer(display):
    """A viewer in a 1200x750 window of the X server, driven through rerun's viewer API."""
    from rerun.experimental import ViewerClient

    port = _viewer_port()
    process = subprocess.Popen([str(_rerun()), "--port", str(port), "--window-size", "1200x750",
                                "--hide-welcome-screen"], env={**os.environ, "DISPLAY": display},
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(300):  # the viewer's server answers within a few seconds
        try:
            client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            client.get_state()
            break
        except (RuntimeError, OSError):
            if process.poll() is not None:
                pytest.fail(f"the viewer exited with status {process.returncode}")
            time.sleep(0.1)
    yield client
    process.terminate()
    process.wait(timeout=30)


def test_time_points_and_failed_frames_in_the_viewer(viewer, recordings) -> None:
    """The fit of the hard trial: its timeline starts at 5.78 s; the blueprint's views are there
    (3-D, failed frames, plots by limb and unit); two solved frames 0.2 s apart give pictures of
    the 3-D view that differ; a frame without markers or solution draws (almost) nothing, a solved
    one draws the body; no view reports a warning or an error."""
    viewer.open(str(recordings["fit"]))
    state = viewer.get_state()
    recording = next(r for r in state.recordings if r.store_id == state.active_recording)
    timeline = next(t for t in recording.timelines if t.name == "time")
    assert timeline.start == round(START_S * 1e9)
    assert timeline.end == round((START_S + 0.59) * 1e9)
    views = {v.name: v for v in state.views}
    assert views["reconstruction"].view_class == "3D"
    assert views["failed frames"].view_class == "TextLog"
    assert {"left_foot: angles [deg]", "middle_pelvis: translations [m]",
            "middle_pelvis: orientation (quaternion)", "marker RMS [mm]",
            "left_foot: marker residuals [mm]"} <= set(views)
    view = views["reconstruction"]
    shots = {}
    for frame in (10, 30, 26):
        viewer.set_time("time", duration=START_S + frame / RATE, play_state="paused")
        image = _pixels(viewer.take_screenshot(view.view_id))
        shots[frame] = image[int(0.1 * len(image)) :].astype(float)  # below the view's title
    assert _drawn(shots[10]) > 0.01 and _drawn(shots[30]) > 0.01
    assert _drawn(shots[26]) < 0.1 * min(_drawn(shots[10]), _drawn(shots[30]))
    assert np.abs(shots[10] - shots[30]).mean() > 1.0
    reports = [(v.name, r.summary) for v in viewer.get_state().views for r in v.reports]
    assert not reports
