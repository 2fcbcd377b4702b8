"""Data safety and sanity: outputs never destroy an input, bad data is exit 2 with one line (never
a silent answer), long trials are written whole, and every frame's work is bounded."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import ezc3d
import numpy as np
import pinocchio as pin
import pytest
from conftest import tangent_errors

from recon3d.cli import main
from recon3d.exceptions import MapError, OutputError, Recon3dError, UnitError
from recon3d.io import read_c3d, read_trc, write_c3d, write_result_csv, write_trc
from recon3d.io.outputs import OutputSet
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.pipeline import run_fit
from recon3d.solvers.filtering import TrialFilter
from recon3d.solvers.gauss_newton import CONVERGED, FrameSolver, GNSettings, fit_trajectory
from recon3d.solvers.motion import JERK_COVARIANCE
from recon3d.solvers.ukf import Estimate
from recon3d.trial import Trial

LEG = str(models_dir() / "leg.urdf")
LEG_MAP = models_dir() / "leg.yaml"


def _copy(src: Path, folder: Path) -> Path:
    dst = folder / src.name
    dst.write_bytes(src.read_bytes())
    return dst


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: ") and "Traceback" not in err, err
    return err


def _fit(trial: Path, *extra: str) -> int:
    return main(["fit", "--urdf", LEG, "--markers", str(trial), "--quiet", *extra])


# --- outputs -------------------------------------------------------------------------------------


def test_an_output_naming_an_input_is_refused_before_any_work(walk, tmp_path: Path, capsys) -> None:
    """--out / --markers-out naming the trial (directly, through a symbolic link, through ``..``,
    through a hard link) or the map: exit 2 naming both, the input byte-identical, nothing written."""
    folder, _, _ = walk
    trial = _copy(folder / "walk.c3d", tmp_path)
    yaml_copy = _copy(LEG_MAP, tmp_path)
    original = trial.read_bytes()
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.c3d").symlink_to(trial)
    os.link(trial, tmp_path / "hard.c3d")
    cases = {
        "same path": ["--out", str(trial)],
        "markers-out": ["--markers-out", str(trial)],
        "symlink": ["--markers-out", str(tmp_path / "link.c3d")],
        "dot-dot": ["--markers-out", str(tmp_path / "sub" / ".." / "walk.c3d")],
        "hard link": ["--markers-out", str(tmp_path / "hard.c3d")],
        "map": ["--map", str(yaml_copy), "--report", str(yaml_copy)],
    }
    before = sorted(p.name for p in tmp_path.iterdir())
    for name, extra in cases.items():
        assert _fit(trial, *extra) == 2, name
        err = _one_error(capsys)
        assert "same file as" in err and ("--markers" in err or "--map" in err), (name, err)
        assert trial.read_bytes() == original, name
        assert sorted(p.name for p in tmp_path.iterdir()) == before, name  # no CSV, no temporary


def test_two_outputs_naming_one_file_are_refused(walk, tmp_path: Path, capsys) -> None:
    folder, _, _ = walk
    out = tmp_path / "r.csv"
    assert _fit(folder / "walk.c3d", "--out", str(out), "--std-out", str(tmp_path / "." / "r.csv")) == 2
    assert "--std-out" in _one_error(capsys) and not out.exists()


def test_special_files_and_folders_are_never_replaced(walk, tmp_path: Path, capsys) -> None:
    """A FIFO, a folder, /dev/null as an output: exit 2 up front; the special file stays."""
    folder, _, _ = walk
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    (tmp_path / "dir.json").mkdir()
    for extra in (["--out", str(fifo)], ["--report", str(tmp_path / "dir.json")],
                  ["--mot", os.devnull]):
        out = tmp_path / "r.csv"
        args = extra if extra[0] == "--out" else ["--out", str(out), *extra]
        assert _fit(folder / "walk.c3d", *args) == 2, extra
        assert "not a regular file" in _one_error(capsys)
        assert not out.exists()
    assert fifo.is_fifo() and (tmp_path / "dir.json").is_dir()
    assert Path(os.devnull).is_char_device()


def test_wrong_suffix_and_missing_folder_fail_before_the_solve(walk, tmp_path: Path, capsys) -> None:
    """--markers-out x.trc and an output in a missing folder: exit 2 and no result CSV left."""
    folder, _, _ = walk
    out = tmp_path / "r.csv"
    for extra in (["--markers-out", str(tmp_path / "m.trc")],
                  ["--report", str(tmp_path / "missing" / "r.json")],
                  ["--mot", str(out / "inside-a-file.mot")]):
        assert _fit(folder / "walk.c3d", "--out", str(out), *extra) == 2, extra
        _one_error(capsys)
        assert not out.exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_fails_before_the_solve(walk, tmp_path: Path, capsys) -> None:
    folder, _, _ = walk
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    assert _fit(folder / "walk.c3d", "--out", str(ro / "r.csv")) == 2
    assert "cannot write" in _one_error(capsys)


def test_outputs_are_written_all_or_nothing(tmp_path: Path) -> None:
    """A failure after the first output was written leaves no output and no temporary."""
    outputs = OutputSet({}, {"--out": tmp_path / "a.csv", "--std-out": tmp_path / "b.csv"})
    with pytest.raises(Recon3dError, match="second writer failed"):
        with outputs.commit() as tmp:
            write_result_csv(tmp["--out"], np.arange(3.0), np.zeros((3, 1)), ["x"])
            raise Recon3dError("second writer failed")
    assert list(tmp_path.iterdir()) == []
    with outputs.commit() as tmp:
        for option in ("--out", "--std-out"):
            write_result_csv(tmp[option], np.arange(3.0), np.zeros((3, 1)), ["x"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "b.csv"]


def test_sigterm_during_a_write_leaves_no_temporary(tmp_path: Path) -> None:
    """A real SIGTERM while the outputs are being written: exit 143, no file of any kind left."""
    script = (
        "import os, signal, sys\n"
        "from recon3d.io.atomic import install_signal_cleanup\n"
        "from recon3d.io.outputs import OutputSet\n"
        "install_signal_cleanup()\n"
        f"outputs = OutputSet({{}}, {{'--out': {str(tmp_path / 'r.csv')!r}}})\n"
        "with outputs.commit() as tmp:\n"
        "    tmp['--out'].write_text('half of a result')\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    signal.pause()\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", script], env=env, timeout=60, check=False)
    assert done.returncode == 128 + signal.SIGTERM
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_is_an_error_and_leaves_no_file(tmp_path: Path) -> None:
    """``simulate`` with a 64 kB file-size limit (EFBIG, like a full disk): exit 2, no file."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = tmp_path / "big.c3d"
    done = subprocess.run(
        [sys.executable, "-m", "recon3d", "simulate", "--urdf", LEG, "--out", str(out),
         "--seconds", "10", "--quiet"],
        env=env, capture_output=True, text=True, timeout=120, preexec_fn=limit, check=False,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith("error: ") and done.stderr.count("\n") == 1, done.stderr
    assert f"--out {out}: cannot write" in done.stderr and ".tmp" not in done.stderr
    assert list(tmp_path.iterdir()) == []


def test_c3d_beyond_65535_frames_is_written_whole(tmp_path: Path) -> None:
    """70,000 frames: every frame reads back (extended frame count), and ezc3d still reads the file
    (its first 65,535 frames) with the same numbers."""
    n = 70_000
    rng = np.random.default_rng(0)
    positions = rng.uniform(-1.0, 1.0, (n, 2, 3))
    positions[69_999, 1] = np.nan
    path = tmp_path / "long.c3d"
    write_c3d(path, ["A", "B"], np.arange(n) / 100.0, positions)
    back = read_c3d(path)
    assert back.n_frames == n and back.time[-1] == pytest.approx((n - 1) / 100.0)
    assert np.isnan(back.positions[69_999, 1]).all()
    assert np.nanmax(np.abs(back.positions - positions)) < 1e-7  # float32 in mm
    raw = ezc3d.c3d(str(path))
    assert raw["data"]["points"].shape == (4, 2, 65_535)
    assert np.allclose(raw["data"]["points"][:3, :, 1234].T / 1000.0, positions[1234], atol=1e-7)


# --- messages ------------------------------------------------------------------------------------


def test_quiet_keeps_warnings_on_stderr(walk, tmp_path: Path, capsys) -> None:
    """A map marker the trial lacks is reported on stderr even with --quiet; stdout stays empty."""
    folder, trial, _ = walk
    keep = [i for i, name in enumerate(trial.labels) if name != "RTOE"]
    path = tmp_path / "no_rtoe.trc"
    write_trc(path, [trial.labels[i] for i in keep], trial.time, trial.positions[:, keep])
    assert _fit(path, "--out", str(tmp_path / "r.csv")) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "missing (treated as always missing): RTOE" in captured.err


# --- plausibility --------------------------------------------------------------------------------


def _trc_with_unit(trial: Trial, path: Path, factor: float, unit: str) -> Path:
    """A TRC whose numbers are ``factor`` × metres, labelled ``unit``."""
    write_trc(path, trial.labels, trial.time, trial.positions * factor, unit="m")
    text = path.read_text().split("\n")
    text[2] = text[2].replace("\tm\t", f"\t{unit}\t")
    path.write_text("\n".join(text))
    return path


@pytest.mark.parametrize(("factor", "label", "fits"), [(1000.0, "m", "mm"), (1.0, "mm", "m"),
                                                       (100.0, "m", "cm"), (1000.0, "cm", "mm")])
def test_a_unit_mistake_is_exit_2_naming_the_unit_that_fits(walk, tmp_path, capsys, factor, label, fits):
    folder, trial, _ = walk
    path = _trc_with_unit(trial, tmp_path / "t.trc", factor, label)
    assert read_trc(path).positions.shape == trial.positions.shape  # the file itself reads
    out = tmp_path / "r.csv"
    assert _fit(path, "--out", str(out)) == 2
    assert f"fit '{fits}', not '{label}'" in _one_error(capsys)
    assert not out.exists()


def test_unit_error_names_the_unit_in_the_api(leg, walk) -> None:
    skeleton, marker_map, _ = leg
    _, trial, _ = walk
    wrong = Trial(trial.labels, trial.time, trial.positions * 1000.0, "t.trc", {"unit": "m"})
    with pytest.raises(UnitError) as info:
        run_fit(skeleton, marker_map, wrong)
    assert info.value.fits == "mm"


@pytest.mark.parametrize("value", ["1e308", "3e38", "1e20", "inf", "nan"])
def test_coordinates_beyond_any_lab_are_missing_samples(walk, tmp_path, capsys, value) -> None:
    """One absurd coordinate (TRC in mm): reported on stderr, that marker-frame missing, exit 0,
    every frame solved."""
    folder, trial, _ = walk
    path = tmp_path / "t.trc"
    write_trc(path, trial.labels, trial.time, trial.positions)
    lines = path.read_text().split("\n")
    fields = lines[6 + 20].split("\t")
    fields[2] = value  # frame 21, first marker, x
    lines[6 + 20] = "\t".join(fields)
    path.write_text("\n".join(lines))
    report = tmp_path / "r.json"
    assert _fit(path, "--out", str(tmp_path / "r.csv"), "--report", str(report)) == 0
    err = capsys.readouterr().err
    assert "1 marker sample(s) non-finite or farther than 1000 m" in err or value == "nan"
    import json

    data = json.loads(report.read_text())
    assert data["failed_frames"] == 0
    assert data["markers"][trial.labels[0]]["missing_frames"] == 1


def test_pathological_frame_is_bounded_work(leg, walk) -> None:
    """A frame with a marker at 1e20 m given straight to the solver: it ends within the
    Gauss–Newton iteration budget, every QP within its iteration budget, and is not 'converged'
    to garbage."""
    _, marker_map, kin = leg
    _, trial, truth = walk
    settings = GNSettings()
    solver = FrameSolver(kin, marker_map.weights, settings)
    visible = np.ones(kin.n_markers, dtype=bool)
    for value in (1e20, 1e308, 3e35):
        z = trial.positions[10].copy()
        z[0, 0] = value
        sol = solver.solve(truth[10], z, visible)
        assert sol.iterations <= settings.max_iterations
        info = solver.qp.results.info
        assert info.iter_ext <= settings.qp_max_iter
        assert info.iter <= settings.qp_max_iter * (settings.qp_max_iter_in + 1)
        assert sol.status != CONVERGED or np.abs(pin.difference(kin.model, truth[10], sol.q)).max() < 1.0


def test_noise_options_are_in_metres(walk, tmp_path, capsys) -> None:
    folder, _, _ = walk
    for extra, words in ((["--marker-noise", "2"], "in metres"), (["--marker-noise", "1e-9"], "in metres"),
                         (["--process-noise", "1e30"], "(rad or m)²/s⁵")):
        assert _fit(folder / "walk.c3d", "--method", "ukf", "--out", str(tmp_path / "r.csv"), *extra) == 2
        assert words in _one_error(capsys)
    assert not (tmp_path / "r.csv").exists()


def _map_text(extra_line: str = "", weight: str = "1.0") -> str:
    text = LEG_MAP.read_text().replace(
        "RASI:  {frame: pelvis,  position: [0.05, -0.12, 0.0]}",
        f"RASI:  {{frame: pelvis,  position: [0.05, -0.12, 0.0], weight: {weight}}}",
    )
    return text + extra_line


def test_duplicate_map_key_is_an_error_and_yaml_12_floats_are_numbers(tmp_path: Path, capsys) -> None:
    dup = tmp_path / "dup.yaml"
    dup.write_text(_map_text("  RASI:  {frame: femur_r, position: [0.0, 0.0, 0.0]}\n"))
    with pytest.raises(Recon3dError, match="duplicate key 'RASI'"):
        load_marker_map(dup)
    big = tmp_path / "big.yaml"
    big.write_text(_map_text(weight="1e7"))
    assert load_marker_map(big).markers[0].weight == 1e7


def test_weights_spanning_more_than_1e8_are_refused(leg, walk, tmp_path: Path) -> None:
    """One marker at 1e12 against 1: the others would count for nothing; a clear error naming both
    markers when the map is loaded (1e3 is fine)."""
    skeleton, _, _ = leg
    _, trial, _ = walk
    for weight, fails in (("1e12", True), ("1e3", False)):
        path = tmp_path / f"w{weight}.yaml"
        path.write_text(_map_text(weight=weight))
        if fails:
            span = "marker weights span 1.0e[+]12 [(]RASI 1e[+]12, LASI 1[)]"
            with pytest.raises(MapError, match=span) as error:
                load_marker_map(path)
            assert error.value.names == ("RASI", "LASI")
        else:
            assert not len(run_fit(skeleton, load_marker_map(path), trial).failed)


def test_weights_are_scale_free(leg, walk) -> None:
    """Scaling every weight by 1e9 (or 1e-9) changes nothing: same solution, every frame solved."""
    _, marker_map, kin = leg
    _, trial, _ = walk
    w = marker_map.weights * np.linspace(0.5, 2.0, kin.n_markers)
    base = fit_trajectory(kin, trial.positions, w)
    for factor in (1e9, 1e-9):
        scaled = fit_trajectory(kin, trial.positions, w * factor)
        assert scaled.status == base.status and not len(scaled.failed)
        assert np.abs(tangent_errors(kin.model, base.q, scaled.q)).max() < 1e-9


def _urdf_with(tmp_path: Path, old: str, new: str) -> Path:
    text = Path(LEG).read_text()
    assert old in text
    path = tmp_path / "model.urdf"
    path.write_text(text.replace(old, new))
    return path


def test_a_joint_named_like_a_link_resolves_to_the_link(leg, walk, tmp_path: Path) -> None:
    """Rename link femur_r to hip_rotation_r (the joint above it): the map's frame name now
    matches a joint and a link; markers attach to the link and the fit equals the original."""
    skeleton, marker_map, kin = leg
    _, trial, _ = walk
    urdf = _urdf_with(tmp_path, '"femur_r"', '"hip_rotation_r"')
    renamed = load_skeleton(urdf)
    (tmp_path / "model.yaml").write_text(LEG_MAP.read_text().replace("femur_r", "hip_rotation_r"))
    result = run_fit(renamed, load_marker_map(tmp_path / "model.yaml"), trial)
    reference = run_fit(skeleton, marker_map, trial)
    assert np.allclose(result.q, reference.q, atol=1e-9)


def test_mimic_joints_and_inverted_limits_are_errors(tmp_path: Path) -> None:
    mimic = _urdf_with(tmp_path, '<axis xyz="1 0 0"/>', '<axis xyz="1 0 0"/><mimic joint="hip_flexion_r"/>')
    with pytest.raises(Recon3dError, match="hip_adduction_r mimics joint hip_flexion_r"):
        load_skeleton(mimic)
    inverted = _urdf_with(tmp_path, 'lower="-0.17" upper="2.4"', 'lower="2.4" upper="-0.17"')
    with pytest.raises(Recon3dError, match="knee_angle_r: lower limit 2.4 is above upper limit -0.17"):
        load_skeleton(inverted)


def test_trc_with_a_byte_order_mark_and_non_monotonic_time(walk, tmp_path: Path, capsys) -> None:
    folder, trial, _ = walk
    text = (folder / "walk.trc").read_text()
    bom = tmp_path / "bom.trc"
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert read_trc(bom).labels == trial.labels
    lines = text.split("\n")
    lines[6 + 5], lines[6 + 6] = lines[6 + 6], lines[6 + 5]  # frames 6 and 7 swapped
    swapped = tmp_path / "swapped.trc"
    swapped.write_text("\n".join(lines))
    assert _fit(swapped, "--out", str(tmp_path / "r.csv")) == 2
    assert "sample times must increase" in _one_error(capsys)


def test_filter_prediction_spans_the_real_time_step(leg, walk) -> None:
    """Across a gap of r frames the prediction moves q by r·ν (not ν), keeps the velocity, and its
    covariance grows with the white jerk over r·Δt."""
    _, marker_map, kin = leg
    _, trial, _ = walk
    times = np.r_[trial.time[:50], trial.time[50:] + 5.0]  # a 5 s gap after frame 50
    from recon3d.solvers.gauss_newton import fit_trajectory as gn_fit

    gn = gn_fit(kin, trial.positions, marker_map.weights)
    trial_filter = TrialFilter(kin, trial.positions, marker_map.weights, 100.0, gn, 0.002, kin.nv,
                               times)
    assert trial_filter.steps[50] == pytest.approx(501.0) and trial_filter.steps[10] == pytest.approx(1.0)
    filt = trial_filter.ukf
    nu = np.zeros(kin.nv)
    nu[0] = 1e-3  # 0.1 m/s forward
    est = Estimate(gn.q[49], np.array([nu, np.zeros(kin.nv)]), np.eye(kin.nv), 1e-20 * np.eye(3 * kin.nv))
    process = 1.0 * filt.dt**5 * np.kron(JERK_COVARIANCE, np.eye(kin.nv))
    for r in (1.0, 3.0, 10.0):
        pred, *_ = filt.predict(est, process, r)
        moved = pin.difference(kin.model, est.q, pred.q)
        assert moved[0] == pytest.approx(r * 1e-3, rel=1e-6)
        assert np.allclose(pred.rates[0], nu, atol=1e-12)
        # position variance of white jerk over rΔt: s (rΔt)⁵ / 20
        assert pred.cov[0, 0] == pytest.approx(r**5 * filt.dt**5 / 20, rel=1e-3)


def test_simulate_validates_its_arguments(tmp_path: Path, capsys) -> None:
    out = tmp_path / "t.c3d"
    for extra in (["--seconds", "inf"], ["--seconds", "1e9"], ["--seconds", "-1"],
                  ["--seconds", "nan"], ["--seed", "-1"], ["--rate", "0"], ["--noise-mm", "nan"]):
        assert main(["simulate", "--urdf", LEG, "--out", str(out), "--quiet", *extra]) == 2, extra
        _one_error(capsys)
        assert not out.exists()


def test_simulate_truth_cannot_overwrite_the_map(tmp_path: Path, capsys) -> None:
    yaml_copy = _copy(LEG_MAP, tmp_path)
    before = yaml_copy.read_bytes()
    rc = main(["simulate", "--urdf", LEG, "--map", str(yaml_copy), "--out", str(tmp_path / "t.c3d"),
               "--truth", str(yaml_copy), "--quiet"])
    assert rc == 2 and "--truth" in _one_error(capsys)
    assert yaml_copy.read_bytes() == before and not (tmp_path / "t.c3d").exists()


def test_output_error_carries_the_option(tmp_path: Path) -> None:
    with pytest.raises(OutputError) as info:
        OutputSet({"--markers": Path(LEG)}, {"--out": Path(LEG)})
    assert info.value.option == "--out"


def test_import_osim_cannot_overwrite_its_ik_setup(tmp_path: Path, capsys) -> None:
    """An IK setup named like an output of import-osim (NAME.yaml in --out-dir): exit 2 naming
    both, the setup byte-identical."""
    setup = tmp_path / "model.yaml"
    setup.write_text("<OpenSimDocument/>\n")
    model = tmp_path / "model.osim"
    model.write_text("<OpenSimDocument/>\n")
    rc = main(["import-osim", str(model), "--out-dir", str(tmp_path), "--ik-setup", str(setup), "--quiet"])
    assert rc == 2 and "same file as --ik-setup" in _one_error(capsys)
    assert setup.read_text() == "<OpenSimDocument/>\n"
