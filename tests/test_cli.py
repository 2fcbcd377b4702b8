"""``recon3d fit`` end to end on real C3D/TRC files, and every bad input (exit 2, one line, no file)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import ezc3d
import numpy as np
import pytest
from conftest import tangent_errors

from recon3d.cli import main
from recon3d.io import read_c3d, read_result_csv, write_c3d, write_trc
from recon3d.model import models_dir
from recon3d.synthetic import simulate, walking_motion

LEG = str(models_dir() / "leg.urdf")


@pytest.fixture(scope="module")
def trial(leg, tmp_path_factory):
    """A 3 s leg trial with 2 mm noise and a gap, written as C3D (mm) and TRC; and its truth."""
    skeleton, _, kin = leg
    folder = tmp_path_factory.mktemp("trial")
    truth = walking_motion(skeleton, 3.0, 100.0, seed=7)
    sim = simulate(kin, truth, 100.0, noise_m=0.002, gaps=True, seed=7)
    positions = sim.trial.positions.copy()
    positions[40, 2:] = np.nan  # one unsolvable frame
    write_c3d(folder / "walk.c3d", sim.trial.labels, sim.trial.time, positions)
    write_trc(folder / "walk.trc", sim.trial.labels, sim.trial.time, positions)
    return folder, truth


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: "), err
    assert "Traceback" not in err
    return err


def test_fit_writes_every_output(leg, trial, tmp_path: Path, capsys) -> None:
    """CSV (schema of DESIGN.md, empty row for the failed frame), report, .mot, model markers C3D."""
    skeleton, marker_map, kin = leg
    folder, truth = trial
    out = tmp_path / "r.csv"
    rc = main(
        [
            "fit",
            "--urdf",
            LEG,
            "--markers",
            str(folder / "walk.c3d"),
            "--out",
            str(out),
            "--report",
            str(tmp_path / "r.json"),
            "--mot",
            str(tmp_path / "r.mot"),
            "--markers-out",
            str(tmp_path / "m.c3d"),
            "--quiet",
        ]
    )
    assert rc == 0
    time, names, q = read_result_csv(out)
    assert names == skeleton.q_names and names[:7] == [f"root_joint:{c}" for c in "x y z qx qy qz qw".split()]
    np.testing.assert_allclose(time, np.arange(300) / 100.0)
    assert np.isnan(q[40]).all() and np.isfinite(np.delete(q, 40, axis=0)).all()
    assert out.read_text().splitlines()[41] == "0.4" + "," * len(names)
    err = tangent_errors(skeleton.model, np.delete(truth, 40, 0), np.delete(q, 40, 0))
    assert np.sqrt(np.mean(err[:, 6:] ** 2)) < 0.03  # joint angles [rad] at 2 mm noise

    report = json.loads((tmp_path / "r.json").read_text())
    assert report["method"] == "gn" and report["frames"] == 300 and report["failed_frames"] == 1
    assert report["failures"] == [{"frame": 40, "time": 0.4, "reason": "too few visible markers"}]
    assert 2.0 < report["marker_rms_mm"] < 4.0  # 3-D residual norm ≈ σ √3 √(1 − 12/45)
    assert report["markers"]["LASI"]["missing_frames"] == 60  # the 0.6 s gap
    assert report["markers"]["RPSI"]["missing_frames"] == 1  # frame 40
    assert report["frames_per_second"] > 0 and report["solve_seconds"] > 0
    assert len(report["per_frame"]["status"]) == 300 and report["per_frame"]["marker_rms_mm"][40] is None

    mot = (tmp_path / "r.mot").read_text().splitlines()
    assert mot[0] == "r"  # the header names the file written, not its temporary
    assert "inDegrees=yes" in mot and mot[mot.index("endheader") + 1].split("\t")[0] == "time"
    row = np.array(mot[mot.index("endheader") + 2].split("\t"), dtype=float)
    np.testing.assert_allclose(row[8:], np.degrees(q[0, 7:]), rtol=1e-8)

    model_markers = read_c3d(tmp_path / "m.c3d")
    assert list(model_markers.labels) == marker_map.names
    np.testing.assert_allclose(model_markers.positions[0], kin.marker_positions(q[0]), atol=1e-6)
    assert np.isnan(model_markers.positions[40]).all()
    assert np.isfinite(model_markers.positions[150:210, 1]).all()  # the gap is filled by the model


def test_trc_and_c3d_give_the_same_result(trial, tmp_path: Path) -> None:
    """The same trial as TRC and as C3D gives the same reconstruction."""
    folder, _ = trial
    for ext in ("c3d", "trc"):
        assert (
            main(
                [
                    "fit",
                    "--urdf",
                    LEG,
                    "--markers",
                    str(folder / f"walk.{ext}"),
                    "--out",
                    str(tmp_path / f"{ext}.csv"),
                    "--quiet",
                ]
            )
            == 0
        )
    q1, q2 = read_result_csv(tmp_path / "c3d.csv")[2], read_result_csv(tmp_path / "trc.csv")[2]
    np.testing.assert_allclose(q1, q2, atol=1e-5)


def test_default_output_beside_the_trial(trial, tmp_path: Path) -> None:
    """Without --out the result goes to <trial stem>.recon3d.csv beside the trial."""
    folder, _ = trial
    src = tmp_path / "t.c3d"
    src.write_bytes((folder / "walk.c3d").read_bytes())
    assert main(["fit", "--urdf", LEG, "--markers", str(src), "--quiet"]) == 0
    assert (tmp_path / "t.recon3d.csv").is_file()


def test_summary_and_preflight_are_printed(trial, tmp_path: Path, capsys) -> None:
    """Without --quiet: the pre-flight marker check (stderr), then a summary with the worst markers."""
    folder, _ = trial
    assert (
        main(["fit", "--urdf", LEG, "--markers", str(folder / "walk.c3d"), "--out", str(tmp_path / "r.csv")])
        == 0
    )
    captured = capsys.readouterr()
    out = captured.out
    assert "markers: 15 of 15 map markers in the trial" in captured.err  # pre-flight: stderr
    assert "failed frames  1" in out and "worst markers" in out


def _bad_files(tmp_path: Path, trial_folder: Path) -> dict[str, list[str]]:
    """name → extra arguments of a fit that must fail with exit 2."""
    c3d = str(trial_folder / "walk.c3d")
    (tmp_path / "empty.c3d").write_bytes(b"")
    (tmp_path / "random.c3d").write_bytes(np.random.default_rng(0).bytes(4096))
    data = (trial_folder / "walk.c3d").read_bytes()
    (tmp_path / "truncated.c3d").write_bytes(data[: len(data) // 3])
    (tmp_path / "walk.xyz").write_text("1 2 3\n")
    (tmp_path / "nodata.trc").write_text(
        "PathFileType\t4\t(X/Y/Z)\tx.trc\nDataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\t"
        "OrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n100\t100\t0\t1\tmm\t100\t1\t0\n"
        "Frame#\tTime\tRASI\t\t\n\t\tX1\tY1\tZ1\n"
    )
    maps = {
        "malformed.yaml": "markers:\n  RASI: {frame: pelvis, position: [1, 2, 3]\n",
        "two.yaml": "markers: {RASI: {frame: pelvis, position: [0.1, 0.2]}}\n",
        "frame.yaml": "markers: {RASI: {frame: pelvs, position: [0.1, 0.2, 0.3]}}\n",
        "weight.yaml": "markers: {RASI: {frame: pelvis, position: [0.1, 0.2, 0.3], weight: -2}}\n",
        "nocommon.yaml": "markers: {XYZ: {frame: pelvis, position: [0.1, 0.2, 0.3]}}\n",
    }
    for name, text in maps.items():
        (tmp_path / name).write_text(text)
    nan = ezc3d.c3d(c3d)
    nan["data"]["points"][:3] = np.nan
    nan.write(str(tmp_path / "nan.c3d"))
    return {
        "missing urdf": ["--urdf", str(tmp_path / "no.urdf"), "--markers", c3d],
        "missing trial": ["--urdf", LEG, "--markers", str(tmp_path / "no.c3d")],
        "missing map": ["--urdf", LEG, "--markers", c3d, "--map", str(tmp_path / "no.yaml")],
        "empty c3d": ["--urdf", LEG, "--markers", str(tmp_path / "empty.c3d")],
        "random c3d": ["--urdf", LEG, "--markers", str(tmp_path / "random.c3d")],
        "truncated c3d": ["--urdf", LEG, "--markers", str(tmp_path / "truncated.c3d")],
        "nan-only c3d": ["--urdf", LEG, "--markers", str(tmp_path / "nan.c3d")],
        "unknown extension": ["--urdf", LEG, "--markers", str(tmp_path / "walk.xyz")],
        "trc without rows": ["--urdf", LEG, "--markers", str(tmp_path / "nodata.trc")],
        "not a urdf": ["--urdf", str(tmp_path / "two.yaml"), "--markers", c3d],
        **{name: ["--urdf", LEG, "--markers", c3d, "--map", str(tmp_path / name)] for name in maps},
        "unknown method": ["--urdf", LEG, "--markers", c3d, "--method", "kalman"],
        "zero jobs": ["--urdf", LEG, "--markers", c3d, "--jobs", "0"],
        "out folder missing": [
            "--urdf",
            LEG,
            "--markers",
            c3d,
            "--report",
            str(tmp_path / "x/r.json"),
        ],
    }


def test_bad_input_exits_2_with_one_line_and_no_output(trial, tmp_path: Path, capsys) -> None:
    """Each bad input: exit status 2, a single ``error: …`` line, and no output file written."""
    folder, _ = trial
    for name, args in _bad_files(tmp_path, folder).items():
        out = tmp_path / "out.csv"
        rc = main(["fit", *args, "--out", str(out), "--quiet"])
        assert rc == 2, name
        _error_line(capsys)
        assert not out.exists(), name
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_console_command_reports_bad_input_without_traceback(tmp_path: Path) -> None:
    """The real process: exit 2 and one line on stderr (C++ parser noise is not shown)."""
    bad = tmp_path / "bad.urdf"
    bad.write_text(
        '<robot name="r"><link name="a"/><joint name="j" type="revolute">'
        '<parent link="a"/><child link="b"/></joint></robot>'
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "recon3d",
            "fit",
            "--urdf",
            str(bad),
            "--markers",
            str(tmp_path / "t.c3d"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ") and "URDF" in proc.stderr
