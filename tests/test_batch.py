"""``recon3d batch``: many trials on Dask workers (a LocalCluster, or an existing scheduler)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import crlb_std, tangent_errors

from recon3d import batch
from recon3d.cli import main
from recon3d.io import read_result_csv, write_c3d, write_trc
from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.synthetic import simulate, walking_motion

RATE = 100.0
SIGMA = 0.003  # marker noise [m]

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def human():
    """(skeleton, kinematics) of the bundled full body."""
    skeleton = load_skeleton("human")
    return skeleton, Kinematics(skeleton, load_marker_map(models_dir() / "human.yaml"))


@pytest.fixture(scope="module")
def trials(human, tmp_path_factory):
    """Two 1 s full-body trials (a C3D and a TRC) with their truth, and a corrupt C3D."""
    skeleton, kin = human
    folder = tmp_path_factory.mktemp("trials")
    truths = {}
    for seed, (name, writer) in enumerate((("walk_a.c3d", write_c3d), ("walk_b.trc", write_trc))):
        truth = walking_motion(skeleton, 1.0, RATE, seed=seed)
        sim = simulate(kin, truth, RATE, noise_m=SIGMA, seed=seed)
        writer(folder / name, sim.trial.labels, sim.trial.time, sim.trial.positions)
        truths[name] = (truth, sim.trial.positions)
    (folder / "corrupt.c3d").write_bytes(np.random.default_rng(0).bytes(4000))
    return folder, truths


def _summary(out_dir: Path) -> dict[str, dict[str, str]]:
    with (out_dir / "summary.csv").open(newline="", encoding="utf-8") as f:
        return {row["trial"]: row for row in csv.DictReader(f)}


def test_two_results_and_one_clear_error(human, trials, tmp_path: Path, capsys) -> None:
    """``--jobs 2`` on three trials, one corrupt: exit 1 saying which failed; the two good trials
    get their result CSV and report, with joint errors at the Cramér–Rao bound (within 15 %); the
    corrupt one gets an error report, no CSV, and an error row in the summary."""
    skeleton, kin = human
    folder, truths = trials
    out = tmp_path / "out"
    paths = [str(folder / n) for n in ("walk_a.c3d", "walk_b.trc", "corrupt.c3d")]
    assert main(["batch", *paths, "--urdf", "human", "--out-dir", str(out), "--jobs", "2",
                 "--quiet"]) == 1
    assert "1 of 3 trials failed (corrupt.c3d)" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [
        "corrupt.report.json", "summary.csv", "summary.md", "walk_a.recon3d.csv",
        "walk_a.report.json", "walk_b.recon3d.csv", "walk_b.report.json"]

    rows = _summary(out)
    assert list(rows) == ["walk_a.c3d", "walk_b.trc", "corrupt.c3d"]
    for name, (truth, positions) in truths.items():
        row, report = rows[name], json.loads((out / f"{Path(name).stem}.report.json").read_text())
        assert row["status"] == "ok" and row["error"] == ""
        assert int(row["frames"]) == report["frames"] == 100
        assert int(row["failed frames"]) == report["failed_frames"] == 0
        assert float(row["marker RMS [mm]"]) == pytest.approx(report["marker_rms_mm"], abs=0.005)
        _, names, q = read_result_csv(out / f"{Path(name).stem}.recon3d.csv")
        assert names == skeleton.q_names
        rms = np.sqrt(np.mean(tangent_errors(skeleton.model, truth, q) ** 2))
        bound = np.sqrt(np.mean(crlb_std(kin, truth, positions, SIGMA) ** 2))
        assert abs(rms / bound - 1.0) < 0.15

    error = json.loads((out / "corrupt.report.json").read_text())["error"]
    assert "corrupt.c3d: not a C3D file" in error
    assert rows["corrupt.c3d"]["status"] == "error" and rows["corrupt.c3d"]["error"] == error
    assert rows["corrupt.c3d"]["frames"] == ""
    assert error in (out / "summary.md").read_text()


def test_an_existing_scheduler_does_the_work(trials, tmp_path: Path) -> None:
    """``--scheduler ADDRESS`` sends the trials to that cluster's workers (exit 0: all succeed)."""
    folder, _ = trials
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        rc = main(["batch", str(folder / "walk_a.c3d"), "--urdf", "human", "--out-dir",
                   str(tmp_path), "--scheduler", cluster.scheduler_address, "--quiet"])
        assert "fit_trial" in cluster.scheduler.task_prefixes
    assert rc == 0
    assert _summary(tmp_path)["walk_a.c3d"]["status"] == "ok"
    assert (tmp_path / "walk_a.recon3d.csv").is_file()


def test_an_unreachable_scheduler_is_bad_input(trials, tmp_path: Path, monkeypatch, capsys) -> None:
    """A scheduler that does not answer: exit 2 with one line naming the address."""
    folder, _ = trials
    monkeypatch.setattr(batch, "SCHEDULER_TIMEOUT", "1s")
    assert main(["batch", str(folder / "walk_a.c3d"), "--urdf", "human", "--out-dir",
                 str(tmp_path), "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: cannot reach the Dask scheduler at tcp://127.0.0.1:9")
    assert "\n" not in err


@pytest.mark.parametrize(("extra", "message"), [
    (["missing.c3d"], "trial missing.c3d not found"),
    (["other/walk_a.c3d"], "would write the same outputs (walk_a.recon3d.csv)"),
    (["--jobs", "0"], "--jobs must be at least 1"),
    (["--jobs", "2", "--scheduler", "tcp://127.0.0.1:9"], "not allowed with argument"),
    (["--map", "nowhere.yaml"], "marker map nowhere.yaml not found"),
])
def test_bad_input_exits_2_before_any_work(trials, tmp_path: Path, monkeypatch, capsys,
                                          extra: list[str], message: str) -> None:
    """Missing trial, clashing outputs, bad --jobs, --jobs with --scheduler, missing map: exit 2,
    one ``error:`` line, and no output folder created."""
    folder, _ = trials
    (folder / "other").mkdir(exist_ok=True)
    (folder / "other" / "walk_a.c3d").write_bytes((folder / "walk_a.c3d").read_bytes())
    monkeypatch.chdir(folder)
    out = tmp_path / "out"
    assert main(["batch", "walk_a.c3d", *extra, "--urdf", "human", "--out-dir", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not out.exists()


def test_a_map_with_every_weight_zero_stops_before_any_worker(trials, tmp_path: Path,
                                                             capsys) -> None:
    """The map's weights are checked when it is loaded: a map whose markers all weigh 0 is one
    ``error:`` line naming the map, exit 2, before any worker starts, and no output folder."""
    from recon3d.model import models_dir

    folder, _ = trials
    text = (models_dir() / "human.yaml").read_text()
    zero = tmp_path / "zero.yaml"
    assert "weight:" not in text
    zero.write_text(text.replace("position:", "weight: 0, position:"))
    out = tmp_path / "out"
    assert main(["batch", str(folder / "walk_a.c3d"), "--urdf", "human", "--map", str(zero),
                 "--out-dir", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    assert "zero.yaml" in err and "every marker has weight 0" in err, err
    assert not out.exists()


def test_without_dask_the_command_says_how_to_get_it(trials, tmp_path: Path, monkeypatch,
                                                    capsys) -> None:
    """With ``distributed`` not importable: exit 2 and the pip command of the ``batch`` extra."""
    folder, _ = trials
    monkeypatch.setitem(sys.modules, "distributed", None)  # makes ``import distributed`` fail
    assert main(["batch", str(folder / "walk_a.c3d"), "--urdf", "human", "--out-dir",
                 str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.strip() == f"error: {batch.INSTALL_HINT}"
    assert "pip install 'recon3d[batch]'" in batch.INSTALL_HINT
    assert not (tmp_path / "out").exists()


def test_dask_is_imported_only_by_the_batch_command() -> None:
    """Importing the command line (and running ``fit``'s modules) does not import Dask."""
    code = ("import sys, recon3d.cli, recon3d.pipeline, recon3d.report; "
            "print(any(m.split('.')[0] in ('dask', 'distributed') for m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, cwd=Path(__file__).resolve().parents[1])
    assert result.stdout.strip() == "False"
