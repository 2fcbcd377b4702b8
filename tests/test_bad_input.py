"""Messy and bad input on the command line: one ``error:`` line and exit 2 (never a traceback, a
silent wrong answer or a file overwritten), warnings where the data is usable."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import osim_models as om
import pytest

from recon3d.cli import main
from recon3d.io import read_trc, write_trc
from recon3d.model import models_dir

LEG = str(models_dir() / "leg.urdf")
LEG_MAP = models_dir() / "leg.yaml"


def _error(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: ") and "Traceback" not in err, err
    for word in words:
        assert word in err, err
    return err


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir() if p.is_file()}


def _map_with(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(LEG_MAP.read_text() + text)
    return path


@pytest.mark.parametrize("markers", ["", ".", "/"])
def test_a_markers_path_that_is_no_file(markers: str, capsys) -> None:
    assert main(["fit", "--urdf", LEG, "--markers", markers, "--quiet"]) == 2
    _error(capsys, "--markers")


@pytest.mark.parametrize("option", ["--out", "--report"])
def test_an_empty_output_path_is_refused(walk, option: str, tmp_path: Path, capsys) -> None:
    folder = walk[0]
    before = _digest(folder)
    assert main(["fit", "--urdf", LEG, "--markers", str(folder / "walk.c3d"), option, ""]) == 2
    _error(capsys, option, "empty")
    assert _digest(folder) == before


@pytest.mark.parametrize("entry, words", [
    ("  BIG: {frame: pelvis, position: [1.0e+300, 0.0, 0.0]}\n", ["BIG", "100 m"]),
    ("coordinates:\n  knee_angle_r: {value: 1.0e+308, weight: 1}\n", ["knee_angle_r", "beyond"]),
    ("constraints:\n  - {type: coupling, joint: ankle_angle_r, of: knee_angle_r,\n"
     "     function: {polynomial: [1.0e+308, 1.0e+308, 0]}}\n", ["1e+308", "beyond"]),
])
def test_map_values_far_out_of_range(walk, tmp_path: Path, capsys, entry: str, words) -> None:
    """Finite but absurd numbers in a map would overflow the solve: refused when the map is read."""
    text = LEG_MAP.read_text()
    if entry.startswith("  "):  # a marker: inside the markers mapping
        text = text.replace("markers:\n", "markers:\n" + entry, 1)
        path = tmp_path / "m.yaml"
        path.write_text(text)
    else:
        path = _map_with(tmp_path, entry)
    folder = walk[0]
    assert main(["fit", "--urdf", LEG, "--map", str(path), "--markers", str(folder / "walk.c3d"),
                 "--out", str(tmp_path / "r.csv")]) == 2
    _error(capsys, *words)
    assert not (tmp_path / "r.csv").exists()


def test_every_weight_zero_is_named(walk, tmp_path: Path, capsys) -> None:
    folder = walk[0]
    text = LEG_MAP.read_text().replace("position:", "weight: 0, position:")
    path = tmp_path / "m.yaml"
    path.write_text(text)
    assert main(["fit", "--urdf", LEG, "--map", str(path), "--markers", str(folder / "walk.c3d"),
                 "--out", str(tmp_path / "r.csv")]) == 2
    _error(capsys, "weight 0")


def test_a_joint_that_moves_nothing(walk, tmp_path: Path, capsys) -> None:
    folder = walk[0]
    urdf = tmp_path / "leg.urdf"
    text = Path(LEG).read_text()
    axis = text[text.index("<axis"): text.index("/>", text.index("<axis")) + 2]
    urdf.write_text(text.replace(axis, '<axis xyz="0 0 0"/>', 1))
    (tmp_path / "leg.yaml").write_text(LEG_MAP.read_text())
    assert main(["fit", "--urdf", str(urdf), "--markers", str(folder / "walk.c3d"),
                 "--out", str(tmp_path / "r.csv")]) == 2
    _error(capsys, "moves nothing")


def test_damaged_and_truncated_trc(walk, tmp_path: Path, capsys) -> None:
    """A row without three values per marker is an error (the columns after it would shift); a
    file with fewer rows than its header announces is read, with a warning."""
    folder = walk[0]
    lines = (folder / "walk.trc").read_text().splitlines()
    fields = lines[7].split("\t")
    damaged = tmp_path / "damaged.trc"
    damaged.write_text("\n".join(lines[:7] + ["\t".join(fields[:5] + fields[6:])] + lines[8:]) + "\n")
    assert main(["fit", "--urdf", LEG, "--markers", str(damaged), "--out", str(tmp_path / "r.csv")]) == 2
    _error(capsys, "line 8", "not three per marker")
    cut = tmp_path / "cut.trc"
    cut.write_text("\n".join(lines[:30]) + "\n")
    assert read_trc(cut).n_frames == 24
    assert main(["fit", "--urdf", LEG, "--markers", str(cut), "--out", str(tmp_path / "r.csv"),
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "announces 100 frames but the file has 24 (a truncated file?)" in err


def test_markers_on_one_point(walk, tmp_path: Path, capsys) -> None:
    folder, trial = walk[:2]
    path = tmp_path / "one.trc"
    write_trc(path, trial.labels, trial.time, np.zeros_like(trial.positions) + 0.5)
    assert main(["fit", "--urdf", LEG, "--markers", str(path), "--out", str(tmp_path / "r.csv")]) == 2
    _error(capsys, "coincide")


@pytest.mark.parametrize("extra, words", [
    (["--method", "gn", "--process-noise", "5"], ["--process-noise", "gn"]),
    (["--robust", "off", "--outlier-sigma", "3"], ["--outlier-sigma", "--robust off"]),
    (["--robust", "off", "--corrected-out", "c.c3d"], ["--corrected-out", "--robust off"]),
])
def test_options_that_contradict_each_other(walk, tmp_path: Path, capsys, extra, words) -> None:
    folder = walk[0]
    assert main(["fit", "--urdf", LEG, "--markers", str(folder / "walk.c3d"),
                 "--out", str(tmp_path / "r.csv"), *extra]) == 2
    _error(capsys, *words)


def test_batch_never_overwrites_an_input(walk, tmp_path: Path, capsys) -> None:
    """An output of batch (here summary.csv) that is the map: refused before any work."""
    folder = walk[0]
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.csv").write_text(LEG_MAP.read_text())
    before = _digest(out)
    assert main(["batch", str(folder / "walk.c3d"), "--urdf", LEG, "--map", str(out / "summary.csv"),
                 "--out-dir", str(out), "--jobs", "1", "--quiet"]) == 2
    _error(capsys, "summary.csv", "refusing to overwrite")
    assert _digest(out) == before
    assert main(["batch", str(LEG_MAP), "--urdf", LEG, "--out-dir", str(tmp_path / "new"),
                 "--jobs", "1", "--quiet"]) == 2
    _error(capsys, "not a marker file")
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("name", ["..", ".hidden", "../escaped", "a/b"])
def test_output_stems_stay_in_the_folder(walk, tmp_path: Path, capsys, name: str) -> None:
    folder = walk[0]
    osim = tmp_path / "m.osim"
    osim.write_text(om.leg_model())
    assert main(["import-osim", str(osim), "--out-dir", str(tmp_path / "o"), "--name", name]) == 2
    _error(capsys, "--name", "plain file stem")
    assert main(["calibrate", "--urdf", LEG, "--markers", str(folder / "walk.c3d"),
                 "--out-dir", str(tmp_path / "c"), "--name", name]) == 2
    _error(capsys, "--name", "plain file stem")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.osim"]


def test_a_failed_calibration_leaves_no_folder(walk, tmp_path: Path, capsys) -> None:
    folder = walk[0]
    out = tmp_path / "new" / "deeper"
    assert main(["calibrate", "--urdf", LEG, "--markers", str(folder / "walk.c3d"),
                 "--out-dir", str(out), "--rrd", str(out / "subject.urdf"), "--quiet"]) == 2
    _error(capsys, "refusing to overwrite")
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("change, words", [
    (lambda t: t.replace("<location>", "<location>nan ", 1).replace(
        "</location>", "</location>", 1), ["location", "finite"]),
    (lambda t: t.replace("</objects></MarkerSet>",
                         om.marker("M_dup", "pelvis", [0, 0, 0]) + om.marker("M_dup", "pelvis", [0, 0.1, 0])
                         + "</objects></MarkerSet>"), ["M_dup", "defined twice"]),
])
def test_import_osim_refuses_broken_markers(tmp_path: Path, capsys, change, words) -> None:
    text = change(om.leg_model())
    if "nan " in text:  # three numbers with a NaN: drop one so there are still three
        start = text.index("<location>nan ") + len("<location>nan ")
        end = text.index("</location>", start)
        text = text[:start] + " ".join(text[start:end].split()[:2]) + text[end:]
    osim = tmp_path / "m.osim"
    osim.write_text(text)
    assert main(["import-osim", str(osim), "--out-dir", str(tmp_path / "o")]) == 2
    _error(capsys, *words)
    assert not (tmp_path / "o").exists()


def test_simulated_trc_names_itself(tmp_path: Path) -> None:
    """The TRC header's file name is the file's, not the temporary one it was written under."""
    out = tmp_path / "sim.trc"
    assert main(["simulate", "--urdf", LEG, "--out", str(out), "--seconds", "0.2", "--quiet"]) == 0
    assert out.read_text().splitlines()[0].split("\t")[-1] == "sim.trc"


def test_a_dangling_link_names_the_folder_it_points_into(walk, tmp_path: Path, capsys) -> None:
    link = tmp_path / "out.csv"
    link.symlink_to(tmp_path / "nowhere" / "x.csv")
    assert main(["fit", "--urdf", LEG, "--markers", str(walk[0] / "walk.c3d"), "--out", str(link)]) == 2
    _error(capsys, f"folder {tmp_path / 'nowhere'} does not exist")


def test_loop_closures_that_cannot_hold_are_a_map_error(walk, tmp_path: Path, capsys) -> None:
    """Two points of one frame 1 m apart told to coincide: refused when the model is loaded, not
    after every frame failed (it took 0.4 s per frame)."""
    path = _map_with(tmp_path, "constraints:\n  - {type: point, frame_a: pelvis, point_a: [0, 0, 0],"
                               " frame_b: pelvis, point_b: [1, 0, 0]}\n")
    assert main(["fit", "--urdf", LEG, "--map", str(path), "--markers", str(walk[0] / "walk.c3d"),
                 "--out", str(tmp_path / "r.csv")]) == 2
    _error(capsys, "cannot all hold")
